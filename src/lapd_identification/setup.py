from setuptools import find_packages, setup

package_name = 'lapd_identification'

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
    description='Parameter identification (paper Sec. 2.3) for the lapd laser cladding cell.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'lapd-identify = lapd_identification.cli:main',
            'lapd-experiment-node = lapd_identification.experiment_node:main',
        ],
    },
)
