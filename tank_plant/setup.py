from glob import glob

from setuptools import find_packages, setup

package_name = 'tank_plant'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='Tank MPC maintainers',
    maintainer_email='maintainers@example.org',
    description='The conical liquid storage tank: its model and parameters (pure Python) and the simulated plant node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'plant = tank_plant.plant_node:main',
            'opcua_bridge = tank_plant.opcua_bridge:main',
        ],
    },
)
