from glob import glob

from setuptools import find_packages, setup

package_name = 'tank_bringup_scripts'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name: ['static/*.html', 'static/*.js', 'static/*.css']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + package_name + '/config/scenarios', glob('config/scenarios/*.yaml')),
        ('share/' + package_name + '/config/campaigns', glob('config/campaigns/*.yaml')),
        ('share/' + package_name + '/config/foxglove', glob('config/foxglove/*.json')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='Tank MPC maintainers',
    maintainer_email='maintainers@example.org',
    description='Scenario runner, reference publisher, recorder and report scripts for the tank MPC stack.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'simulate = tank_bringup_scripts.simulate:main',
            'run = tank_bringup_scripts.run:main',
            'report = tank_bringup_scripts.report:main',
            'compare = tank_bringup_scripts.compare:main',
            'reference_publisher = tank_bringup_scripts.reference_publisher:main',
            'recorder = tank_bringup_scripts.recorder:main',
            'fleet = tank_bringup_scripts.fleet:main',
            'campaign = tank_bringup_scripts.campaign:main',
            'live = tank_bringup_scripts.live:main',
        ],
    },
)
