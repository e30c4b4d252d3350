"""
The DDS settings every process of the workspace shares (no ROS import here).

``dds_environment(base, domain_id)`` returns an environment for a child process: the
given ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless set (or
``localhost=False``), and, for Fast DDS (the default RMW), one of the workspace's two
Fast DDS profiles, chosen by the transport:

- ``Transport.SHM`` (``fastdds_profile.xml``, the default): every process on ONE host.
  A 16 MiB shared-memory segment, so that 64 KiB images at 955 Hz are not lost; UDP
  stays for discovery.
- ``Transport.UDP`` (``fastdds_udp_profile.xml``): processes on SEVERAL hosts (vision
  and control on different machines). UDPv4 only, no shared memory, 8 MiB socket
  buffers (capped by the kernel's net.core.rmem_max / wmem_max). It takes effect
  only with a discovery range other than LOCALHOST (SUBNET: what hosts on a network
  need anyway): under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST rmw_fastrtps replaces
  a profile's transports with its own, shared memory included.

The transport is the ``transport`` argument, else the environment's
``TRUNK_DDS_TRANSPORT`` (``shm`` or ``udp``), else SHM. A profile file of the user's own
in FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE wins over both; one
of the workspace's own profiles there (src/bootstrap.sh exports one) is replaced by the
one the transport names.
"""

from enum import Enum
import os
from typing import Dict, Mapping, Optional, Union

_HERE = os.path.dirname(os.path.abspath(__file__))
PROFILE_PATH = os.path.join(_HERE, 'fastdds_profile.xml')
UDP_PROFILE_PATH = os.path.join(_HERE, 'fastdds_udp_profile.xml')
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
TRANSPORT_VARIABLE = 'TRUNK_DDS_TRANSPORT'


class Transport(Enum):
    """Which of the workspace's Fast DDS profiles a process uses."""

    SHM = 'shm'   # one host: shared memory (plus UDP for discovery)
    UDP = 'udp'   # several hosts: UDPv4 only


PROFILES = {Transport.SHM: PROFILE_PATH, Transport.UDP: UDP_PROFILE_PATH}


def uses_fastdds(env: Mapping[str, str]) -> bool:
    """Return whether the environment selects Fast DDS (also when no RMW is set)."""
    return env.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') in (
        'rmw_fastrtps_cpp', 'rmw_fastrtps_dynamic_cpp')


def transport_of(transport: Union[Transport, str, None] = None,
                 env: Optional[Mapping[str, str]] = None) -> Transport:
    """
    Return the transport: the argument, else $TRUNK_DDS_TRANSPORT, else SHM.

    Raises ValueError for a name that is neither 'shm' nor 'udp'.
    """
    if isinstance(transport, Transport):
        return transport
    env = os.environ if env is None else env
    name = transport if transport is not None else env.get(TRANSPORT_VARIABLE) or 'shm'
    try:
        return Transport(str(name).strip().lower())
    except ValueError:
        raise ValueError(f'unknown DDS transport {name!r} (from the argument or '
                         f'{TRANSPORT_VARIABLE}): use one of '
                         f'{[t.value for t in Transport]}') from None


def profile_path(transport: Union[Transport, str, None] = None,
                 env: Optional[Mapping[str, str]] = None) -> str:
    """Return the path of the workspace's Fast DDS profile for the transport."""
    return PROFILES[transport_of(transport, env)]


def is_workspace_profile(path: str) -> bool:
    """Return whether ``path`` is one of the workspace's profiles (of any checkout)."""
    path = os.path.abspath(path)
    if path in PROFILES.values():
        return True
    # the same file of another build of trunk_tools (another worktree's install/)
    return (os.path.basename(path) in {os.path.basename(p) for p in PROFILES.values()}
            and os.path.basename(os.path.dirname(path)) == 'trunk_tools')


def dds_environment(base: Optional[Mapping[str, str]] = None,
                    domain_id: Optional[int] = None,
                    localhost: bool = True,
                    transport: Union[Transport, str, None] = None) -> Dict[str, str]:
    """
    Return a copy of ``base`` (default os.environ) with the workspace's DDS settings.

    Parameters
    ----------
    base : mapping, optional
        The environment to start from (default: os.environ).
    domain_id : int, optional
        ROS_DOMAIN_ID to set (default: keep the base's).
    localhost : bool
        Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless the base sets a range.
    transport : Transport or 'shm' / 'udp', optional
        The profile to use (default: the base's TRUNK_DDS_TRANSPORT, else SHM); it is
        written to TRUNK_DDS_TRANSPORT too, so that children choose the same.

    Returns
    -------
    dict
        The environment.

    """
    env = dict(os.environ if base is None else base)
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(int(domain_id))
    if localhost:
        env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    chosen = transport_of(transport, env)
    env[TRANSPORT_VARIABLE] = chosen.value
    if uses_fastdds(env):
        set_by_user = [v for v in PROFILE_VARIABLES
                       if env.get(v) and not is_workspace_profile(env[v])]
        if not set_by_user:
            for v in PROFILE_VARIABLES:
                env.pop(v, None)
            env['FASTRTPS_DEFAULT_PROFILES_FILE'] = PROFILES[chosen]
    return env


def apply_dds_environment(domain_id: Optional[int] = None,
                          transport: Union[Transport, str, None] = None) -> Dict[str, str]:
    """Apply ``dds_environment`` to this process (before rclpy.init) and return it."""
    env = dds_environment(domain_id=domain_id, transport=transport)
    os.environ.update(env)
    for v in PROFILE_VARIABLES:
        if v not in env:
            os.environ.pop(v, None)
    return env
