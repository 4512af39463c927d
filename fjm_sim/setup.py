
from setuptools import find_packages, setup

package_name = 'fjm_sim'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='fjm developers',
    maintainer_email='fjm@example.org',
    description='Flexible-joint manipulator plant (eq. 7), encoder model and the real-time sim node.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'sim = fjm_sim.sim_node:main',
        ],
    },
)
