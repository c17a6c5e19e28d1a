"""The demo: the workstation's nodes as supervised processes on a scene, probed and summarised."""
