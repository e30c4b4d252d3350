"""
Vision and control on two "hosts": two network namespaces joined by a veth pair.

The paper's split (Section 5): the simulator (camera and robot) and the shape
estimator run in namespace a (`src/run_nodes vision-host --sim --lockstep`), the
controller in namespace b (`src/run_nodes control-host --lockstep`), over the UDP-only
Fast DDS profile (no shared memory), found by SUBNET discovery across the pair. The
monitor that publishes the goal and checks the ground truth runs as a child in
namespace a (trunk_system.watch: a running rclpy process cannot enter a namespace)
and writes its result as JSON.

- The lockstep closed loop converges on the simulator's ground truth (1 mm, 0.5 deg,
  held 0.2 s of sim time), log ||e|| falling at the rate beta sets.
- Only UDP: every child has the UDP profile and none maps a Fast DDS shared-memory
  segment; the estimates and commands crossed the pair (its byte counters grew by at
  least their worth), and the images did not (they stay in namespace a).
- The namespaces have no route but their /30: the traffic stays on the pair.

It needs root and iproute2; elsewhere it skips and says why. The namespaces are
deleted whatever happens, after the processes are stopped.
"""

import json
import math
import os
import sys

from conftest import dds_domain, log_tails
import numpy as np
import pytest
from trunk_kinematics import RobotConfig
from trunk_system import bench_link
from trunk_system.nodesets import build
from trunk_tools.dds import UDP_PROFILE_PATH
from trunk_tools.launch import NodeSet
from trunk_tools.netns import namespaces, unavailable_reason, VethLink

# The parameters file and the goal, shared with the link benchmark: the default four
# cameras and a goal across the workspace (bench_link.GOAL_Q).
PARAMS_FILE = bench_link.PARAMS_FILE
GOAL_Q = bench_link.GOAL_Q
BETA = 1.0                      # 1/s: task gain, the rate lambda of ||e|| (the default)
FRAME_RATE = 240.0              # Hz of the lockstep loop (dt = 1/240 s of sim time)
POSITION_TOL = 1e-3             # m, the main job's criterion ...
ANGLE_TOL = math.radians(0.5)   # ... and rad,
HOLD = 0.2                      # held this long (s of sim time)
SIM_LIMIT = 12.0                # s of sim time after the first estimate (needs ~4 s)
WALL_LIMIT = 400.0              # s of wall time for the whole run (a loaded machine)
JOINT_STATE_BYTES = 100         # less than one serialized JointState of 8 joints
IMAGE_BYTES = 256 * 256         # one mono8 frame


@pytest.fixture
def link():
    """Two namespaces joined by a veth pair; deleted whatever the test did."""
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    veth = VethLink(f'trk{os.getpid() % 100000}')
    try:
        veth.create()
    except RuntimeError as err:
        pytest.skip(f'cannot make network namespaces here: {err}')
    try:
        yield veth
    finally:
        veth.delete()


def _shared_memory_mappings(pid: int) -> list:
    """Return the Fast DDS shared-memory files a process maps (/dev/shm/fastrtps_*)."""
    with open(f'/proc/{pid}/maps', encoding='utf-8', errors='replace') as f:
        return sorted({line.split()[-1] for line in f if '/dev/shm/fast' in line})


