from glob import glob

from setuptools import find_packages, setup

package_name = 'tank_estimator'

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
    description='Offset-free estimation of level and inflow disturbance (EKF for the nonlinear, KF for the linear design model) and its node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'estimator = tank_estimator.estimator_node:main',
        ],
    },
)
