"""Build script of the trunk_tools ament_python package."""
from setuptools import find_packages, setup

package_name = 'trunk_tools'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # The workspace's Fast DDS profiles live next to dds.py, which finds them there.
    package_data={package_name: ['fastdds_profile.xml', 'fastdds_udp_profile.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='trunk workspace maintainers',
    maintainer_email='trunk-maintainers@example.org',
    description='System tooling of the trunk workspace: record, play, run, launch.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'record = trunk_tools.recorder:main',
            'play = trunk_tools.player:main',
            'run = trunk_tools.run:main',
        ],
    },
)
