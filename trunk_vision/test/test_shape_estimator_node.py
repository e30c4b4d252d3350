"""The shape_estimator node in-process: several cameras' rendered images in, q out."""

import os
import threading
import time

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_srvs.srv import Trigger
from trunk_kinematics import load_parameters, RobotConfig
from trunk_kinematics.cpu_by_stage import parse_means
from trunk_kinematics.ros_camera import camera_info_msg, image_msg
from trunk_kinematics.ros_interface import joint_state_vector, RELIABLE_QOS, SENSOR_QOS
from trunk_kinematics.testing import RosHarness
from trunk_sim.camera import CameraRig
from trunk_vision.reference import load_reference
from trunk_vision.shape_estimator_node import ShapeEstimatorNode, WORKER_STAGES

THREE = ['cam0', 'cam1', 'cam2']
Q = np.array([0.4, 1.2, -0.8, -1.5, 1.9, 1.8, -0.3, 1.2])   # bent, well seen by cam0-cam2


def _overrides(**extra):
    params = load_parameters()
    params['camera_names'] = THREE
    params.update(extra)
    return [Parameter(k, value=v) for k, v in params.items() if not k.startswith('cam3.')]


def _config():
    params = load_parameters()
    params['camera_names'] = THREE
    for k in [k for k in params if k.startswith('cam3.')]:
        del params[k]
    return RobotConfig.from_parameters(params)


@pytest.fixture
def ros():
    with RosHarness() as harness:
        yield harness


class _Feed:
    """Publishes the three cameras' renders of q with one stamp, and records estimates."""

    def __init__(self, ros, cfg, noise=1.0):
        self.ros, self.cfg = ros, cfg
        self.rig = CameraRig.from_config(cfg, noise_sigma=noise, seed=3)
        self.probe = ros.node('probe')
        self.pubs = {n: self.probe.create_publisher(Image, f'{n}/image_raw', SENSOR_QOS)
                     for n in THREE}
        self.info = {n: self.probe.create_publisher(CameraInfo, f'{n}/camera_info',
                                                    SENSOR_QOS) for n in THREE}
        self.got = []
        self.probe.create_subscription(JointState, 'trunk/joint_states', self.got.append,
                                       RELIABLE_QOS)

    def frame(self, q, sec, nanosec=0, skip=()):
        stamp = Time(sec=sec, nanosec=nanosec)
        frames = self.rig.render_all(q)
        for name in THREE:
            if name in skip:
                continue
            self.pubs[name].publish(image_msg(frames[name].image, stamp, name + '_optical'))
        return stamp

    def wait_matched(self):
        assert self.ros.spin_until(lambda: all(p.get_subscription_count() >= 1
                                               for p in self.pubs.values()), 10.0)


def _q_of(node, msg):
    q, problem = joint_state_vector(msg, node.names)
    assert problem is None
    return q


def test_three_cameras_in_joint_states_out_with_stamps(ros):
    cfg = _config()
    model = cfg.model()
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    assert list(node.slots) == THREE
    feed = _Feed(ros, cfg)
    feed.wait_matched()
    stamps = []
    for k in range(12):
        n = len(feed.got)
        stamps.append(feed.frame(Q, 10, 1000 * k))
        # the first frame set goes to a cold start; later ones are tracked
        ros.spin_until(lambda: len(feed.got) > n or (k == 0 and node.counts['cold starts ok']),
                       10.0)
        ros.spin_for(0.02)
    assert node.counts['cold starts ok'] >= 1
    assert len(feed.got) >= 8
    got_stamps = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in feed.got]
    assert set(got_stamps) <= {(s.sec, s.nanosec) for s in stamps}
    assert got_stamps == sorted(got_stamps)
    tip = model.tip_frame(Q)[:3, 3]
    for msg in feed.got:
        # every camera's markers in one fit: the tip to a few tenths of a mm
        assert np.linalg.norm(model.tip_frame(_q_of(node, msg))[:3, 3] - tip) < 1e-3
    assert sum(s.tracked for s in node.slots.values()) > 0


