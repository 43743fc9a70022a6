"""Train on a regular ROS 2 Jazzy install (ros2 launch is not available in the PyPI venv;
there, `muscle_naf_bringup train` starts the same executables with the same params files).

    ros2 launch muscle_naf train.launch.py env:=point2d_6 train_steps:=60000
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node


def generate_launch_description():
    share = get_package_share_directory('muscle_naf')
    env = LaunchConfiguration('env')
    run_dir = LaunchConfiguration('run_dir')
    sim_params = PythonExpression(["'", share, "/config/' + '", env, "' + '.yaml'"])
    return LaunchDescription([
        DeclareLaunchArgument('env', default_value='point2d_6', description='environment id'),
        DeclareLaunchArgument('train_steps', default_value='60000'),
        DeclareLaunchArgument('eval_episodes', default_value='500'),
        DeclareLaunchArgument('run_dir', default_value=os.path.join(os.getcwd(), 'runs', 'launch')),
        Node(package='muscle_naf', executable='muscle_sim_node', name='muscle_sim_node',
             parameters=[sim_params], output='screen'),
        Node(package='muscle_naf', executable='episode_recorder', name='episode_recorder',
             parameters=[{'output_dir': PythonExpression(["'", run_dir, "' + '/bags'"])}],
             output='screen'),
        Node(package='muscle_naf', executable='naf_agent_node', name='naf_agent_node',
             parameters=[{'mode': 'train',
                          'config': os.path.join(share, 'config', 'agent.yaml'),
                          'run_dir': run_dir,
                          'train_steps': LaunchConfiguration('train_steps'),
                          'eval_episodes': LaunchConfiguration('eval_episodes')}],
             output='screen'),
    ])
