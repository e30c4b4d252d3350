"""
Process supervision (trunk_tools.launch) and the ros2-run-style runner (trunk_tools.run).

- SIGTERM to a launcher stops every child, also one that ignores SIGINT and SIGTERM
  (escalation to SIGKILL after the time-out).
- A child that dies stops the set; its name, exit code and log tail are reported.
- restart(name) kills one child and starts it again.
- A NodeSet of a real node (trunk_kinematics shape_publisher) over DDS, restarted.
- trunk_run runs shape_publisher with --ros-args remaps, -p and --params-file.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

from builtin_interfaces.msg import Time
from conftest import dds_domain, ROOT, wait_until
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
from sensor_msgs.msg import JointState
from trunk_kinematics import RobotConfig
from trunk_kinematics.config import default_config_path
from trunk_kinematics.ros_interface import make_joint_state, RELIABLE_QOS
from trunk_kinematics.testing import RosHarness
from trunk_tools.launch import Launcher, NodeSet, Reason
from trunk_tools.run import ExecutableNotFound, find_executable, packages
from visualization_msgs.msg import MarkerArray

WAIT = 20.0
# A child that says it is ready, then sleeps; with 'stubborn' it ignores SIGINT/SIGTERM.
CHILD = textwrap.dedent("""
    import signal, sys, time
    if 'stubborn' in sys.argv:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print('ready', flush=True)
    while True:
        time.sleep(0.05)
""")

needs_install = pytest.mark.skipif(
    'trunk_kinematics' not in packages(),
    reason='trunk_kinematics is not in the ament index (source install/setup.bash)')


def _ready(path):
    try:
        with open(path) as f:
            return 'ready' in f.read()
    except OSError:
        return False


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_launcher_stops_every_child_on_sigterm(tmp_path):
    env = dds_domain('launch: sigterm')
    script = textwrap.dedent(f"""
        import json, sys
        from trunk_tools.launch import Launcher, NodeSet
        nodes = NodeSet({str(tmp_path)!r}, stop_timeout=1.0)
        child = [sys.executable, '-c', {CHILD!r}]
        nodes.add('a', child)
        nodes.add('b', child)
        nodes.add('stubborn', child + ['stubborn'])
        shown = []
        def progress(elapsed):
            if not shown:
                shown.append(1)
                print('pids ' + json.dumps({{n: c.pid for n, c in nodes.children.items()}}),
                      flush=True)
        outcome = Launcher(nodes).run(progress=progress, progress_period=0.05)
        print('outcome ' + outcome.describe(), flush=True)
        print('codes ' + json.dumps(outcome.returncodes), flush=True)
    """)
    launcher = subprocess.Popen([sys.executable, '-c', script], env=env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        line = launcher.stdout.readline()
        assert line.startswith('pids '), line + launcher.stdout.read()
        pids = json.loads(line[len('pids '):])
        assert wait_until(lambda: all(_ready(tmp_path / f'{n}.log') for n in pids), WAIT)
        launcher.send_signal(signal.SIGTERM)
        out, _ = launcher.communicate(timeout=30.0)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 0, out
    assert 'outcome stopped by SIGTERM' in out
    codes = json.loads(out.split('codes ')[1].splitlines()[0])
    assert codes['a'] == -signal.SIGTERM and codes['b'] == -signal.SIGTERM
    assert codes['stubborn'] == -signal.SIGKILL
    assert not any(_alive(pid) for pid in pids.values())


def test_a_dying_child_stops_the_set_and_is_reported(tmp_path):
    dds_domain('launch: dying child')
    nodes = NodeSet(str(tmp_path), stop_timeout=2.0)
    nodes.add('steady', [sys.executable, '-c', CHILD])
    faulty = ('import sys, time\n'
              'for i in range(40): print(f"line {i}")\n'
              'print("fatal: the camera is gone", flush=True)\n'
              'sys.exit(3)\n')
    nodes.add('faulty', [sys.executable, '-c', faulty])
    outcome = Launcher(nodes).run(timeout=WAIT)
    assert outcome.reason == Reason.CHILD_EXITED
    dead = outcome.child_exit
    assert (dead.name, dead.returncode) == ('faulty', 3)
    assert dead.log_path == str(tmp_path / 'faulty.log')
    lines = dead.log_tail.splitlines()
    assert lines[-1] == 'fatal: the camera is gone' and len(lines) == 20
    assert lines[0] == 'line 21'
    assert 'child faulty exited with code 3' in outcome.describe()
    assert outcome.returncodes['steady'] is not None
    assert not nodes.children['steady'].running


def test_restart_kills_one_child_and_starts_it_again(tmp_path):
    dds_domain('launch: restart')
    with NodeSet(str(tmp_path), stop_timeout=2.0) as nodes:
        nodes.add('other', [sys.executable, '-c', CHILD])
        nodes.add('victim', [sys.executable, '-c', CHILD])
        nodes.start()
        log = tmp_path / 'victim.log'
        assert nodes.wait_for_log('victim', 'ready', timeout=WAIT)
        old = nodes.children['victim'].pid
        other = nodes.children['other'].pid
        nodes.restart('victim')
        assert not _alive(old) or nodes.children['victim'].pid != old
        new = nodes.children['victim'].pid
        assert new != old and nodes.children['victim'].running
        assert nodes.wait_for_log('victim', 'ready', timeout=WAIT, count=2)
        assert '--- restarted (1) ---' in log.read_text()
        assert nodes.children['other'].pid == other and nodes.children['other'].running
        assert nodes.poll() is None
    assert all(code is not None for code in nodes.returncodes().values())


def _joint_state(q, sec):
    names = RobotConfig.from_yaml().model().joint_names()
    return make_joint_state(names, Time(sec=sec), position=q)


def _answers(ros, pub, tips, q, sec, timeout=WAIT):
    """Publish q until a tip pose with the stamp ``sec`` comes back (bounded)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pub.publish(_joint_state(q, sec))
        if ros.spin_until(lambda: any(t.header.stamp.sec == sec for t in tips), 0.5):
            return True
    return False


