"""
Workspace tests: the workspace's DDS settings, a domain per test.

trunk_tools and trunk_system are imported installed (colcon builds them; run the
tests through src/run_tests, which sets the workspace up first).

``dds_domain(salt)`` gives each test its own ROS_DOMAIN_ID (trunk_kinematics.testing's
test_domain_id, salted, and distinct from every domain already handed out in this
process) and returns the environment for the test's subprocesses.
"""

import os

import pytest
from trunk_tools.dds import apply_dds_environment, dds_environment

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The profile must be in the environment before any rclpy Context is made here.
apply_dds_environment()

_USED_DOMAINS = set()


def dds_domain(salt: str) -> dict:
    """Isolate this process on a fresh domain; return the env for its subprocesses."""
    from trunk_kinematics.testing import isolate_dds, test_domain_id
    domain = test_domain_id(salt)
    extra = 0
    while domain in _USED_DOMAINS and extra < 100:
        extra += 1
        domain = test_domain_id(salt + '#' * extra)
    _USED_DOMAINS.add(domain)
    isolate_dds(domain)
    env = dds_environment(domain_id=domain)
    env['PYTHONUNBUFFERED'] = '1'
    return env


# --- closed-loop helpers (test_closed_loop, test_replay, test_main_job) ---------------

class NotConverged(AssertionError):
    """The closed loop did not reach the goal within its limits."""


def wait_until(condition, timeout: float, period: float = 0.02) -> bool:
    """Poll ``condition()`` until it holds or ``timeout`` s pass (trunk_tools.launch's)."""
    from trunk_tools.launch import wait_until as poll
    return poll(condition, timeout, period)


class LoopWatch:
    """
    The test's side of a closed loop: a LoopMonitor and a probe on a private context.

    The monitor publishes the goal and the obstacles (latched) and records the ground
    truth; the probe records every estimate (stamp, q) and every command (stamp, qdot)
    and reads parameters of the running nodes through their parameter services. One
    executor spins both in a thread.
    """

    def __init__(self, domain: int, config, p_d, obstacles=(), watch_images: bool = True):
        """Keep the set-up; nothing starts before ``__enter__``."""
        self.domain, self.config, self.p_d = domain, config, p_d
        self.obstacles, self.watch_images = obstacles, watch_images
        self.estimates, self.commands = [], []

    def __enter__(self) -> 'LoopWatch':
        """Start the context, the monitor, the probe and the spinning thread."""
        import threading
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import JointState
        from trunk_kinematics.ros_interface import joint_state_vector, stamp_to_seconds
        from trunk_system.monitor import LoopMonitor, WATCH_QOS

        self.lock = threading.Lock()
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        self.monitor = LoopMonitor(self.config, self.p_d, self.obstacles,
                                   watch_images=self.watch_images, context=self.context)
        self.probe = Node('loop_probe', context=self.context)
        names = self.monitor.names

        def keep(store, field):
            def callback(msg):
                v, problem = joint_state_vector(msg, names, field)
                if problem is None:
                    with self.lock:
                        store.append((stamp_to_seconds(msg.header.stamp), v))
            return callback

        self.probe.create_subscription(JointState, 'trunk/joint_states',
                                       keep(self.estimates, 'position'), WATCH_QOS)
        self.probe.create_subscription(JointState, 'trunk/velocity_command',
                                       keep(self.commands, 'velocity'), WATCH_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.monitor)
        self.executor.add_node(self.probe)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        """Stop spinning, destroy the nodes, shut the context down."""
        import rclpy
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(timeout=5.0)
        for node in (self.probe, self.monitor):
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def truth(self):
        """Return (t (T,), q (T, 2N)) of the ground truth received, by stamp."""
        import numpy as np
        with self.monitor.lock:
            data = sorted(self.monitor.truth, key=lambda s: s[0])
        n = self.monitor.model.n_joints
        return (np.array([t for t, _ in data]),
                np.array([q for _, q in data]).reshape(-1, n))

    def series(self, which: str):
        """Return (t, values) of 'estimates' or 'commands', in arrival order."""
        import numpy as np
        with self.lock:
            data = list(getattr(self, which))
        n = self.monitor.model.n_joints
        return (np.array([t for t, _ in data]),
                np.array([v for _, v in data]).reshape(-1, n))

    def sim_time(self):
        """Return the latest ground-truth stamp (s), or None."""
        err = self.monitor.true_error()
        return None if err is None else err[0]

    def parameters(self, node_name: str, names, timeout: float = 15.0) -> dict:
        """Read a running node's parameters through its get_parameters service."""
        import time
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python
        client = self.probe.create_client(GetParameters, f'/{node_name}/get_parameters')
        try:
            deadline = time.monotonic() + timeout
            while not client.wait_for_service(timeout_sec=0.1):
                if time.monotonic() > deadline:
                    raise AssertionError(f'no parameter service of {node_name}')
            future = client.call_async(GetParameters.Request(names=list(names)))
            if not wait_until(future.done, max(0.1, deadline - time.monotonic())):
                raise AssertionError(f'{node_name}/get_parameters did not answer')
            values = future.result().values
            return {n: parameter_value_to_python(v) for n, v in zip(names, values)}
        finally:
            self.probe.destroy_client(client)


def closed_loop_nodes(output_dir: str, domain: int, frame_rate: float, params_file: str,
                      sim_parameters=None, pixel_noise: float = 1.0,
                      one_process: bool = False):
    """
    Return the main job's simulator, estimator and controller as a NodeSet (not started).

    ``one_process``: the estimator and the controller as trunk_system's
    estimator_controller (one child of that name).
    """
    from trunk_system.nodesets import add_estimator_and_controller
    from trunk_tools.launch import NodeSet
    nodes = NodeSet(output_dir, domain_id=domain)
    nodes.add_node('simulator', 'trunk_sim', 'simulator', params_file=params_file,
                   parameters={'frame_rate': float(frame_rate), 'clock_mode': 'lockstep',
                               'pixel_noise': float(pixel_noise), **(sim_parameters or {})})
    add_estimator_and_controller(nodes, params_file, {'use_sim_time': True},
                                 {'use_sim_time': True}, one_process=one_process)
    return nodes


def log_tails(nodes, lines: int = 15) -> str:
    """Return every child's log tail, one block per child."""
    return '\n'.join(f'--- {name} (exit {c.returncode}) ---\n{nodes.log_tail(name, lines)}'
                     for name, c in nodes.children.items())


@pytest.fixture
def measure(request):
    """
    Give a function that keeps a measured figure (name, value) with the test's report.

    The figures go into the test item's user_properties and, when the environment sets
    TRUNK_TEST_MEASUREMENTS to a file, are appended there as JSON lines.
    """
    import json

    def keep(name: str, value) -> None:
        request.node.user_properties.append((name, value))
        path = os.environ.get('TRUNK_TEST_MEASUREMENTS')
        if path:
            with open(path, 'a', encoding='utf-8') as f:
                f.write(json.dumps({'test': request.node.name, name: value},
                                   default=str) + '\n')
    return keep
