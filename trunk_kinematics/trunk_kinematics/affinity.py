"""
The CPUs a process runs on (Linux): every thread of it, the middleware's too.

A node at the camera's rate holds it better on a core of its own, with the
middleware's threads that hand it its messages: left to the scheduler, the worker waited
for a CPU for a millisecond now and then while the other core idled, and lost the frame
that came meanwhile (README, "The closed loop in real time", gives the runs).
"""

import os
from typing import Iterable, List

from .params import ParamSpec, ParamType

CPU_AFFINITY = ParamSpec(
    'cpu_affinity', ParamType.INT_LIST, (),
    "CPUs to run the node's process on, every thread of it (the middleware's too; "
    "Linux): a core of its own holds the camera's rate better than the scheduler's "
    'placement (the simulator on the other CPUs keeps off the core given to the '
    'estimator). Empty: left to the system.', read_only=True, range=(0, 4095))
"""The nodes' ``cpu_affinity`` parameter (``pin_for_parameter`` applies it)."""


def pin_for_parameter(cpus: Iterable[int]) -> None:
    """Apply a ``cpu_affinity`` start value (empty: nothing); ValueError naming it."""
    cpus = list(cpus)
    if not cpus:
        return
    try:
        pin_process(cpus)
    except ValueError as err:
        raise ValueError(f'parameter cpu_affinity: {err}') from None


def available_cpus() -> List[int]:
    """Return the CPUs this process may run on now (sorted), or [] where the OS cannot say."""
    if not hasattr(os, 'sched_getaffinity'):
        return []
    return sorted(os.sched_getaffinity(0))


def cpus_left(taken: Iterable[int]) -> List[int]:
    """Return the CPUs this process may use now but ``taken`` (sorted; [] where none)."""
    return sorted(set(available_cpus()) - set(taken))


def pin_thread(cpus: Iterable[int]) -> None:
    """Run the calling thread on ``cpus`` (ValueError when refused: as ``pin_process``)."""
    cpus = _checked(cpus)
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as err:
        raise ValueError(f'CPUs {cpus} refused: {err.strerror}') from None


def _checked(cpus: Iterable[int]) -> List[int]:
    cpus = sorted(set(cpus))
    if not hasattr(os, 'sched_setaffinity'):
        raise ValueError('CPU affinity is not supported on this system')
    if not cpus:
        raise ValueError('no CPU given')
    count = os.cpu_count() or 1
    missing = [c for c in cpus if not 0 <= c < count]
    if missing:
        raise ValueError(f'CPUs {missing} are not on this machine (CPUs 0 to {count - 1})')
    return cpus


def pin_process(cpus: Iterable[int]) -> None:
    """
    Run every thread of this process on ``cpus``; the threads it starts later inherit it.

    Raises ValueError, before changing anything, when it cannot: not Linux, no CPU
    given, or CPUs that this machine does not have or that the process may not use
    (a container's or cgroup's cpuset).
    """
    cpus = _checked(cpus)
    # the calling thread first: the kernel refuses a set outside the process's cpuset
    # here, when nothing has been changed yet
    pin_thread(cpus)
    try:
        threads = [int(t) for t in os.listdir('/proc/self/task')]
    except OSError:
        threads = []                        # no /proc: the calling thread alone
    for tid in threads:
        try:
            os.sched_setaffinity(tid, cpus)
        except ProcessLookupError:
            continue                        # a thread that ended meanwhile
