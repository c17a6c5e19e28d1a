# virtual_device parameters: `virtual_device --ros-args --params-file config/virtual_device.yaml`.
# Device frame, metres and seconds. With config/bridge.yaml (scale 2, offset (0, 0, 0.03)) the
# target lands at scene (0.0678, 0.0720, 0.0645): where the centre of the 8 mm tool of
# config/simulator.yaml touches the anterior face of the default scene's liver, the point that
# `haptic-anatomy demo` computes from the model (its probe_settings, probe_organ liver). The
# stylus starts 2 cm (scene) above it and presses 8 mm in. A fixed target does not follow the
# scene: re-derive it when the organs move (test_virtual_device checks that it still presses the
# liver); the demo passes its computed target instead.
virtual_device:
  ros__parameters:
    device_frame: device
    rate: 1000.0                        # Hz, poses and hand integration
    target: [0.03391, 0.03602, 0.01727] # m, device frame
    press_direction: [0.0, -1.0, 0.0]   # downward (device y is up)
    approach: 0.01                      # m before the target at rest (2 cm in the scene)
    depth: 0.004                        # m beyond the target at its deepest (8 mm in the scene)
    press_time: 1.0                     # s
    hold_time: 1.0                      # s
    release_time: 1.0                   # s
    rest_time: 0.5                      # s
    cycles: 0                           # 0: repeat until stopped
    # Or play a TRAJ.csv (t,x,y,z[,qx,qy,qz,qw], the format of `haptic-anatomy simulate`), read
    # as device-frame poses, instead of the pattern above.
    trajectory: ''                      # path; empty: the probing pattern
    trajectory_units: m                 # m, cm or mm
    loop: false                         # repeat the trajectory when it ends
    # The hand holding the stylus: mass-spring-damper toward the pattern's set-point. The node
    # refuses a hand its integrator cannot hold: 1 / rate must be under 4 m / (c + sqrt(c^2 +
    # 4 m k)) (24 ms with these values).
    hand_model: true
    hand_mass: 0.1                      # kg
    hand_stiffness: 200.0               # N/m
    hand_damping: 6.0                   # N s/m (about 0.67 of critical)
    max_deviation: 0.05                 # m from the set-point before the hand is reset
    force_limit: 20.0                   # N, device wrenches clamped before the hand feels them
    # A dead or hung bridge: with no device command for command_timeout the applied force ramps
    # to zero over command_ramp_time (zero 60 ms after the last command), as a real driver must.
    # command_timeout is also the QoS deadline requested on servo_cf: it must be at least the
    # bridge's command_deadline (20 ms), or the two are incompatible and no command arrives (as
    # from a publisher that offers no deadline, e.g. `ros2 topic pub`).
    command_timeout: 0.04               # s
    command_ramp_time: 0.02             # s (0: a step)
