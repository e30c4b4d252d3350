"""
CPU and scheduling figures of processes and their threads from Linux's /proc (benchmarks).

User + system CPU seconds from ``stat`` (its fields after the command name), and the
involuntary context switches from ``status`` (the scheduler taking the core from a
thread that could run on: nonvoluntary_ctxt_switches).
"""

import os
import re
from typing import Dict, Tuple

ThreadCounts = Dict[int, Tuple[str, float, int]]
"""tid -> (name, CPU seconds, involuntary context switches)."""


def _stat_cpu_seconds(stat: str) -> float:
    """Return user + system CPU seconds of one /proc ``stat`` line."""
    fields = stat.rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def cpu_seconds(pid: int) -> float:
    """Return user + system CPU seconds of a process and its threads so far."""
    with open(f'/proc/{pid}/stat', 'r') as f:
        return _stat_cpu_seconds(f.read())


def thread_counts(pid: int) -> ThreadCounts:
    """Return a process's threads' counts; threads that end while read are left out."""
    out = {}
    try:
        tids = os.listdir(f'/proc/{pid}/task')
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f'/proc/{pid}/task/{tid}/stat', 'r') as f:
                stat = f.read()
            with open(f'/proc/{pid}/task/{tid}/status', 'r') as f:
                status = f.read()
        except OSError:
            continue
        found = re.search(r'^nonvoluntary_ctxt_switches:\s*(\d+)', status, re.M)
        out[int(tid)] = (stat[stat.index('(') + 1:stat.rindex(')')], _stat_cpu_seconds(stat),
                         int(found.group(1)) if found else 0)
    return out


def busiest_threads(before: Dict[str, ThreadCounts], after: Dict[str, ThreadCounts],
                    span: float) -> Dict[str, Tuple[str, float, float]]:
    """
    Return process -> (thread name, CPU % of a core, involuntary switches/s).

    Of each process, the thread that used the most CPU between two ``thread_counts``
    taken ``span`` s apart (a thread new since the first counts from zero).
    """
    out = {}
    for proc, threads in after.items():
        earlier = before.get(proc, {})
        deltas = []
        for tid, (name, cpu, invol) in threads.items():
            _, cpu0, invol0 = earlier.get(tid, (name, 0.0, 0))
            deltas.append((cpu - cpu0, name, invol - invol0))
        if deltas and span > 0:
            cpu, name, invol = max(deltas)
            out[proc] = (name, 100.0 * cpu / span, invol / span)
    return out
