from glob import glob

from setuptools import find_packages, setup

package_name = 'tank_mpc'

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
    description='Nonlinear (CasADi) and linear (OSQP) MPC of the conical tank level and the controller node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'controller = tank_mpc.controller_node:main',
            'build_solvers = tank_mpc.build_solvers:main',
        ],
    },
)
