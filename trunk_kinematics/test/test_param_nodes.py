"""The parameter table on a node: declare, validate on set, apply after set, refuse."""

import os
import subprocess
import sys

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from trunk_kinematics import load_parameters, testing
from trunk_kinematics.params import ParamError, ParamSpec, ParamTable, ParamType
from trunk_kinematics.ros_interface import (declare_table, refuse_unknown_parameters,
                                            RemoteParameters, spin_node, watch_table)
from trunk_kinematics.testing import RosHarness

TABLE = ParamTable([
    ParamSpec('fx', ParamType.FLOAT, 290.0, 'Focal length (px).', range=(1.0, 1e5)),
    ParamSpec('size', ParamType.FLOAT_LIST, (0.1, 0.1), 'Size (m).', length=2),
    ParamSpec('mode', ParamType.STR, 'a', 'Mode.', choices=('a', 'b')),
    ParamSpec('rate', ParamType.INT, 10, 'Rate (Hz).', read_only=True, range=(1, 1000)),
])


@pytest.fixture
def ros():
    with RosHarness() as harness:
        yield harness


def _node(ros, **overrides):
    return ros.add(Node('table_node', context=ros.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()]))


def test_declare_coerces_start_values_and_prefixes_names(ros):
    node = _node(ros, **{'cam0.fx': 300, 'cam0.size': [1, 2]})
    values = declare_table(node, TABLE, namespace='cam0')
    assert values == {'fx': 300.0, 'size': [1.0, 2.0], 'mode': 'a', 'rate': 10}
    assert isinstance(values['fx'], float)
    assert node.has_parameter('cam0.fx') and not node.has_parameter('fx')
    d = node.describe_parameter('cam0.fx')
    assert d.description == 'Focal length (px).' and d.dynamic_typing
    assert d.floating_point_range[0].to_value == 1e5
    assert node.describe_parameter('cam0.rate').read_only
    assert node.describe_parameter('cam0.rate').integer_range[0].from_value == 1


@pytest.mark.parametrize('name, value, reason', [
    ('fx', 'big', "parameter fx: must be a number, got 'big'"),
    ('fx', float('nan'), 'parameter fx: must be finite, got nan'),
    ('size', 0.1, 'parameter size: must be a list (float list), got the scalar 0.1'),
    ('size', [0.1], 'parameter size: must have 2 entries, got 1'),
    ('mode', 'c', "parameter mode: must be one of 'a', 'b', got 'c'"),
    ('rate', True, 'parameter rate: must be an integer, got True'),
])
def test_bad_start_values_raise_naming_the_parameter(ros, name, value, reason):
    node = _node(ros, **{name: value})
    with pytest.raises(ParamError) as err:
        declare_table(node, TABLE)
    assert str(err.value) == reason and err.value.name == name


def test_out_of_range_start_value_is_a_param_error(ros):
    node = _node(ros, fx=0.5)
    with pytest.raises(ParamError) as err:
        declare_table(node, TABLE)
    assert err.value.name == 'fx'


def test_on_set_validates_and_post_set_applies(ros):
    node = _node(ros)
    declare_table(node, TABLE)
    applied = []
    watch_table(node, TABLE, applied.append,
                validate=lambda ch: 'too wide' if ch.get('size', [0])[0] > 1.0 else None)
    result = node.set_parameters([Parameter('fx', value='wide')])[0]
    assert not result.successful and result.reason == "fx: must be a number, got 'wide'"
    result = node.set_parameters([Parameter('size', value=[2.0, 1.0])])[0]
    assert not result.successful and result.reason == 'too wide'
    assert applied == []   # nothing applied on a refusal
    assert node.get_parameter('fx').value == 290.0
    result = node.set_parameters([Parameter('fx', value=400)])[0]   # an int for a float
    assert result.successful
    assert applied == [{'fx': 400.0}]
    assert not node.set_parameters([Parameter('rate', value=20)])[0].successful


