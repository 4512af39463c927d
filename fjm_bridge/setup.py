from glob import glob

from setuptools import find_packages, setup

package_name = 'fjm_bridge'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml', 'PROTOCOL.md', 'README.md']),
        # the MCU sources, so an installed fjm-emulator can build its host binary
        ('share/' + package_name + '/firmware', ['firmware/Makefile']),
        ('share/' + package_name + '/firmware/include', glob('firmware/include/*.h')),
        ('share/' + package_name + '/firmware/src', glob('firmware/src/*.c')),
        ('share/' + package_name + '/firmware/host', glob('firmware/host/*.c')),
        ('share/' + package_name + '/firmware/tests', glob('firmware/tests/*.c')),
        ('share/' + package_name + '/firmware/vectors', glob('firmware/vectors/*.txt') + glob('firmware/vectors/*.py')),
        ('share/' + package_name + '/firmware/board', glob('firmware/board/*.h')),
        ('share/' + package_name + '/firmware/board/nucleo_f411re', glob('firmware/board/nucleo_f411re/*.c')),
        ('share/' + package_name + '/firmware/board/netduinoplus2_rig', glob('firmware/board/netduinoplus2_rig/*.c')),
        ('share/' + package_name + '/firmware/board/virtual_rig', glob('firmware/board/virtual_rig/*.[ch]')),
        ('share/' + package_name + '/firmware/startup', glob('firmware/startup/*.c')),
        ('share/' + package_name + '/firmware/linker', glob('firmware/linker/*.ld')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='fjm developers',
    maintainer_email='fjm@example.org',
    description='Serial bridge to the STM32 (COBS + CRC-16 protocol), MCU firmware sources and device emulator.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'serial_bridge = fjm_bridge.bridge_node:main',
            'fjm-emulator = fjm_bridge.emulator:main',
        ],
    },
)
