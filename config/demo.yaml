# Overrides that `haptic-anatomy demo` (and `make demo`) loads after config/simulator.yaml,
# config/bridge.yaml and config/virtual_device.yaml (each node reads its own section; the demo
# reads all of them and its own `demo` section).
#
# The probing target. The fixed target of config/virtual_device.yaml cannot follow the scene, so
# the demo computes it from the built model: the tool centre touching the middle of the face of
# `probe_organ` that the press direction reaches first with no other tissue in the way, mapped
# into the device frame through the bridge's scale, rotation and offset; it is passed to the
# virtual device as `target`. The press direction, approach and depth are those of
# config/virtual_device.yaml. An empty probe_organ keeps the virtual device's own target.
demo:
  ros__parameters:
    probe_organ: liver

simulator:
  ros__parameters:
    diagnostics_rate: 2.0               # Hz: the demo reads the physics rate and contact times
