from setuptools import find_packages, setup

package_name = 'lapd_bag'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'tests']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='lapd maintainers',
    maintainer_email='maintainers@lapd.dev',
    description='rosbag2 (MCAP, metadata version 9) recorder, player, exporter and run report for the lapd graph.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'lapd-recorder-node = lapd_bag.recorder_node:main',
            'lapd-bag = lapd_bag.cli:main',
            'lapd-report = lapd_bag.report:main',
        ],
    },
)
