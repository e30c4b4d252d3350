"""The benchmarks' per-thread figures from /proc: the busiest thread and its preemptions."""
import os
import threading
import time

import pytest
from trunk_kinematics.testing import burn_thread_cpu as _burn
from trunk_system.proc_stats import busiest_threads, thread_counts

pytestmark = pytest.mark.skipif(not os.path.isdir('/proc/self/task'), reason='Linux /proc')


def test_the_thread_that_used_the_cpu_is_the_busiest_with_its_share():
    pid = os.getpid()
    ready, go, done, release = (threading.Event() for _ in range(4))
    tids = []

    def busy():
        tids.append(threading.get_native_id())
        ready.set()
        go.wait(10.0)
        _burn(0.3)
        done.set()
        release.wait(10.0)          # alive while read: an ended thread leaves /proc

    worker = threading.Thread(target=busy)
    worker.start()
    assert ready.wait(10.0)
    before = {'me': thread_counts(pid)}
    assert tids[0] in before['me'] and threading.get_native_id() in before['me']
    t0 = time.monotonic()
    go.set()
    assert done.wait(30.0)
    span = time.monotonic() - t0
    after = {'me': thread_counts(pid)}
    release.set()
    worker.join(10.0)
    name, cpu_percent, switches_per_s = busiest_threads(before, after, span)['me']
    # 0.3 s of its own CPU over the span (which a loaded machine stretches)
    assert cpu_percent == pytest.approx(100.0 * 0.3 / span, abs=100.0 * 0.05 / span)
    assert name == after['me'][tids[0]][0]
    assert switches_per_s >= 0.0
    assert after['me'][tids[0]][1] - before['me'][tids[0]][1] >= 0.25
