from setuptools import find_packages, setup

package_name = 'lapd_ancillary'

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
    description='Ancillary LQR feedback and tube computations for lapd tube-based NMPC.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'lapd-ancillary-node = lapd_ancillary.ancillary_node:main',
        ],
    },
)
