"""
Helpers for in-process node tests: a private rclpy Context on a domain of its own.

Used by the tests of every package::

    with RosHarness() as ros:
        node = ros.add(ShapePublisher(context=ros.context))
        probe = ros.node('probe')
        ...
        assert ros.spin_until(lambda: got, timeout=5.0)

Waits are bounded: ``spin_until`` spins the harness's one executor until a condition
holds or the time-out passes, and returns whether the condition held.

``compiled_signatures`` and ``new_signatures`` tell the tests whether a call compiled a
new kind of a numba kernel (after ``warm_up()``, nothing in a node's loop may);
``in_fresh_interpreter`` runs such a check where no earlier test has compiled anything.
``burn_thread_cpu`` gives a thread a known amount of CPU time (the CPU accounting's tests).
"""

import os
import time
from typing import Callable, Dict, List, Optional, Set

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node


def burn_thread_cpu(seconds: float) -> None:
    """Use the calling thread's CPU for ``seconds`` of its own CPU time (not wall time)."""
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def compiled_signatures(*modules) -> Dict[str, Set[str]]:
    """Return the compiled signatures of every numba kernel of ``modules``, by name."""
    from numba.core.registry import CPUDispatcher
    out = {}
    for module in modules:
        for name in dir(module):
            f = getattr(module, name)
            if isinstance(f, CPUDispatcher):
                out[f'{module.__name__}.{name}'] = set(map(str, f.signatures))
    return out


def new_signatures(before: Dict[str, Set[str]], after: Dict[str, Set[str]]
                   ) -> Dict[str, Set[str]]:
    """Return the signatures in ``after`` that ``before`` lacks (both compiled_signatures)."""
    return {k: v - before.get(k, set()) for k, v in after.items() if v - before.get(k, set())}


def in_fresh_interpreter(func: Callable, *args):
    """
    Return ``func(*args)`` run in a new Python process (multiprocessing's spawn).

    For checks that depend on what the process compiled or loaded before: in a test
    session, an earlier test's call can compile the very kind a check means to catch.
    ``func`` must be a module-level function (the child imports its module) and its
    result picklable.
    """
    import multiprocessing

    with multiprocessing.get_context('spawn').Pool(1) as pool:
        return pool.apply(func, args)


def test_domain_id(salt: str = '') -> int:
    """Return a ROS_DOMAIN_ID for this test process (1..100), from pid and salt."""
    return 1 + (os.getpid() * 31 + sum(map(ord, salt))) % 100


def isolate_dds(domain_id: Optional[int] = None) -> int:
    """Set ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST for this process."""
    domain = test_domain_id() if domain_id is None else int(domain_id)
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return domain


class RosHarness:
    """A private Context, its own executor, and bounded spinning."""

    def __init__(self, domain_id: Optional[int] = None) -> None:
        """Pick the domain (default: one of this process's own)."""
        self.domain_id = isolate_dds(domain_id)
        self.context = Context()
        self.executor: Optional[SingleThreadedExecutor] = None
        self._nodes: List[Node] = []

    def __enter__(self) -> 'RosHarness':
        """Initialise the context and make the executor."""
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        return self

    def __exit__(self, *exc) -> None:
        """Destroy every node and shut the context down."""
        for node in self._nodes:
            try:
                self.executor.remove_node(node)
                node.destroy_node()
            except Exception:  # noqa: B902 - best effort at teardown
                pass
        self.executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=self.context)

    def add(self, node: Node) -> Node:
        """Add a node (made with ``context=self.context``) to the executor."""
        self._nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, name: str, **kwargs) -> Node:
        """Make and add a plain node, for publishing and subscribing in a test."""
        return self.add(Node(name, context=self.context, **kwargs))

    def spin_once(self, timeout_sec: float = 0.01) -> None:
        """Spin the executor once."""
        self.executor.spin_once(timeout_sec=timeout_sec)

    def spin_until(self, condition: Callable[[], bool], timeout: float = 5.0) -> bool:
        """Spin until ``condition()`` is true or ``timeout`` seconds have passed."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return bool(condition())

    def spin_for(self, duration: float) -> None:
        """Spin for ``duration`` seconds (to show that something does NOT arrive)."""
        deadline = time.monotonic() + duration
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def wait_for_subscribers(self, publisher, count: int = 1, timeout: float = 5.0) -> bool:
        """Spin until ``publisher`` has matched ``count`` subscriptions."""
        return self.spin_until(lambda: publisher.get_subscription_count() >= count, timeout)
