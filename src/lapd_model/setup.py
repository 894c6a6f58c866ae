from glob import glob

from setuptools import find_packages, setup

package_name = 'lapd_model'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'tests']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        # Shared YAML parameters live in the workspace, outside the package dir
        # (path is relative to this setup.py; pip and colcon both run from here).
        ('share/' + package_name + '/config', sorted(glob('../../lapd_ws/config/*.yaml'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='lapd maintainers',
    maintainer_email='maintainers@lapd.dev',
    description='Shared laser-cladding process model and parameters for lapd.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'lapd-model = lapd_model.cli:main',
        ],
    },
)