def test_a_silent_camera_does_not_stall_the_estimator(ros):
    cfg = _config()
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides(
        silent_after=0.2, set_timeout=0.05)))
    feed = _Feed(ros, cfg)
    feed.wait_matched()
    for k in range(5):
        n = len(feed.got)
        feed.frame(Q, 20, 1000 * k)
        ros.spin_until(lambda: len(feed.got) > n, 10.0)
    n = len(feed.got)
    assert n >= 3
    # cam2 goes silent: after silent_after the sets are complete without it
    for k in range(5, 15):
        m = len(feed.got)
        feed.frame(Q, 20, 1000 * k, skip=('cam2',))
        ros.spin_until(lambda: len(feed.got) > m, 5.0)
    assert len(feed.got) >= n + 8
    assert node.slots['cam2'].received == 5


def test_a_cold_start_does_not_block_the_image_callback(ros):
    cfg = _config()
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    release = threading.Event()
    real_cold = node._cold

    def slow_cold(*args):
        release.wait(20.0)          # a deliberately slow fit
        real_cold(*args)

    node._cold = slow_cold
    feed = _Feed(ros, cfg)
    feed.wait_matched()
    for k in range(10):
        feed.frame(Q, 30, 1000 * k)
        ros.spin_for(0.03)
    # frames keep being received while the cold start runs, and nothing is published
    assert all(node.slots[n].received >= 8 for n in THREE)
    assert node.counts['frame sets'] >= 5
    assert feed.got == []
    release.set()
    assert ros.spin_until(lambda: node.counts['cold starts ok'] >= 1, 20.0)
    for k in range(10, 16):
        feed.frame(Q, 30, 1000 * k)
        ros.spin_for(0.05)
    assert ros.spin_until(lambda: len(feed.got) >= 1, 10.0)


def test_the_search_for_lost_markers_runs_at_most_every_search_period(ros):
    cfg = _config()
    period = 0.4
    t_start = time.monotonic()
    node = ros.add(ShapeEstimatorNode(context=ros.context,
                                      parameter_overrides=_overrides(search_period=period)))
    searches = []
    node.pipeline.search = lambda name, img, t=None: searches.append((name, time.monotonic()))
    real_track = node._track

    def track_losing(name, frame, expected):
        det = real_track(name, frame, expected)
        node.slots[name].search_image = frame.image, 0.0   # as if a marker were lost each time
        return det

    node._track = track_losing
    feed = _Feed(ros, cfg)
    feed.wait_matched()
    for k in range(40):
        feed.frame(Q, 40, 1000 * k)
        ros.spin_for(0.02)
    t_end = time.monotonic()
    done = [s for s in searches if s[1] <= t_end]
    assert node.counts['frame sets'] >= 10
    assert {name for name, _ in done} == set(THREE)
    # once per camera per period at most, whatever the frame rate (it was woken by
    # every image before, and searched at the frame rate)
    assert len(done) <= len(THREE) * ((t_end - t_start) / period + 1)