@needs_install
def test_node_set_runs_and_restarts_a_ros_node(tmp_path):
    env = dds_domain('launch: ros node set')
    domain = int(env['ROS_DOMAIN_ID'])
    nodes = NodeSet(str(tmp_path), domain_id=domain, stop_timeout=5.0)
    nodes.add_node('shape', 'trunk_kinematics', 'shape_publisher',
                   params_file=default_config_path(), remaps={'trunk/joint_states': '/in'})
    q = np.linspace(-0.3, 0.3, 8)
    with RosHarness(domain) as ros, nodes:
        probe = ros.node('launch_probe')
        tips = []
        probe.create_subscription(PoseStamped, 'trunk/tip_pose', tips.append, RELIABLE_QOS)
        pub = probe.create_publisher(JointState, '/in', RELIABLE_QOS)
        assert _answers(ros, pub, tips, q, 1), nodes.log_tail('shape')
        nodes.restart('shape')
        assert nodes.poll() is None
        assert _answers(ros, pub, tips, q, 2), nodes.log_tail('shape')
    assert nodes.returncodes()['shape'] is not None


def test_runner_lists_and_refuses_unknown_executables():
    with pytest.raises(ExecutableNotFound, match='no such package|not found'):
        find_executable('no_such_package', 'x', {'AMENT_PREFIX_PATH': ''})
    if 'trunk_kinematics' in packages():
        with pytest.raises(ExecutableNotFound, match='it has: .*shape_publisher'):
            find_executable('trunk_kinematics', 'no_such_executable')
        env = dict(os.environ)
        listed = subprocess.run([sys.executable, '-m', 'trunk_tools.run', '--list'], env=env,
                                capture_output=True, text=True, timeout=WAIT)
        assert 'trunk_kinematics shape_publisher' in listed.stdout.splitlines()
        missing = subprocess.run([sys.executable, '-m', 'trunk_tools.run', 'trunk_kinematics',
                                  'nope'], env=env, capture_output=True, text=True,
                                 timeout=WAIT)
        assert missing.returncode == 1 and 'shape_publisher' in missing.stderr


@needs_install
def test_trunk_run_with_ros_args(tmp_path):
    env = dds_domain('launch: trunk_run')
    domain = int(env['ROS_DOMAIN_ID'])
    cmd = [os.path.join(ROOT, 'src', 'trunk_run'), 'trunk_kinematics', 'shape_publisher',
           '--ros-args', '-r', 'trunk/joint_states:=/other', '-p', 'points_per_section:=3',
           '--params-file', default_config_path()]
    log = open(tmp_path / 'trunk_run.log', 'w')
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    q = np.linspace(0.2, -0.2, 8)
    try:
        with RosHarness(domain) as ros:
            probe = ros.node('run_probe')
            tips, markers = [], []
            probe.create_subscription(PoseStamped, 'trunk/tip_pose', tips.append, RELIABLE_QOS)
            probe.create_subscription(MarkerArray, 'trunk/markers', markers.append,
                                      RELIABLE_QOS)
            pub = probe.create_publisher(JointState, '/other', RELIABLE_QOS)
            # Generous: the wrapper checks (and may redo) the colcon build first.
            assert _answers(ros, pub, tips, q, 5, timeout=120.0), \
                (tmp_path / 'trunk_run.log').read_text()
            assert ros.spin_until(lambda: markers, WAIT)
        model = RobotConfig.from_yaml().model()
        line = markers[-1].markers[0]
        assert len(line.points) == 1 + model.n_sections * 3
        p = tips[-1].pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], model.frames(q)[-1][:3, 3], atol=1e-12)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=WAIT)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    assert proc.returncode in (0, -signal.SIGINT), (tmp_path / 'trunk_run.log').read_text()
