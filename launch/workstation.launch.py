"""The workstation on a real ROS 2 Jazzy install: simulator, haptic_bridge, virtual_device and,
with ``record:=true``, the session_recorder.

    ros2 launch haptic_anatomy workstation.launch.py [scene:=/path/scene.yaml]
        [virtual_device:=false]   # with a real device driver publishing measured_cp
        [device_pose:=TOPIC] [device_wrench:=TOPIC] [device_array:=TOPIC] [joy:=TOPIC]
        [bridge_params:=/path/my_device.yaml]
        [record:=true] [sessions:=/path/folder]

The nodes, in order, and their parameter files in the package share's config/ come from
``haptic_anatomy.workstation_nodes.NODES``, the table the demo starts from too; ``bridge_params``
is a lab's own parameter file of the bridge (device_frame, mapping, force limits, clutch:
README.md, "Connecting a real device"), loaded after config/bridge.yaml, so it overrides what it
sets. The recorder records the simulator's model hash from the simulator's parameters; the session
re-simulates exactly when the recorder is up before the first tool pose (``haptic-anatomy
resimulate`` says when it is not). A real driver connects by remapping its topics onto measured_cp
(PoseStamped in), servo_cf (WrenchStamped out) or servo_cf_array (Float64MultiArray out, with the
bridge's array_adapter: a ros2_control forward command controller), and joy (sensor_msgs/Joy in,
the clutch), e.g. ``device_pose:=/touch/measured_cp``.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from haptic_anatomy.workstation_nodes import NODES
from soft_tissue_sim.resources import PACKAGE


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory(PACKAGE)
    config = os.path.join(share, 'config')
    scene = LaunchConfiguration('scene')
    device_pose = LaunchConfiguration('device_pose')
    device_wrench = LaunchConfiguration('device_wrench')
    device_topics = [('measured_cp', device_pose), ('servo_cf', device_wrench),
                     ('joy', LaunchConfiguration('joy'))]
    params = {name: os.path.join(config, file) for name, _, file in NODES}
    bridge_topics = [*device_topics, ('servo_cf_array', LaunchConfiguration('device_array'))]
    # each node's own parameters (after its file in config/), remappings and condition
    setup = {
        'session_recorder': {'parameters': [{'scene_path': scene,
                                             'output_dir': LaunchConfiguration('sessions')}],
                             'remappings': device_topics,
                             'condition': IfCondition(LaunchConfiguration('record'))},
        'simulator': {'parameters': [{'scene': scene}]},
        'haptic_bridge': {'parameters': [LaunchConfiguration('bridge_params')],
                          'remappings': bridge_topics},
        'virtual_device': {'remappings': [('measured_cp', device_pose),
                                          ('servo_cf', device_wrench)],
                           'condition': IfCondition(LaunchConfiguration('virtual_device'))},
    }
    return LaunchDescription([
        DeclareLaunchArgument('scene', default_value=os.path.join(config, 'scenes', 'default.yaml'),
                              description='scene file the simulator loads'),
        DeclareLaunchArgument('virtual_device', default_value='true',
                              description='start the virtual device (false with a real one)'),
        DeclareLaunchArgument('device_pose', default_value='measured_cp',
                              description='topic of the device pose (PoseStamped)'),
        DeclareLaunchArgument('device_wrench', default_value='servo_cf',
                              description='topic of the device wrench (WrenchStamped)'),
        DeclareLaunchArgument('device_array', default_value='servo_cf_array',
                              description='topic of the device force as Float64MultiArray (the '
                                          'bridge parameter array_adapter: 3 or 6)'),
        DeclareLaunchArgument('joy', default_value='joy',
                              description='topic of the device buttons (sensor_msgs/Joy): the '
                                          'clutch, with the bridge parameter clutch_button'),
        DeclareLaunchArgument('bridge_params', default_value=params['haptic_bridge'],
                              description='a parameter file of the bridge loaded after '
                                          'config/bridge.yaml (default: that file alone)'),
        DeclareLaunchArgument('record', default_value='false',
                              description='record the session (session_recorder)'),
        DeclareLaunchArgument('sessions', default_value='.',
                              description='folder of the session files'),
        *(Node(package=PACKAGE, executable=name, name=name, output='screen',
               parameters=[params[name], *setup[name].get('parameters', [])],
               remappings=setup[name].get('remappings'), condition=setup[name].get('condition'))
          for name, _, _ in NODES),
    ])