def test_a_robot_that_jumped_is_estimated_again_after_reacquire_after(ros):
    # the robot moves from the fuzz campaign's bent pose to Q between two frame sets:
    # the prediction no longer finds it (VisionPipeline's test: it would never be
    # estimated again), and starting again does (reacquire_after, set while running)
    cfg = _config()
    model = cfg.model()
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    assert node.set_parameters([Parameter('reacquire_after', value=0.2)])[0].successful
    assert node.pipeline.reacquire_after == 0.2
    feed = _Feed(ros, cfg)
    feed.wait_matched()
    bent = np.array([-2.083, -0.672, -1.929, -0.743, 1.378, 1.215, 0.288, -1.376])
    step = 20_000_000                              # 20 ms of stamps a frame set

    def frame(q, k):
        feed.frame(q, 50 + step * k // 10 ** 9, step * k % 10 ** 9)
        ros.spin_for(0.03)

    def seen(q, since):
        tip = model.tip_frame(q)[:3, 3]
        return any(np.linalg.norm(model.tip_frame(_q_of(node, m))[:3, 3] - tip) < 1e-3
                   for m in feed.got[since:])

    k = 0
    while not seen(bent, 0) and k < 100:
        frame(bent, k)
        k += 1
    assert seen(bent, 0), 'no estimate of the bent pose'
    n_before = len(feed.got)
    for j in range(50):                            # 1 s of stamps
        frame(Q, k + j)
        if seen(Q, n_before):
            break
    assert seen(Q, n_before), (node.pipeline.reacquisitions, node.last_status)
    assert node.pipeline.reacquisitions >= 1


def test_diagnostics_say_which_marker_tracking_lost_and_why(ros):
    cfg = _config()
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    feed = _Feed(ros, cfg)
    said = []
    feed.probe.create_subscription(DiagnosticArray, '/diagnostics', said.append, RELIABLE_QOS)
    feed.wait_matched()
    k = 0
    while not feed.got and k < 200:               # until tracking has an estimate to go on
        feed.frame(Q, 40, 1000 * k)
        ros.spin_for(0.02)
        k += 1
    assert feed.got
    first = feed.rig.render_all(Q)['cam0']
    hidden = min(m for m, seen in first.unhidden.items() if seen)
    c = first.corners[hidden]
    x0, y0 = np.floor(c.min(axis=0)).astype(int) - 3
    x1, y1 = np.ceil(c.max(axis=0)).astype(int) + 4
    slot = node.slots['cam0']
    for j in range(100):
        if slot.lost_ids.get(hidden, 0) >= 3:
            break
        stamp = Time(sec=41, nanosec=1000 * j)
        for name, frame in feed.rig.render_all(Q).items():
            img = frame.image.copy()
            if name == 'cam0':                    # the marker painted over with the background
                img[max(y0, 0):y1, max(x0, 0):x1] = int(np.median(img))
            feed.pubs[name].publish(image_msg(img, stamp, name + '_optical'))
        ros.spin_for(0.02)
    assert slot.lost_ids.get(hidden, 0) >= 3
    node.publish_diagnostics()
    assert ros.spin_until(lambda: said, 5.0)
    values = {kv.key: kv.value for kv in said[-1].status[0].values}
    by_id = dict(item.split(': ') for item in values['cam0 markers lost by id'].split(', '))
    assert int(by_id[str(hidden)]) >= 3
    assert sum(int(n) for n in by_id.values()) == int(values['cam0 markers lost'])
    reasons = {k: int(v) for k, v in values.items() if k.startswith('cam0 markers lost (')}
    # every loss has its reason (a failed check, or a rest); a failure that the window
    # around the prediction then mended has one too
    assert sum(reasons.values()) >= int(values['cam0 markers lost']) >= 3


def test_cpu_by_stage_charges_every_stage_of_the_frame_sets_in_diagnostics(ros):
    cfg = _config()
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    assert not node.cpu.enabled                 # off by default: no clock reads
    feed = _Feed(ros, cfg)
    said = []
    feed.probe.create_subscription(DiagnosticArray, '/diagnostics', said.append, RELIABLE_QOS)
    feed.wait_matched()
    k = 0
    while not feed.got and k < 200:             # until frame sets are tracked and fitted
        feed.frame(Q, 50, 1000 * k)
        ros.spin_for(0.02)
        k += 1
    assert feed.got

    def idle():
        # no frame waiting, and no frame set begun for 0.1 s: none in flight
        before = node.counts['frame sets']
        ros.spin_for(0.1)
        return (node.counts['frame sets'] == before
                and all(s.latest is None for s in node.slots.values()))
    assert ros.spin_until(idle, 10.0)
    result = node.set_parameters([Parameter('cpu_by_stage', value=True)])[0]
    assert result.successful and node.cpu.enabled
    estimated = node.counts['frame sets']
    published = len(feed.got)
    for j in range(10):
        feed.frame(Q, 51, 1000 * j)
        ros.spin_until(lambda: len(feed.got) > published + j, 5.0)
    assert ros.spin_until(idle, 10.0)
    assert node.counts['frame sets'] > estimated
    node.publish_diagnostics()
    assert ros.spin_until(lambda: said, 5.0)
    values = {kv.key: kv.value for kv in said[-1].status[0].values}
    units = int(values['worker CPU by stage: frame sets'])
    # every frame set since it was turned on, and none from before
    assert units == node.counts['frame sets'] - estimated
    means = parse_means(values['worker CPU per frame set by stage (us)'])
    assert list(means) == list(WORKER_STAGES)
    for stage in ('intake', 'track', 'fit', 'filter', 'publish'):
        assert means[stage] > 0.0, stage
    # three cameras tracked and fitted: far more than a microsecond's clock read, and
    # less than the whole of the ~20 ms a frame set had here
    assert 10.0 < means['track'] + means['fit'] < 20_000.0


@pytest.mark.parametrize('nice', [0, 5])
def test_the_search_and_cold_threads_run_background_nice_below_the_worker(ros, nice):
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    node = ros.add(ShapeEstimatorNode(context=ros.context,
                                      parameter_overrides=_overrides(background_nice=nice)))
    assert ros.spin_until(lambda: None not in (node.search_tid, node.cold_tid), 5.0)
    assert node.cold_tid != node.search_tid
    for tid in (node.search_tid, node.cold_tid):
        assert os.getpriority(os.PRIO_PROCESS, tid) == min(19, base + nice)
    # the worker, which tracks and fits, keeps the process's priority
    assert os.getpriority(os.PRIO_PROCESS, node._worker.native_id) == base


def test_cpu_affinity_pins_every_thread_of_the_process_and_refuses_cpus_not_there(ros):
    from trunk_kinematics.affinity import pin_process
    original = os.sched_getaffinity(0)
    cpu = max(original)
    try:
        node = ros.add(ShapeEstimatorNode(context=ros.context,
                                          parameter_overrides=_overrides(cpu_affinity=[cpu])))
        assert ros.spin_until(lambda: None not in (node.search_tid, node.cold_tid), 5.0)
        # the node's threads, the middleware's and this one (the process's, all of them)
        # but the background jobs, on the CPUs left (the same one when there is no other)
        background = {node.search_tid, node.cold_tid}
        threads = [int(t) for t in os.listdir('/proc/self/task')]
        assert background | {node._worker.native_id} <= set(threads)
        assert all(os.sched_getaffinity(t) == {cpu} for t in threads if t not in background)
        left = (original - {cpu}) or {cpu}
        assert node.background_cpus == sorted(original - {cpu})
        assert all(os.sched_getaffinity(t) == left for t in background)
    finally:
        pin_process(original)
    with pytest.raises(ValueError, match=r'parameter cpu_affinity: CPUs \[4095\] are not on '
                                         'this machine'):
        ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides(
            cpu_affinity=[4095]))
    assert os.sched_getaffinity(0) == original


