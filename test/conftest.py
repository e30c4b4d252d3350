"""
Workspace tests: src/ on sys.path, the workspace's DDS settings, a domain per test.

``dds_domain(salt)`` gives each test its own ROS_DOMAIN_ID (trunk_kinematics.testing's
test_domain_id, salted, and distinct from every domain already handed out in this
process) and returns the environment for the test's subprocesses.
"""

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SRC = os.path.join(ROOT, 'src')
if SRC not in sys.path:
    sys.path.insert(0, SRC)

from trunk_tools.dds import apply_dds_environment, dds_environment  # noqa: E402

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
    env['PYTHONPATH'] = SRC + os.pathsep + env.get('PYTHONPATH', '')
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture
def src_dir() -> str:
    """Return the path of src/."""
    return SRC
