from glob import glob

from setuptools import find_packages, setup

package_name = 'fjm_controller'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/scenarios', glob('scenarios/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='fjm developers',
    maintainer_email='fjm@example.org',
    description='Adaptive finite-time synergetic controller, estimator, trajectories, metrics, nodes and tools.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'synergetic = fjm_controller.controller_node:main',
            'setpoint = fjm_controller.setpoint_node:main',
            'fjm-experiment = fjm_controller.experiment:main',
            'fjm-record = fjm_controller.recorder:main',
            'fjm-report = fjm_controller.report:main',
            'fjm-run = fjm_controller.runner:main',
            'fjm-compare = fjm_controller.compare:main',
            'fjm-composed = fjm_controller.composed:main',
        ],
    },
)
