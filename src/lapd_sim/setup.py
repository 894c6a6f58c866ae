from setuptools import find_packages, setup

package_name = 'lapd_sim'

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
    description='Offline closed-loop simulation, scenarios, metrics and figures for lapd.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'lapd-monitor-node = lapd_sim.monitor_node:main',
            'lapd-controllers-node = lapd_sim.controllers_node:main',
            'lapd-sim = lapd_sim.cli:main',
        ],
    },
)
