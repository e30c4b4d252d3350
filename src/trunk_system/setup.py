"""Build script of the trunk_system ament_python package."""
from setuptools import find_packages, setup

package_name = 'trunk_system'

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
    description='The closed loop as a ROS 2 system: main job, reports, benchmarks.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'calibrate_cameras = trunk_system.calibrate:main',
            'demo = trunk_system.demo:main',
            'estimator_controller = trunk_system.composed:main',
            'run_nodes = trunk_system.nodesets:main',
            'param_docs = trunk_system.param_docs:main',
            'refresh_figures = trunk_system.figures:main',
            'bench_controller = trunk_system.bench_controller:main',
            'bench_kinematics = trunk_system.bench_kinematics:main',
            'bench_loop = trunk_system.bench_loop:main',
            'bench_publish = trunk_system.bench_publish:main',
            'bench_link = trunk_system.bench_link:main',
            'watch = trunk_system.watch:main',
            'bench_record = trunk_system.bench_record:main',
            'bench_sim = trunk_system.bench_sim:main',
            'bench_vision = trunk_system.bench_vision:main',
            'eval_controller = trunk_system.eval_controller:main',
            'eval_loop = trunk_system.eval_loop:main',
            'eval_vision = trunk_system.eval_vision:main',
            'fuzz_nodes = trunk_system.fuzz_nodes:main',
        ],
    },
)
