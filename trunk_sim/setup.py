"""Build script of the trunk_sim ament_python package."""
from setuptools import find_packages, setup

package_name = 'trunk_sim'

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
    description='The simulated Elephant Trunk (integrating robot) and its fixed camera.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'simulator = trunk_sim.simulator_node:main',
        ],
    },
)