def test_malformed_images_and_camera_info_survived(ros):
    cfg = _config()
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    feed = _Feed(ros, cfg)
    feed.wait_matched()
    bad = [Image(), image_msg(np.zeros((10, 10), np.uint8), Time(sec=1), 'x')]
    wrong_step = image_msg(np.zeros((256, 256), np.uint8), Time(sec=1), 'x')
    wrong_step.step = 100
    neg = image_msg(np.zeros((256, 256), np.uint8), Time(sec=-5), 'x')
    rgb = image_msg(np.zeros((256, 256), np.uint8), Time(sec=1), 'x')
    rgb.encoding = '16UC1'
    for msg in bad + [wrong_step, neg, rgb]:
        feed.pubs['cam0'].publish(msg)      # one at a time: the node keeps only the newest
        ros.spin_for(0.05)
    good_K = node.slots['cam1'].model.K.copy()
    for k_bad, d_bad, model in [(1e300, [0.0] * 5, 'plumb_bob'), (1e10, [0.0] * 5, 'plumb_bob'),
                                (240.0, [0.01, 0.0, 0.0], 'plumb_bob'),
                                (240.0, [0.1, 0.0, 0.0, 0.0], 'equidistant'),
                                (float('nan'), [0.0] * 5, 'plumb_bob')]:
        info = camera_info_msg(node.slots['cam1'].model, Time(sec=1))
        info.k[0] = k_bad
        info.d = d_bad
        info.distortion_model = model
        feed.info['cam1'].publish(info)
        ros.spin_for(0.05)
    assert ros.spin_until(lambda: node.slots['cam0'].drops.total >= 5
                          and node.slots['cam1'].info_drops.total >= 4, 10.0)
    np.testing.assert_array_equal(node.slots['cam1'].model.K, good_K)
    # the node still estimates afterwards
    for k in range(6):
        feed.frame(Q, 40, 1000 * k)
        ros.spin_for(0.05)
    assert ros.spin_until(lambda: len(feed.got) >= 1, 15.0)


def test_capture_reference_service(ros, tmp_path):
    cfg = _config()
    path = str(tmp_path / 'ref.yaml')
    node = ros.add(ShapeEstimatorNode(context=ros.context,
                                      parameter_overrides=_overrides(reference_file=path)))
    feed = _Feed(ros, cfg)
    feed.wait_matched()
    client = feed.probe.create_client(Trigger, 'capture_reference')
    assert client.wait_for_service(timeout_sec=5.0)
    future = client.call_async(Trigger.Request())
    assert ros.spin_until(future.done, 5.0) and future.result().success
    feed.frame(np.zeros(8), 50)
    assert ros.spin_until(lambda: not node.capture_pending, 10.0)
    assert set(node.references) == set(THREE)
    # the straight trunk: each camera sees the collar faces turned towards it
    assert all(len(v) >= 3 for v in node.references.values())
    refs = node.estimator.references
    for name, markers in node.references.items():
        for m, c in markers.items():
            np.testing.assert_allclose(refs[name][m], c)
    saved, q_ref = load_reference(path)
    assert set(saved) == set(THREE) and np.allclose(q_ref, cfg.q_ref)
    for name, markers in node.references.items():
        for m, c in markers.items():
            np.testing.assert_allclose(saved[name][m], c)