def test_lockstep_loop_converges_across_two_hosts_over_udp(link, tmp_path, measure):
    env = dds_domain('two hosts over veth')
    domain = int(env['ROS_DOMAIN_ID'])

    # the goal is well beyond the tolerance from the start (the straight pose q_ref)
    model = RobotConfig.from_yaml(PARAMS_FILE).model()
    start_error = np.linalg.norm(model.task_pose(np.array(GOAL_Q))[:3]
                                 - model.task_pose(np.zeros(model.n_joints))[:3])
    assert start_error > 5 * POSITION_TOL, start_error

    # the traffic can only stay on the pair: no route but the /30 of the link
    for side in ('a', 'b'):
        routes = link.routes(side)
        assert len(routes) == 1 and routes[0].startswith('10.231.7.0/30 dev '), routes

    nodes = NodeSet(str(tmp_path / 'logs'), domain_id=domain, localhost=False,
                    transport='udp')
    result_path = tmp_path / 'watch.json'
    watch = nodes.add('watch', [
        sys.executable, '-m', 'trunk_system.watch', '--out', str(result_path),
        '--params', PARAMS_FILE, '--goal-q', *map(str, GOAL_Q),
        '--no-images',
        '--converge', str(POSITION_TOL), str(ANGLE_TOL), str(HOLD),
        '--sim-limit', str(SIM_LIMIT), '--wall-limit', str(WALL_LIMIT)],
        env={'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}, prefix=link.prefix('a'),
        required=False)
    camera = {'simulator': {'frame_rate': FRAME_RATE, 'pixel_noise': 1.0}}
    build('vision-host', PARAMS_FILE, {}, '', sim=True, lockstep=True,
          prefix=link.prefix('a'), nodes=nodes, node_parameters=camera)
    build('control-host', PARAMS_FILE, {}, '', parameters={'beta': [BETA]},
          lockstep=True, prefix=link.prefix('b'), nodes=nodes)
    assert set(nodes.children) == {'watch', 'simulator', 'shape_estimator', 'controller'}
    for name, child in nodes.children.items():
        side = 'b' if name == 'controller' else 'a'
        assert child.command[:4] == link.prefix(side), child.command
        child_env = nodes._environment(child)
        assert child_env['FASTRTPS_DEFAULT_PROFILES_FILE'] == UDP_PROFILE_PATH, name
        assert 'FASTDDS_DEFAULT_PROFILES_FILE' not in child_env
        assert child_env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'

    rx0 = {side: link.rx_bytes(side) for side in ('a', 'b')}
    with_simulator_last = [n for n in nodes.children if n != 'simulator']
    nodes.start(with_simulator_last)
    try:
        # the simulator steps in lockstep from its start, and each frame nobody answers
        # costs it lockstep_timeout (0.5 s): start it once the controller has the goal
        # (from the monitor in a: the pair carries discovery) and the estimator is up
        for name, text in (('controller', 'goal p_d'), ('shape_estimator', 'method')):
            assert nodes.wait_for_log(name, text, timeout=60.0), log_tails(nodes)
        nodes.start(['simulator'])
        dead = nodes.wait(timeout=WALL_LIMIT + 30.0, until=lambda: not watch.running)
        if dead is not None:
            raise AssertionError(dead.describe() + '\n' + log_tails(nodes))
        assert watch.returncode == 0, log_tails(nodes)
        # no process maps a Fast DDS shared-memory segment: the data went over UDP
        for name in ('simulator', 'shape_estimator', 'controller'):
            assert _shared_memory_mappings(nodes.children[name].pid) == [], name
        rx1 = {side: link.rx_bytes(side) for side in ('a', 'b')}
    finally:
        nodes.stop()
    with open(result_path, encoding='utf-8') as f:
        result = json.load(f)
    counts = result['counts']
    crossed = {side: rx1[side] - rx0[side] for side in ('a', 'b')}
    measure('counts', counts)
    measure('bytes_into_a', crossed['a'])
    measure('bytes_into_b', crossed['b'])
    measure('time_to_converge_s', result['time_to_converge_s'])
    measure('log_error_slope', result['log_error_slope'])
    measure('final_tip_error_mm', result.get('final_tip_error_m', math.nan) * 1e3)
    measure('start_tip_error_mm', start_error * 1e3)

    assert result['converged'], (result, log_tails(nodes))
    assert 0.0 < result['time_to_converge_s'] <= SIM_LIMIT
    assert 0.8 * BETA <= -result['log_error_slope'] <= 1.2 * BETA, result
    # every command the monitor saw in a crossed the pair from b; every estimate the
    # controller answered crossed it from a
    assert counts['commands'] > 100 and counts['estimates'] > 100, counts
    assert crossed['a'] >= counts['commands'] * JOINT_STATE_BYTES, (crossed, counts)
    assert crossed['b'] >= counts['commands'] * JOINT_STATE_BYTES, (crossed, counts)
    # the images stayed in a: b received far less than one image per frame
    assert crossed['b'] < counts['truth'] * IMAGE_BYTES / 4, (crossed, counts)


def test_namespaces_are_gone_after_the_test():
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    mine = f'trk{os.getpid() % 100000}'
    assert [n for n in namespaces() if n.startswith(mine)] == []
