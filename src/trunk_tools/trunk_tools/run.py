"""
trunk_run: run one package's executable, as ``ros2 run`` does (no ROS import).

Usage::

    src/trunk_run <package> <executable> [args ...] [--ros-args ...]
    src/trunk_run --prefix 'gdb -ex run --args' <package> <executable> ...
    src/trunk_run --list [package]

The executable is looked up in the ament index (``AMENT_PREFIX_PATH``): the first
prefix that has ``share/ament_index/resource_index/packages/<package>`` and an
executable file ``lib/<package>/<executable>``; it is then exec'd with every argument
after the executable unchanged (so ``--ros-args -r a:=b -p name:=value --params-file
f.yaml`` work exactly as with ros2 run).
"""

import os
import shlex
import sys
from typing import Dict, List, Mapping, Optional, Sequence

PACKAGES_INDEX = os.path.join('share', 'ament_index', 'resource_index', 'packages')


class ExecutableNotFound(LookupError):
    """A package or an executable that the ament index does not have."""


def _prefixes(env: Optional[Mapping[str, str]] = None) -> List[str]:
    env = os.environ if env is None else env
    return [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]


def packages(env: Optional[Mapping[str, str]] = None) -> Dict[str, str]:
    """Return {package: prefix} of the ament index (first prefix wins)."""
    out: Dict[str, str] = {}
    for prefix in _prefixes(env):
        index = os.path.join(prefix, PACKAGES_INDEX)
        if os.path.isdir(index):
            for name in sorted(os.listdir(index)):
                out.setdefault(name, prefix)
    return out


def executables(package: str, env: Optional[Mapping[str, str]] = None) -> List[str]:
    """Return the executables of a package (sorted); ExecutableNotFound if no package."""
    prefix = packages(env).get(package)
    if prefix is None:
        raise ExecutableNotFound(f'package {package!r} not found in the ament index '
                                 f'(AMENT_PREFIX_PATH={":".join(_prefixes(env)) or "unset"}; '
                                 f'source install/setup.bash or src/bootstrap.sh)')
    lib = os.path.join(prefix, 'lib', package)
    if not os.path.isdir(lib):
        return []
    return sorted(f for f in os.listdir(lib)
                  if os.path.isfile(os.path.join(lib, f))
                  and os.access(os.path.join(lib, f), os.X_OK))


def find_executable(package: str, executable: str,
                    env: Optional[Mapping[str, str]] = None) -> str:
    """Return the path of lib/<package>/<executable>; ExecutableNotFound with the choices."""
    found = executables(package, env)
    if executable not in found:
        listing = ', '.join(found) if found else 'none'
        raise ExecutableNotFound(f'no executable {executable!r} in package {package!r} '
                                 f'(it has: {listing})')
    return os.path.join(packages(env)[package], 'lib', package, executable)


def command(package: str, executable: str, args: Sequence[str] = (),
            prefix: Optional[str] = None,
            env: Optional[Mapping[str, str]] = None) -> List[str]:
    """Return the argv that runs a package's executable with ``args``."""
    argv = [find_executable(package, executable, env)] + list(args)
    return shlex.split(prefix) + argv if prefix else argv


def _usage() -> str:
    return __doc__.split('Usage::')[1].split('\n\n')[1]


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Exec the executable (does not return on success); 1 and a message if not found."""
    argv = list(sys.argv[1:] if argv is None else argv)
    prefix = None
    if argv[:1] == ['--prefix'] and len(argv) >= 2:
        prefix, argv = argv[1], argv[2:]
    elif argv[:1] and argv[0].startswith('--prefix='):
        prefix, argv = argv[0].split('=', 1)[1], argv[1:]
    if not argv or argv[0] in ('-h', '--help'):
        print('usage:\n' + _usage())
        return 0 if argv else 2
    try:
        if argv[0] == '--list':
            names = argv[1:] or sorted(packages())
            for name in names:
                for exe in executables(name):
                    print(f'{name} {exe}')
            return 0
        if len(argv) < 2:
            found = executables(argv[0])
            print(f'trunk_run: give an executable of {argv[0]} '
                  f'(it has: {", ".join(found) or "none"})\nusage:\n{_usage()}',
                  file=sys.stderr)
            return 2
        cmd = command(argv[0], argv[1], argv[2:], prefix)
    except ExecutableNotFound as e:
        print(f'trunk_run: {e}', file=sys.stderr)
        return 1
    sys.stdout.flush()
    os.execvp(cmd[0], cmd)
    return 127  # not reached


if __name__ == '__main__':
    raise SystemExit(main())
