import threading

import pytest
from trunk_kinematics.cpu_by_stage import (CpuByStage, format_means, parse_means,
                                           window_means)
from trunk_kinematics.testing import burn_thread_cpu as _burn


def test_a_stage_is_charged_the_threads_cpu_not_the_time_it_waited():
    cpu = CpuByStage(True, stages=('wait', 'work'))
    for _ in range(3):
        cpu.mark('start')               # the first mark only starts the clock
        threading.Event().wait(0.05)    # 50 ms of wall time, next to no CPU
        cpu.mark('wait')
        _burn(0.02)
        cpu.mark('work')
        cpu.unit_done()
    units, means = cpu.means()
    assert units == 3
    assert list(means)[:2] == ['wait', 'work']     # the stages given, in their order
    assert means['work'] >= 19_000.0               # us per unit: the 20 ms burnt
    assert means['work'] < 40_000.0
    assert means['wait'] < 5_000.0                 # far below the 50 ms waited
    # between units, from 'work' to the next 'start': nothing but the loop
    assert means['start'] < 5_000.0


def test_disabled_it_counts_nothing_and_turning_it_on_starts_afresh():
    cpu = CpuByStage(False, stages=('a',))
    cpu.mark('a')
    _burn(0.005)
    cpu.mark('a')
    cpu.unit_done()
    assert cpu.means() == (0, {})
    cpu.set_enabled(True)
    cpu.mark('a')                        # starts the clock: nothing charged yet
    assert cpu.means() == (0, {})
    _burn(0.005)
    cpu.mark('a')
    cpu.unit_done()
    units, means = cpu.means()
    assert units == 1 and means['a'] >= 4_500.0
    cpu.set_enabled(True)                # already on: the counts stay
    assert cpu.means()[0] == 1
    cpu.set_enabled(False)
    cpu.set_enabled(True)                # off and on again: afresh
    assert cpu.means() == (0, {})


def test_the_means_go_through_diagnostics_text_and_back():
    means = {'intake': 118.25, 'fit': 185.0, 'listeners (same process)': 0.04}
    text = format_means(means)
    assert text == 'intake: 118.2, fit: 185.0, listeners (same process): 0.0'
    assert parse_means(text) == {'intake': 118.2, 'fit': 185.0,
                                 'listeners (same process)': 0.0}
    assert parse_means('') == {}
    with pytest.raises(ValueError):
        parse_means('intake 118.2')
    with pytest.raises(ValueError):
        parse_means('intake: fast')
    with pytest.raises(ValueError):
        format_means({'poses, debug': 1.0})


def test_window_means_are_those_of_the_units_between_two_readings():
    # 100 units at 10 us of 'a', then 300 more at 30 us and 'b' new at 2 us
    before = (100, {'a': 10.0})
    after = (400, {'a': (100 * 10.0 + 300 * 30.0) / 400, 'b': 300 * 2.0 / 400})
    n, means = window_means(before, after)
    assert n == 300
    assert means['a'] == pytest.approx(30.0)
    assert means['b'] == pytest.approx(2.0)
    # no reading before (or a restarted count): the later reading as it is
    assert window_means((0, {}), after) == after
    assert window_means((500, {'a': 1.0}), after) == after
    assert window_means(after, after) == (0, {})
