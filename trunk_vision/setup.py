"""Build script of the trunk_vision ament_python package."""
from setuptools import find_packages, setup

package_name = 'trunk_vision'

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
    description='Shape of a continuum robot from one fixed camera.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'shape_estimator = trunk_vision.shape_estimator_node:main',
        ],
    },
)
