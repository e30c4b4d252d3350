import os
import threading

import pytest
from trunk_kinematics.affinity import available_cpus, cpus_left, pin_process


def test_pin_process_pins_every_thread_and_the_threads_started_after():
    original = os.sched_getaffinity(0)
    cpu = min(original)
    started = threading.Event()
    stop = threading.Event()
    before = threading.Thread(target=lambda: (started.set(), stop.wait(10.0)))
    before.start()
    assert started.wait(5.0)
    try:
        pin_process([cpu])
        later = []
        after = threading.Thread(target=lambda: later.append(os.sched_getaffinity(0)))
        after.start()
        after.join(5.0)
        assert os.sched_getaffinity(before.native_id) == {cpu}
        assert os.sched_getaffinity(0) == {cpu}
        assert later == [{cpu}]
        assert available_cpus() == [cpu]
        assert cpus_left([cpu]) == [] and cpus_left([]) == [cpu]
    finally:
        stop.set()
        before.join(5.0)
        pin_process(original)
    assert available_cpus() == sorted(original)
    assert cpus_left([cpu]) == sorted(original - {cpu})


@pytest.mark.parametrize('cpus, why', [([], 'no CPU given'),
                                       ([os.cpu_count() or 1], 'not on this machine'),
                                       ([-1], 'not on this machine')])
def test_pin_process_refuses_without_changing_anything(cpus, why):
    original = os.sched_getaffinity(0)
    with pytest.raises(ValueError, match=why):
        pin_process(cpus)
    assert os.sched_getaffinity(0) == original
