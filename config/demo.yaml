# Overrides that `haptic-anatomy demo` (and `make demo`) loads after config/simulator.yaml,
# config/bridge.yaml and config/virtual_device.yaml (each node reads its own section).
#
# The probing target. With config/bridge.yaml (scene = 2 x device + (0, 0, 0.03) m) the target of
# config/virtual_device.yaml lands on the liver's anterior surface at rest, scene
# (-0.07, 0.065, 0.06); but the default scene's liver sags under gravity (posterior, -y) within
# its first second of simulated time, by 4-5 cm held at its dome only and still about 2 cm with
# a posterior anchor too, and sways by millimetres after: that stroke (down to y = 0.055) never
# reaches it. The right kidney lies on the posterior wall and stays within 1.5 mm of its rest
# place: its anterior surface at scene x = -0.09, z = -0.05 is at y = -0.026 m, with no organ
# above it. The tool (a 5 mm sphere) touches it with its centre at scene y = -0.021, device
# (-0.045, -0.0105, -0.04); it rests 2 cm (scene) above and presses 8 mm (scene) in.
virtual_device:
  ros__parameters:
    target: [-0.045, -0.0105, -0.04]    # m, device frame
    press_direction: [0.0, -1.0, 0.0]   # downward (device y is up, scene y is anterior)
    approach: 0.01                      # m, device frame (2 cm in the scene)
    depth: 0.004                        # m, device frame (8 mm in the scene)

simulator:
  ros__parameters:
    diagnostics_rate: 2.0               # Hz: the demo reads the physics rate and contact times
