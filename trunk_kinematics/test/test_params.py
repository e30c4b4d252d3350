"""The declarative parameter table: coercion, checks, resolve and README rows."""

import math

import numpy as np
import pytest
from trunk_kinematics.params import ParamError, ParamSpec, ParamTable, ParamType

TABLE = ParamTable([
    ParamSpec('gain', ParamType.FLOAT, 2.0, 'A gain (1/s).', range=(0.0, 10.0)),
    ParamSpec('count', ParamType.INT, 3, 'A count.', range=(1, 5)),
    ParamSpec('on', ParamType.BOOL, False, 'A switch.'),
    ParamSpec('mode', ParamType.STR, 'a', 'A mode.', choices=('a', 'b')),
    ParamSpec('limits', ParamType.FLOAT_LIST, (1.0, 2.0), 'Limits (m).', range=(0.0, 5.0),
              length=(1, 2)),
    ParamSpec('ids', ParamType.INT_LIST, (1,), 'Ids.'),
    ParamSpec('flags', ParamType.BOOL_LIST, (True,), 'Flags.'),
    ParamSpec('names', ParamType.STR_LIST, ('x',), 'Names.', choices=('x', 'y')),
    ParamSpec('period', ParamType.FLOAT, 1.0, 'Period (s).', read_only=True,
              check=lambda v: None if v > 0.0 else 'must be > 0'),
])


def test_int_is_a_float_but_bool_is_never_a_number():
    assert TABLE.check('gain', 2) == (2.0, None)
    assert isinstance(TABLE.check('gain', 2)[0], float)
    assert TABLE.check('gain', np.float64(1.5)) == (1.5, None)
    for name in ('gain', 'count'):
        value, reason = TABLE.check(name, True)
        assert value is None and 'got True' in reason
    assert TABLE.check('count', 2.0)[1] == 'must be an integer, got 2.0'
    assert TABLE.check('count', np.int64(4)) == (4, None)
    assert TABLE.check('on', 1)[1] == 'must be true or false, got 1'
    assert TABLE.check('gain', 'big')[1] == "must be a number, got 'big'"


@pytest.mark.parametrize('value', [math.nan, math.inf, -math.inf])
def test_non_finite_floats_are_refused(value):
    assert 'finite' in TABLE.check('gain', value)[1]
    assert TABLE.check('limits', [1.0, value])[1].startswith('entry 1 must be finite')


def test_lists_coerce_per_element_and_a_scalar_is_not_a_list():
    assert TABLE.check('limits', [1, 2]) == ([1.0, 2.0], None)
    assert TABLE.check('limits', (0.5,)) == ([0.5], None)
    assert TABLE.check('limits', np.array([1.0, 3.0])) == ([1.0, 3.0], None)
    value, reason = TABLE.check('limits', 2.0)
    assert value is None and reason == 'must be a list (float list), got the scalar 2.0'
    assert 'scalar' in TABLE.check('limits', 'ab')[1]
    assert TABLE.check('limits', [1.0, 2.0, 3.0])[1] == 'must have 1 or 2 entries, got 3'
    assert TABLE.check('limits', [])[1] == 'must have 1 or 2 entries, got 0'
    assert TABLE.check('ids', [1, 2.5])[1] == 'entry 1 must be an integer, got 2.5'
    assert TABLE.check('flags', [True, 0])[1] == 'entry 1 must be true or false, got 0'
    assert TABLE.check('names', ['x', 'z'])[1] == "must be one of 'x', 'y', got 'z'"


def test_ranges_choices_and_checks():
    assert TABLE.check('gain', 10.0) == (10.0, None)   # closed
    assert TABLE.check('gain', 10.5)[1] == 'must lie in [0.0, 10.0], got 10.5'
    assert TABLE.check('count', 0)[1] == 'must lie in [1, 5], got 0'
    assert TABLE.check('limits', [1.0, 6.0])[1] == 'must lie in [0.0, 5.0], got 6.0'
    assert TABLE.check('mode', 'c')[1] == "must be one of 'a', 'b', got 'c'"
    assert TABLE.check('mode', 3)[1] == 'must be a string, got 3'
    assert TABLE.check('period', 0.0)[1] == 'must be > 0'
    assert TABLE.check('nope', 1)[1] == 'unknown parameter'


def test_resolve_overlays_defaults_and_names_the_first_bad_parameter():
    values = TABLE.resolve({'gain': 3, 'mode': 'b'})
    assert values['gain'] == 3.0 and values['mode'] == 'b' and values['count'] == 3
    assert values['limits'] == [1.0, 2.0]
    assert set(values) == set(TABLE.names())
    assert TABLE.resolve({'count': 2}, partial=True) == {'count': 2}
    with pytest.raises(ParamError) as err:
        TABLE.resolve({'gain': 1.0, 'count': 9, 'mode': 'z'})
    assert err.value.name == 'count'
    assert str(err.value) == 'parameter count: must lie in [1, 5], got 9'
    with pytest.raises(ParamError, match='parameter gian: unknown parameter'):
        TABLE.resolve({'gian': 1.0})
    assert isinstance(err.value, ValueError)


def test_table_refuses_duplicates_and_bad_defaults_and_replaces_specs():
    spec = ParamSpec('a', ParamType.FLOAT, 1.0, 'A.')
    with pytest.raises(ValueError, match='listed twice'):
        ParamTable([spec, spec])
    with pytest.raises(ValueError, match='default of parameter b'):
        ParamTable([ParamSpec('b', ParamType.FLOAT, -1.0, 'B.', range=(0.0, 1.0))])
    table = ParamTable([spec, ParamSpec('q', ParamType.FLOAT_LIST, None, 'Q.')])
    assert 'q' not in table.resolve({})   # no default: left to the node
    sized = table.replace('q', default=(0.0, 0.0), length=2)
    assert sized.resolve({})['q'] == [0.0, 0.0]
    assert 'must have 2 entries' in sized.check('q', [1.0])[1]
    assert table['q'].default is None and len(sized) == 2 and 'a' in sized


def test_readme_rows():
    rows = TABLE.readme_rows()
    assert len(rows) == len(TABLE)
    assert rows[0] == '| `gain` | 2.0 | A gain (1/s). (range [0.0, 10.0]) |'
    assert rows[3] == "| `mode` | 'a' | A mode. (one of 'a', 'b') |"
    assert rows[4] == '| `limits` | [1.0, 2.0] | Limits (m). (range [0.0, 5.0]; 1 or 2 entries) |'
    assert rows[8] == '| `period` | 1.0 | Period (s). (read-only) |'
    assert rows[2] == '| `on` | false | A switch. |'


def test_readme_rows_escape_bars():
    table = ParamTable([ParamSpec('m', ParamType.FLOAT, 0.1, 'Margin: |kappa l| <= b (rad).')])
    assert table.readme_rows() == ['| `m` | 0.1 | Margin: \\|kappa l\\| <= b (rad). |']
