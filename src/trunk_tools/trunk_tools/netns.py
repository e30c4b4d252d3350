"""
Two "hosts" on one machine: Linux network namespaces joined by a veth pair (no ROS).

``VethLink`` makes two network namespaces, each with its loopback up and one end of a
veth pair, addressed in a private /30 and with no other route (no default route: what
the processes in them send stays on the pair and their own loopback)::

    with VethLink('trk') as link:            # needs root and iproute2 (`ip`)
        nodes.add(..., prefix=link.prefix('a'))       # runs in namespace a
        before = link.rx_bytes('b')
        ...
        crossed = link.rx_bytes('b') - before

The namespaces are deleted on ``__exit__`` (and by ``delete()``, which never raises),
whatever happened; deleting a namespace removes its end of the pair and so the pair.
``unavailable_reason()`` says why namespaces cannot be made here (None when they can).
"""

import ipaddress
import json
import os
import shutil
import subprocess
from typing import Dict, List, Optional

SIDES = ('a', 'b')


def unavailable_reason() -> Optional[str]:
    """Return why this process cannot make network namespaces, or None if it can try."""
    if not os.path.isdir('/proc/self/ns') or not os.path.exists('/proc/self/ns/net'):
        return 'no network namespace support (/proc/self/ns/net is missing)'
    if os.geteuid() != 0:
        return 'not root: creating network namespaces needs root (or CAP_NET_ADMIN)'
    if shutil.which('ip') is None:
        return 'no `ip` command (iproute2) on PATH'
    return None


def _ip(*args: str) -> str:
    """Run ``ip ARGS``; return its stdout; raise RuntimeError with its stderr."""
    proc = subprocess.run(['ip', *args], capture_output=True, text=True, timeout=20)
    if proc.returncode != 0:
        raise RuntimeError(f'`ip {" ".join(args)}` failed ({proc.returncode}): '
                           f'{proc.stderr.strip()}')
    return proc.stdout


def namespaces() -> List[str]:
    """Return the names of the network namespaces, as `ip netns list` shows them."""
    return [line.split()[0] for line in _ip('netns', 'list').splitlines() if line.strip()]


class VethLink:
    """Two network namespaces ``<base>a`` / ``<base>b`` joined by a veth pair."""

    def __init__(self, base: str, subnet: str = '10.231.7.0/30') -> None:
        """
        Name the namespaces and interfaces (nothing is made before ``create``).

        Parameters
        ----------
        base : str
            Prefix of the names: namespaces and interfaces are ``<base>a``, ``<base>b``
            (at most 14 characters, an interface name has at most 15).
        subnet : str
            A private /30; side a gets its first host address, side b the second.

        """
        if not base or len(base) > 14 or not base.replace('_', '').isalnum():
            raise ValueError(f'base name {base!r}: 1..14 letters, digits or _')
        net = ipaddress.ip_network(subnet)
        if net.prefixlen != 30 or not net.is_private:
            raise ValueError(f'subnet {subnet!r} must be a private /30')
        hosts = list(net.hosts())
        self.prefixlen = net.prefixlen
        self.names: Dict[str, str] = {s: f'{base}{s}' for s in SIDES}
        self.addresses: Dict[str, str] = {s: str(h) for s, h in zip(SIDES, hosts)}
        self.created = False

    def namespace(self, side: str) -> str:
        """Return the namespace name of side 'a' or 'b' (also its veth end's name)."""
        return self.names[side]

    def prefix(self, side: str) -> List[str]:
        """Return the command prefix that runs a command in that side's namespace."""
        return ['ip', 'netns', 'exec', self.names[side]]

    def create(self) -> 'VethLink':
        """Make both namespaces, the pair, the addresses; bring links up (undone on error)."""
        try:
            for side in SIDES:
                _ip('netns', 'add', self.names[side])
            self.created = True
            a, b = self.names['a'], self.names['b']
            _ip('link', 'add', a, 'netns', a, 'type', 'veth', 'peer', 'name', b, 'netns', b)
            for side in SIDES:
                ns = self.names[side]
                _ip('-n', ns, 'addr', 'add', f'{self.addresses[side]}/{self.prefixlen}',
                    'dev', ns)
                _ip('-n', ns, 'link', 'set', 'lo', 'up')
                _ip('-n', ns, 'link', 'set', ns, 'up')
        except BaseException:
            self.delete()
            raise
        return self

    def delete(self) -> None:
        """Delete both namespaces (and so the pair); never raises."""
        for side in SIDES:
            try:
                _ip('netns', 'delete', self.names[side])
            except (RuntimeError, OSError, subprocess.SubprocessError):
                pass
        self.created = False

    def statistics(self, side: str) -> Dict[str, Dict[str, int]]:
        """Return that side's veth counters: {'rx': {'bytes', 'packets', ...}, 'tx': ...}."""
        ns = self.names[side]
        (info,) = json.loads(_ip('-n', ns, '-j', '-s', 'link', 'show', 'dev', ns))
        return info['stats64']

    def rx_bytes(self, side: str) -> int:
        """Return the bytes received so far by that side's end of the pair."""
        return int(self.statistics(side)['rx']['bytes'])

    def routes(self, side: str) -> List[str]:
        """Return the IPv4 routes of that side's namespace (`ip route` lines)."""
        return [r for r in _ip('-n', self.names[side], 'route', 'show').splitlines() if r]

    def __enter__(self) -> 'VethLink':
        """Create the link."""
        return self.create()

    def __exit__(self, *exc) -> None:
        """Delete the namespaces."""
        self.delete()
