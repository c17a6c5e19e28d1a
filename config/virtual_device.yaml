# virtual_device parameters: `virtual_device --ros-args --params-file config/virtual_device.yaml`.
# Device frame, metres and seconds. With config/bridge.yaml (scale 2, offset (0, 0, 0.03)) the
# target lands at about scene (0.07, 0.065, 0.06), on the anterior surface of the default
# scene's liver (right lobe): the stylus starts 2 cm (scene) above it and presses 1 cm in.
virtual_device:
  ros__parameters:
    device_frame: device
    rate: 1000.0                        # Hz, poses and hand integration
    target: [0.035, 0.0325, 0.015]      # m, device frame
    press_direction: [0.0, -1.0, 0.0]   # downward (device y is up)
    approach: 0.01                      # m before the target at rest
    depth: 0.005                        # m beyond the target at the deepest point
    press_time: 1.0                     # s
    hold_time: 1.0                      # s
    release_time: 1.0                   # s
    rest_time: 0.5                      # s
    cycles: 0                           # 0: repeat until stopped
    # Or play a TRAJ.csv (t,x,y,z[,qx,qy,qz,qw], the format of `haptic-anatomy simulate`), read
    # as device-frame poses, instead of the pattern above.
    trajectory: ''                      # path; empty: the probing pattern
    trajectory_units: m                 # m or mm
    loop: false                         # repeat the trajectory when it ends
    # The hand holding the stylus: mass-spring-damper toward the pattern's set-point.
    hand_model: true
    hand_mass: 0.1                      # kg
    hand_stiffness: 200.0               # N/m
    hand_damping: 6.0                   # N s/m (about 0.67 of critical)
    max_deviation: 0.05                 # m from the set-point before the hand is reset
    force_limit: 20.0                   # N, device wrenches clamped before the hand feels them
    force_timeout: 0.1                  # s, an older device wrench counts as zero
