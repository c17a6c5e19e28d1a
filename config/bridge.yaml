# haptic_bridge parameters: `haptic_bridge --ros-args --params-file config/bridge.yaml`.
# Every parameter is described, with its range, by `ros2 param describe /haptic_bridge NAME`.
# A lab's own device: a file of its own loaded after this one (`--params-file` again, or the
# launch file's bridge_params:=FILE) that sets what differs (README.md: "Connecting a real
# device").
# The node's defaults (haptic_bridge/mapping.py MAPPING_DEFAULTS, safety.py SafetyLimits) are a
# neutral map bounded to a metre cube and a Touch's limits; this file sets the mapping for a
# Geomagic Touch on the default scene (scale, offset, workspace differ from the defaults).
# Frames: device = the stylus frame of measured_cp (a Geomagic Touch: x right, y up, z toward the
# user); scene = the organs' frame of the default scene (RAS: x patient right, y anterior, z
# superior; the patient lies supine, so anterior is up, like the device's y).
haptic_bridge:
  ros__parameters:
    device_frame: device                # the driver's header.frame_id (other frames: refused)
    scene_frame: scene
    # p_scene = scale * R(rotation_rpy) p_device + offset, clamped into the workspace box.
    # A Touch workspace (about 16 x 12 x 7 cm) at scale 2 spans the 33 x 24 cm abdomen.
    scale: 2.0
    rotation_rpy: [0.0, 0.0, 0.0]       # rad, device -> scene
    offset: [0.0, 0.0, 0.03]            # m, scene position of the device origin
    workspace_min: [-0.175, -0.13, -0.10]   # m, scene frame: the default scene's field of view
    workspace_max: [0.175, 0.13, 0.16]
    max_step: 0.01                      # m per device sample (pose jump limit)
    # Force: rotated back into the device frame, not divided by scale (tissue feels `scale`
    # times stiffer per device metre; force_scale 0.5 would keep its apparent stiffness).
    force_scale: 1.0
    # Device limits (Geomagic Touch: 3.3 N peak, 0.88 N continuous) and the watchdog.
    peak_force: 3.3                     # N
    continuous_force: 0.88              # N (0: no continuous limit)
    continuous_window: 30.0             # s, time constant of the RMS force
    max_force_rate: 200.0               # N/s, in device time (the answered poses' stamps)
    max_output_interval: 0.002          # s, device time one command is granted: <= 0.4 N a step
    force_travel: 10.0                  # N, oscillation limit: force travel at the full rate,
    force_travel_rate: 20.0             # N/s, then this on average (a 10 Hz swing: <= 1 N p-p)
    peak_torque: 0.0                    # N m (3-DoF device: no torque)
    max_torque_rate: 1.0                # N m/s
    feedback_timeout: 0.05              # s without simulator feedback -> ramp to zero
    pose_timeout: 0.05                  # s without device poses -> ramp to zero
    stale_ramp_time: 0.02               # s, peak -> zero when stale
    watchdog_rate: 200.0                # Hz (100 or more), ramp messages when device poses stop
    clutch_button: -1                   # Joy button index of the clutch (-1: none)
    wrench_adapter: false               # also geometry_msgs/Wrench on servo_cf_wrench (Touch X)
    array_adapter: 0                    # Float64MultiArray on servo_cf_array: 0, 3 or 6 values
    command_deadline: 0.02              # s, QoS deadline offered on the device outputs
    diagnostics_rate: 1.0               # Hz on /diagnostics (0: none)
