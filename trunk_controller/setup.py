"""Build script of the trunk_controller ament_python package."""
from setuptools import find_packages, setup

package_name = 'trunk_controller'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='trunk workspace maintainers',
    maintainer_email='trunk-maintainers@example.org',
    description='Setpoint regulation of a continuum robot tip with null-space subtasks.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'controller = trunk_controller.controller_node:main',
        ],
    },
)