def test_remote_parameters_set_through_the_service_and_report_refusals(ros):
    node = _node(ros)
    declare_table(node, TABLE)
    watch_table(node, TABLE, lambda changes: None)
    probe = ros.node('probe')
    remote = RemoteParameters(probe, 'table_node')
    missing = RemoteParameters(probe, '/no_such_node')
    assert missing.request([Parameter('fx', value=1.0)]) is None   # no service: no call
    assert ros.spin_until(remote.client.service_is_ready, timeout=10.0)
    future = remote.request([Parameter('fx', value=400.0), Parameter('mode', value='c')])
    assert ros.spin_until(future.done, timeout=10.0)
    assert node.get_parameter('fx').value == 400.0
    refused = RemoteParameters.refusals(future)
    assert len(refused) == 1 and 'mode' in refused[0], refused
    remote.destroy()
    missing.destroy()


def test_unknown_names_are_refused_by_name(ros):
    node = _node(ros, fx=300.0, fxx=1.0, zeta=2, **{'qos_overrides./x.depth': 5})
    declare_table(node, TABLE)
    with pytest.raises(ParamError) as err:
        refuse_unknown_parameters(node)
    assert err.value.name == 'fxx'
    assert 'and 1 more: zeta' in str(err.value)
    refuse_unknown_parameters(node, allowed_prefixes=('fxx', 'ze'))   # allowed: no error


def _run_node(args, tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(testing.test_domain_id('spin')),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    return subprocess.run(
        [sys.executable, '-m', 'trunk_kinematics.shape_publisher_node', '--ros-args'] + args,
        capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)


def _params_file(tmp_path, own: str) -> str:
    shared = '\n'.join(f'    {k}: {v}' for k, v in load_parameters().items())
    path = tmp_path / 'params.yaml'
    path.write_text(f'/**:\n  ros__parameters:\n{shared}\n'
                    f'shape_publisher:\n  ros__parameters:\n{own}\n')
    return str(path)


@pytest.mark.parametrize('own, expected', [
    ('    points_per_section: "many"', 'parameter points_per_section: must be an integer'),
    ('    points_per_sectoin: 5', 'parameter points_per_sectoin: unknown to node'),
    ('    diagnostics_period: 0.0', 'diagnostics_period'),
])
def test_a_bad_start_is_one_line_and_status_2(tmp_path, own, expected):
    done = _run_node(['--params-file', _params_file(tmp_path, own)], tmp_path)
    assert done.returncode == 2, done.stderr
    lines = [ln for ln in (done.stdout + done.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert 'refusing to start' in lines[0] and expected in lines[0]


@pytest.mark.parametrize('text', [None, 'a: [1, 2\n  b: }'])
def test_a_missing_or_unparsable_params_file_is_one_line_and_status_2(tmp_path, text):
    path = tmp_path / 'params.yaml'
    if text is not None:
        path.write_text(text)
    done = _run_node(['--params-file', str(path)], tmp_path)
    assert done.returncode == 2, done.stderr
    lines = [ln for ln in (done.stdout + done.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1 and 'refusing to start: --params-file' in lines[0], lines


class _RacingExecutor(SingleThreadedExecutor):
    """Raises what rclpy raises when a signal shuts the context down as it builds a wait set."""

    def __init__(self, shut_down: bool) -> None:
        super().__init__()
        self.shut_down = shut_down

    def spin(self) -> None:
        if self.shut_down:
            rclpy.shutdown()
        raise _rclpy.RCLError('failed to initialize wait set: the given context is not valid')


def test_a_shutdown_that_races_the_wait_set_ends_the_node_cleanly(monkeypatch):
    # seen on SIGTERM after the fuzz campaign: a traceback and status 1 instead of 0
    monkeypatch.setenv('ROS_DOMAIN_ID', str(testing.test_domain_id('spin race')))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    made = []

    def factory():
        made.append(Node('racing'))
        return made[-1]

    assert spin_node(factory, [], lambda: _RacingExecutor(True)) == 0
    assert made and not rclpy.ok()
    # the same error while the context is still up is a real fault: it is raised
    with pytest.raises(_rclpy.RCLError):
        spin_node(factory, [], lambda: _RacingExecutor(False))
    assert not rclpy.ok()            # and the context is shut down on the way out
