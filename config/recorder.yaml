# session_recorder parameters: `session_recorder --ros-args --params-file config/recorder.yaml`.
# Every parameter is described, with its range, by `ros2 param describe /session_recorder NAME`.
# The file is an MCAP file in rosbag2's layout: `ros2 bag info FILE`, `ros2 bag play FILE`,
# Foxglove and `haptic-anatomy replay FILE` read it; `haptic-anatomy recover FILE` completes one
# whose recorder was killed.
session_recorder:
  ros__parameters:
    # Relative names resolve in the recorder's namespace; a topic is subscribed when it has a
    # publisher (its type comes from the graph), also if that publisher appears later.
    topics: [measured_cp, servo_cf, tool_pose, feedback_wrench, physics_step, simulator_events, joy,
             /diagnostics, particles, rest_particles, rest_surfaces]
    parameter_nodes: [simulator, haptic_bridge]   # their parameters go into the file
    best_effort_topics: ['servo_cf']    # subscribed best effort whatever is offered
    rate_limits: ['particles=10.0']     # 'topic=Hz': keep at most this rate, drop the rest
    output: ''                          # file to write; empty: <output_dir>/session_<id>.mcap
    output_dir: .
    session_id: ''                      # empty: UTC date-time + random suffix
    scene_path: ''                      # scene YAML, attached to the file (the simulator's)
    model_hash: ''                      # model content hash (the simulator's)
    chunk_period: 1.0                   # s: a chunk is written and fsynced this long after its
                                        # first message: a crash loses at most this, the
                                        # poll period and the time of a write
    chunk_max_bytes: 4194304            # a chunk is also written once this large
    compression: zstd                   # zstd, lz4 or none
    compression_level: 1
    fsync: true
    history_depth: 3000                 # reader history per topic: what a publisher resends
                                        # after a 1 s stall at 1 kHz, and 2 s of lag more
    poll_period: 0.05                   # s (the CPU it costs: haptic_anatomy/recorder_node.py)
    discovery_period: 0.05              # s: a topic that appears later loses up to this (at
                                        # 0.5 s the demo's first 152 device poses were lost);
                                        # a look costs about 5 us a missing topic
