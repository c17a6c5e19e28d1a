<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>haptic_anatomy</name>
  <!-- The version: setup.py reads it here; soft_tissue_sim/__init__.py repeats it (checked by
       test/test_package.py). -->
  <version>0.1.0</version>
  <description>Soft-tissue simulation with force feedback for a haptic anatomy-teaching workstation:
    model building from CT/MRI labels or organ meshes, mass-spring physics, haptic bridge and session
    recording.</description>
  <maintainer email="haptic-anatomy@example.org">Haptic anatomy workstation team</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- Python libraries with a rosdep key -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rtree</exec_depend>
  <exec_depend>python3-skimage</exec_depend>
  <exec_depend>python3-meshio</exec_depend>
  <!-- Python libraries that rosdep cannot install on Jazzy: no definition in rosdistro's
       rosdep/python.yaml (or, python3-numba, none for Ubuntu 24.04), or a -pip key, which rosdep
       would pip-install into the system Python (refused there: PEP 668). `rosdep install` skips
       them (skip-keys), pip installs them from requirements-libraries.txt into a venv
       (README.md, "On a ROS 2 Jazzy install"). -->
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-lz4</exec_depend>
  <exec_depend>python3-zstandard</exec_depend>
  <exec_depend>python3-trimesh-pip</exec_depend>
  <exec_depend>python3-fcl-pip</exec_depend>
  <exec_depend>python3-fast-simplification-pip</exec_depend>
  <exec_depend>python3-gmsh-pip</exec_depend>
  <exec_depend>python3-nibabel</exec_depend>
  <exec_depend>python3-nrrd-pip</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <!-- no rosdep definition either: pip, requirements-libraries.txt -->
  <test_depend>python3-mcap-ros2-support-pip</test_depend>
  <test_depend>python3-rosbags-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
