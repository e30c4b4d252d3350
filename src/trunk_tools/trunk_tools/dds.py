"""
The DDS settings every process of the workspace shares (no ROS import here).

``dds_environment(base, domain_id)`` returns an environment for a child process: the
given ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless set, and, for
Fast DDS (the default RMW), the workspace's profile ``fastdds_profile.xml`` (a larger
shared-memory segment, so that 64 KiB images at 955 Hz are not lost) unless the
caller already chose a profile file.
"""

import os
from typing import Dict, Mapping, Optional

PROFILE_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'fastdds_profile.xml')
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def uses_fastdds(env: Mapping[str, str]) -> bool:
    """Return whether the environment selects Fast DDS (also when no RMW is set)."""
    return env.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') in (
        'rmw_fastrtps_cpp', 'rmw_fastrtps_dynamic_cpp')


def dds_environment(base: Optional[Mapping[str, str]] = None,
                    domain_id: Optional[int] = None,
                    localhost: bool = True) -> Dict[str, str]:
    """Return a copy of ``base`` (default os.environ) with the workspace's DDS settings."""
    env = dict(os.environ if base is None else base)
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(int(domain_id))
    if localhost:
        env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if uses_fastdds(env) and not any(env.get(v) for v in PROFILE_VARIABLES):
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = PROFILE_PATH
    return env


def apply_dds_environment(domain_id: Optional[int] = None) -> Dict[str, str]:
    """Apply ``dds_environment`` to this process (before rclpy.init) and return it."""
    env = dds_environment(domain_id=domain_id)
    os.environ.update(env)
    return env
