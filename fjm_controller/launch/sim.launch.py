"""Sim + controller + setpoint (+ optional recorder) on a ROS 2 Jazzy install.

    ros2 launch fjm_controller sim.launch.py
    ros2 launch fjm_controller sim.launch.py profile:=paper-cosine controller:=pid disturbance:=0.0
    ros2 launch fjm_controller sim.launch.py record:=true bag:=out/my_bag
    ros2 launch fjm_controller sim.launch.py composed:=true   # sim + controller in one process

Parameters come from the YAML files of fjm_description (share/fjm_description/config), loaded
as ``--params-file`` into every node, as ``fjm-run`` does. DDS discovery follows the
environment: export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST to keep it on this machine.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    config = PathJoinSubstitution([FindPackageShare('fjm_description'), 'config'])
    plant = PathJoinSubstitution([config, 'plant.yaml'])
    synergetic = PathJoinSubstitution([config, 'synergetic.yaml'])
    pid = PathJoinSubstitution([config, 'pid.yaml'])

    args = [
        DeclareLaunchArgument('controller', default_value='synergetic',
                              description='synergetic | synergetic-nonadaptive | pid | lqr'),
        DeclareLaunchArgument('profile', default_value='paper-step',
                              description='setpoint profile: paper-step | paper-cosine | smooth-steps | '
                                          'constant | yaml'),
        DeclareLaunchArgument('profile_file', default_value='',
                              description='YAML profile for profile:=yaml'),
        DeclareLaunchArgument('disturbance', default_value='50.0',
                              description='constant disturbance torque of the sim from its start, N*m (it acts '
                                          'while the drive outputs a voltage)'),
        DeclareLaunchArgument('fault_policy', default_value='recover',
                              description='recover: transient faults clear by themselves | latch: every fault '
                                          'waits for ~/enable true'),
        DeclareLaunchArgument('composed', default_value='false',
                              description='run the plant and the controller as two nodes in one process '
                                          '(fjm-composed: one executor, lower sample -> command latency)'),
        DeclareLaunchArgument('record', default_value='false',
                              description='also record every contract topic with fjm-record (MCAP)'),
        DeclareLaunchArgument('bag', default_value='fjm_bag',
                              description='bag directory for record:=true (must not exist)'),
    ]

    separate = UnlessCondition(LaunchConfiguration('composed'))
    sim = Node(
        package='fjm_sim', executable='sim', output='screen', condition=separate,
        parameters=[plant, synergetic,
                    {'disturbance.kind': 'constant',
                     'disturbance.value': ParameterValue(LaunchConfiguration('disturbance'), value_type=float)}])
    controller = Node(
        package='fjm_controller', executable='synergetic', output='screen', condition=separate,
        parameters=[plant, synergetic, pid, {'controller': LaunchConfiguration('controller'),
                                             'fault_policy': LaunchConfiguration('fault_policy')}])
    # composed:=true: the same two nodes (/sim, /synergetic) in one process; the files go to both,
    # each node's own values through its argument string
    composed = Node(
        package='fjm_controller', executable='fjm-composed', output='screen',
        condition=IfCondition(LaunchConfiguration('composed')),
        parameters=[plant, synergetic, pid],
        arguments=[['--plant-args=--ros-args -p disturbance.kind:=constant -p disturbance.value:=',
                    LaunchConfiguration('disturbance')],
                   ['--controller-args=--ros-args -p controller:=', LaunchConfiguration('controller'),
                    ' -p fault_policy:=', LaunchConfiguration('fault_policy')]])
    setpoint = Node(
        package='fjm_controller', executable='setpoint', output='screen',
        parameters=[synergetic, {'profile': LaunchConfiguration('profile'),
                                 'profile_file': LaunchConfiguration('profile_file')}])
    recorder = Node(
        package='fjm_controller', executable='fjm-record', output='screen',
        arguments=['-o', LaunchConfiguration('bag')],
        condition=IfCondition(LaunchConfiguration('record')))

    return LaunchDescription(args + [recorder, sim, controller, composed, setpoint])