def test_bad_configuration_refuses_to_start(ros):
    with pytest.raises(ValueError, match='method'):
        ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides(method='best'))
    with pytest.raises(ValueError, match='camera_names'):
        ShapeEstimatorNode(context=ros.context,
                           parameter_overrides=_overrides(camera_names=['cam0', 'cam0']))


def test_parameter_table_refuses_misspelt_names_and_applies_after_set(ros):
    from trunk_kinematics.params import ParamError
    from trunk_vision.shape_estimator_node import ESTIMATOR_NODE_PARAMETERS
    with pytest.raises(ParamError) as err:
        ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides(metod='x'))
    assert err.value.name == 'metod'
    with pytest.raises(ParamError, match='parameter process_std: must have 2 entries'):
        ShapeEstimatorNode(context=ros.context,
                           parameter_overrides=_overrides(process_std=[0.1]))
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides(
        sync_window=0.01)))
    assert node.parameter_table is ESTIMATOR_NODE_PARAMETERS
    assert node.values['sync_window'] == 0.01 and node.values['method'] == 'refined'
    estimator, state_filter = node.estimator, node.state_filter
    result = node.set_parameters([Parameter('method', value='best')])[0]
    assert not result.successful and "must be one of 'homography', 'refined'" in result.reason
    result = node.set_parameters([Parameter('corner_sigma', value=0.5)])[0]
    assert not result.successful     # read only
    assert node.set_parameters([Parameter('method', value='homography'),
                                Parameter('set_timeout', value=1)])[0].successful
    assert node.values['method'] == 'homography' and node.values['set_timeout'] == 1.0
    assert isinstance(node.values['set_timeout'], float)
    # applied in place: the estimator (its warm start) and the filter stay
    assert node.estimator is estimator and node.state_filter is state_filter


def test_future_and_backwards_stamps_are_refused_and_do_not_freeze_the_filter(ros):
    cfg = _config()
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    feed = _Feed(ros, cfg)
    feed.wait_matched()
    now = node.get_clock().now().seconds_nanoseconds()[0]
    for k in range(4):
        n = len(feed.got)
        feed.frame(Q, now - 10, 1000 * k)
        ros.spin_until(lambda: len(feed.got) > n or (k == 0 and node.counts['cold starts ok']),
                       10.0)
    assert ros.spin_until(lambda: len(feed.got) >= 1, 10.0)
    # one image set stamped an hour ahead is refused: it must not become the filter's time
    feed.frame(Q, now + 3600)
    assert ros.spin_until(lambda: all(
        s.drops.counts.get('stamp in the future') == 1 for s in node.slots.values()), 10.0)
    # a set before the last accepted one is refused too
    feed.frame(Q, now - 20)
    assert ros.spin_until(lambda: all(
        s.drops.counts.get('stamp before the previous one') == 1
        for s in node.slots.values()), 10.0)
    # commands: a future stamp and a wrong length are refused, a good one is kept
    names = node.names
    pub = feed.probe.create_publisher(JointState, 'trunk/velocity_command', RELIABLE_QOS)
    assert ros.wait_for_subscribers(pub)
    from trunk_kinematics.ros_interface import make_joint_state
    pub.publish(make_joint_state(names, Time(sec=now + 3600), velocity=np.zeros(8)))
    pub.publish(make_joint_state(names[:3], Time(sec=now), velocity=np.zeros(3)))
    assert ros.spin_until(lambda: node.command_drops.counts == {
        'stamp in the future': 1, 'wrong number of values': 1}, 10.0)
    assert node.state_filter.time is not None and node.state_filter.time < now
    # and later frames are still estimated, at their own stamps
    n = len(feed.got)
    for k in range(4):
        feed.frame(Q, now - 5, 1000 * k)
        ros.spin_for(0.05)
    assert ros.spin_until(lambda: len(feed.got) > n, 15.0)
    assert feed.got[-1].header.stamp.sec == now - 5
