"""The real rig: serial bridge to the STM32 + controller + setpoint (+ optional recorder), ROS 2 Jazzy.

    ros2 launch fjm_controller hardware.launch.py port:=/dev/ttyACM0
    ros2 launch fjm_controller hardware.launch.py port:=/dev/ttyACM0 profile:=paper-cosine record:=true
    ros2 launch fjm_controller hardware.launch.py port:=/dev/ttyACM0 composed:=true   # one process

The bridge keeps the topic contract of the sim (``/joint_states`` in, ``/fjm/motor_voltage`` out),
so the controller and the setpoint are the same nodes as in sim.launch.py. Parameters come from
the YAML files of fjm_description (share/fjm_description/config).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    config = PathJoinSubstitution([FindPackageShare('fjm_description'), 'config'])
    plant = PathJoinSubstitution([config, 'plant.yaml'])
    synergetic = PathJoinSubstitution([config, 'synergetic.yaml'])
    pid = PathJoinSubstitution([config, 'pid.yaml'])

    args = [
        DeclareLaunchArgument('port', default_value='/dev/ttyACM0',
                              description='serial port of the STM32'),
        DeclareLaunchArgument('controller', default_value='synergetic',
                              description='synergetic | synergetic-nonadaptive | pid | lqr'),
        DeclareLaunchArgument('profile', default_value='paper-step',
                              description='setpoint profile: paper-step | paper-cosine | smooth-steps | '
                                          'constant | yaml'),
        DeclareLaunchArgument('profile_file', default_value='',
                              description='YAML profile for profile:=yaml'),
        DeclareLaunchArgument('composed', default_value='false',
                              description='run the plant and the controller as two nodes in one process '
                                          '(fjm-composed: one executor, lower sample -> command latency)'),
        DeclareLaunchArgument('record', default_value='false',
                              description='also record every contract topic with fjm-record (MCAP)'),
        DeclareLaunchArgument('bag', default_value='fjm_bag',
                              description='bag directory for record:=true (must not exist)'),
    ]

    separate = UnlessCondition(LaunchConfiguration('composed'))
    bridge = Node(
        package='fjm_bridge', executable='serial_bridge', output='screen', condition=separate,
        parameters=[plant, synergetic, {'port': LaunchConfiguration('port')}])
    controller = Node(
        package='fjm_controller', executable='synergetic', output='screen', condition=separate,
        parameters=[plant, synergetic, pid, {'controller': LaunchConfiguration('controller')}])
    # composed:=true: the same two nodes (/serial_bridge, /synergetic) in one process
    composed = Node(
        package='fjm_controller', executable='fjm-composed', output='screen',
        condition=IfCondition(LaunchConfiguration('composed')),
        parameters=[plant, synergetic, pid],
        arguments=[['--hardware=', LaunchConfiguration('port')],
                   ['--controller-args=--ros-args -p controller:=', LaunchConfiguration('controller')]])
    setpoint = Node(
        package='fjm_controller', executable='setpoint', output='screen',
        parameters=[synergetic, {'profile': LaunchConfiguration('profile'),
                                 'profile_file': LaunchConfiguration('profile_file')}])
    recorder = Node(
        package='fjm_controller', executable='fjm-record', output='screen',
        arguments=['-o', LaunchConfiguration('bag')],
        condition=IfCondition(LaunchConfiguration('record')))

    return LaunchDescription(args + [recorder, bridge, controller, composed, setpoint])
