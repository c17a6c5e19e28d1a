"""The workstation on a real ROS 2 Jazzy install: simulator, haptic_bridge and virtual_device.

    ros2 launch haptic_anatomy workstation.launch.py [scene:=/path/scene.yaml]
        [virtual_device:=false]   # with a real device driver publishing measured_cp

Parameters come from the package share (config/bridge.yaml, config/virtual_device.yaml). A real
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
