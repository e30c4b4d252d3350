"""Build script of the trunk_kinematics ament_python package."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'trunk_kinematics'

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
    maintainer='trunk workspace maintainers',
    maintainer_email='trunk-maintainers@example.org',
    description='Constant-curvature kinematics of an N-section continuum robot.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'shape_publisher = trunk_kinematics.shape_publisher_node:main',
        ],
    },
)
