# simulator parameters: `simulator --ros-args --params-file config/simulator.yaml`.
# Every parameter is described, with its range, by `ros2 param describe /simulator NAME`.
# The node also sets two read-only parameters for the session recorder: scene_path (the scene
# file loaded, absolute) and model_hash (the model's content hash).
simulator:
  ros__parameters:
    scene: ''                   # scene YAML; empty: the package's config/scenes/default.yaml
    integrator: implicit        # implicit (unconditionally stable, default) or explicit
    dt: 0.001                   # s, physics time step
    physics_rate: 1000.0        # Hz, steps per second of wall time; if a step takes longer than
                                # 1 / physics_rate, the real-time factor drops below 1, the
                                # diagnostics warn, and the force between steps comes from the
                                # last step's linear contact model (still answered on every pose)
    physics_nice: 10            # nice value of the physics thread (Linux, 0-19): when the CPU is
                                # short, the pose answers and the bridge and device processes run
                                # first, and the physics slows down instead
    tool_shape: sphere          # sphere, capsule or mesh
    tool_radius: 0.008          # m (sphere, capsule). Contact is with the particles: a tool
                                # smaller than their spacing (8 mm on the default scene's
                                # liver) holds one at a time and slips in between them when
                                # pressed about its radius deep
    tool_length: 0.02           # m (capsule: along the tool's +z, toward the hand)
    tool_mesh: ''               # closed mesh file in the tool frame (tool_shape mesh)
    tool_mesh_units: m          # m, cm or mm
    particles_rate: 60.0        # Hz, sensor_msgs/PointCloud2 on particles (0: none)
    surfaces_rate: 20.0         # Hz, visualization_msgs/MarkerArray on organ_surfaces (0: none)
    diagnostics_rate: 1.0       # Hz, /diagnostics (0: none)
