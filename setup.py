"""ament_python package muscle_naf: the simulation node, the NAF agent node and their tools."""
from glob import glob

from setuptools import setup

PACKAGE = 'muscle_naf'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=['muscle_sim_node', 'muscle_sim_node.skeleton', 'naf_agent_node', 'muscle_naf'],
    # the C++ update kernel's source, compiled at first use (naf_agent_node/kernel.py)
    package_data={'naf_agent_node': ['csrc/*.cpp']},
    data_files=[
        # The ament index marker is how ros2 run / get_package_prefix find the package.
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
        ('share/' + PACKAGE + '/config/layouts', glob('config/layouts/*.yaml')),
        ('share/' + PACKAGE + '/config/models', glob('config/models/*.yaml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='muscle_naf developers',
    maintainer_email='muscle-naf@example.com',
    description='NAF reinforcement learning of muscle excitations, as ROS 2 nodes.',
    license='Apache-2.0',
    # setuptools >= 72 ignores tests_require; colcon reads this extra instead.
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'muscle_sim_node = muscle_naf.sim_node:main',
            'naf_agent_node = muscle_naf.agent_node:main',
            'episode_recorder = muscle_naf.recorder:main',
            'muscle_naf_bringup = muscle_naf.bringup:entry',
            'muscle_naf_stack = muscle_naf.stack_process:main',
            'bag_replay = muscle_naf.bag_replay:main',
            'bag_report = muscle_naf.bag_report:main',
            'bag_recover = muscle_naf.bag_recover:main',
        ],
    },
)
