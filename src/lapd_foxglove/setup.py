from setuptools import find_packages, setup

package_name = 'lapd_foxglove'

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
    description='Live view of a lapd run: the graph topics over the Foxglove WebSocket protocol '
                '(ros2msg schemas, CDR).',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'lapd-foxglove-node = lapd_foxglove.bridge_node:main',
        ],
    },
)
