"""The workstation on a real ROS 2 Jazzy install: simulator, haptic_bridge, virtual_device and,
with ``record:=true``, the session_recorder.

    ros2 launch haptic_anatomy workstation.launch.py [scene:=/path/scene.yaml]
        [virtual_device:=false]   # with a real device driver publishing measured_cp
        [record:=true] [sessions:=/path/folder]

Parameters come from the package share (config/simulator.yaml, config/bridge.yaml,
config/virtual_device.yaml, config/recorder.yaml). The recorder records the simulator's model
hash from the simulator's parameters; the session re-simulates exactly when the recorder is up
before the first tool pose (``haptic-anatomy resimulate`` says when it is not). A real
driver connects by remapping its topics onto measured_cp (PoseStamped in) and servo_cf
(WrenchStamped out), e.g. ``device_pose:=/touch/measured_cp``.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = 'haptic_anatomy'


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory(PACKAGE)
    config = os.path.join(share, 'config')
    scene = LaunchConfiguration('scene')
    device_pose = LaunchConfiguration('device_pose')
    device_wrench = LaunchConfiguration('device_wrench')
    return LaunchDescription([
        DeclareLaunchArgument('scene', default_value=os.path.join(config, 'scenes', 'default.yaml'),
                              description='scene file the simulator loads'),
        DeclareLaunchArgument('virtual_device', default_value='true',
                              description='start the virtual device (false with a real one)'),
        DeclareLaunchArgument('device_pose', default_value='measured_cp',
                              description='topic of the device pose (PoseStamped)'),
        DeclareLaunchArgument('device_wrench', default_value='servo_cf',
                              description='topic of the device wrench (WrenchStamped)'),
        DeclareLaunchArgument('record', default_value='false',
                              description='record the session (session_recorder)'),
        DeclareLaunchArgument('sessions', default_value='.',
                              description='folder of the session files'),
        Node(package=PACKAGE, executable='session_recorder', name='session_recorder',
             output='screen', parameters=[os.path.join(config, 'recorder.yaml'),
                                          {'scene_path': scene,
                                           'output_dir': LaunchConfiguration('sessions')}],
             remappings=[('measured_cp', device_pose), ('servo_cf', device_wrench)],
             condition=IfCondition(LaunchConfiguration('record'))),
        Node(package=PACKAGE, executable='simulator', name='simulator', output='screen',
             parameters=[os.path.join(config, 'simulator.yaml'), {'scene': scene}]),
        Node(package=PACKAGE, executable='haptic_bridge', name='haptic_bridge', output='screen',
             parameters=[os.path.join(config, 'bridge.yaml')],
             remappings=[('measured_cp', device_pose), ('servo_cf', device_wrench)]),
        Node(package=PACKAGE, executable='virtual_device', name='virtual_device',
             output='screen', parameters=[os.path.join(config, 'virtual_device.yaml')],
             remappings=[('measured_cp', device_pose), ('servo_cf', device_wrench)],
             condition=IfCondition(LaunchConfiguration('virtual_device'))),
    ])
