"""The workstation: the simulator and recorder nodes, replay, re-simulation, grading, the demo
and the ``haptic-anatomy`` command."""
