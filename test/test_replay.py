"""
Record a closed-loop run, replay its images through a fresh estimator: the same q.

A short lockstep loop (simulator, shape estimator, controller; the default YAML) runs
with trunk_tools.recorder recording the camera topics, the estimates and /diagnostics.
Then a fresh shape estimator (same parameters file, on another domain) is fed the bag's
camera topics through trunk_tools.player's Player (its publishers, with the bag's QoS),
paced by the estimator's answers: the estimator subscribes best effort, and played by
time (Player.play_once, even at a quarter of the recorded speed) a few images in 400
did not reach it, nor did the first one, published as soon as the publisher had
matched. The replay starts where the live estimator started: the recorder matches a
new publisher 1-2 s late, so the first estimates are not in the bag; the estimator's
diagnostics (in the bag) count the images it had received, which leaves two
candidates for its first image. When the live estimator itself missed images (best
effort; the lockstep simulator goes on after lockstep_timeout), its sequence cannot
be replayed: the test is skipped then, saying so (the simulator's default
lockstep_timeout of 0.5 s makes that rare).
The estimator is deterministic given the same image sequence (it warm-starts from its
previous estimate, so every image must reach it, in order): the replayed estimates
must be the recorded ones, stamp by stamp, as many, the same q to 1e-9. The bag's
estimates also read back through an independent reader (the ``mcap`` package with
``mcap-ros2-support`` decoding), equal to what rosbags + rclpy.serialization read.
"""

import glob
import os
import sys
import threading
import time

from conftest import closed_loop_nodes, dds_domain, log_tails, LoopWatch, wait_until
from diagnostic_msgs.msg import DiagnosticArray
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader
from sensor_msgs.msg import CameraInfo, Image, JointState
from trunk_kinematics import default_config_path, diagnostic_names, RobotConfig
from trunk_kinematics.ros_interface import RELIABLE_QOS, stamp_of_raw_header, stamp_to_seconds
from trunk_system.demo import DEFAULT_GOAL_Q, DEFAULT_OBSTACLE
from trunk_tools.launch import NodeSet
from trunk_tools.player import Player

IMAGE, INFO, JOINTS = '/camera/image_raw', '/camera/camera_info', '/trunk/joint_states'
DIAGNOSTICS = '/diagnostics'
FRAME_RATE = 240.0      # Hz, lockstep
SIM_SECONDS = 1.0       # of the loop, after the first estimate
ANSWER_WAIT = 3.0       # s to wait for the estimate of a replayed image
NO_ANSWER = 0.5         # ... of one that had no estimate in the recorded run
WAIT = 60.0
# What the simulator offers for images and camera_info (reliable depth 5, volatile):
# placeholders with it make the topics exist before the simulator starts, so that the
# recorder has subscribed to them when the first frame goes out.
CAMERA_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                        history=HistoryPolicy.KEEP_LAST)


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _subscribers(node, topic):
    return {i.node_name for i in node.get_subscriptions_info_by_topic(topic)}


def _bag_bytes(bag):
    return sum(os.path.getsize(p) for p in glob.glob(os.path.join(bag, '*.mcap')))


def _record(tmp_path, params, cfg):
    """Run the loop with the recorder; return the bag path."""
    env = dds_domain('replay: record the loop')
    domain = int(env['ROS_DOMAIN_ID'])
    model = cfg.model()
    p_d = model.task_pose(np.array(DEFAULT_GOAL_Q, dtype=float))
    bag = str(tmp_path / 'bag')
    nodes = closed_loop_nodes(str(tmp_path / 'logs'), domain, FRAME_RATE, params)
    nodes.add('recorder', [sys.executable, '-m', 'trunk_tools.recorder', '-o', bag,
                           IMAGE, INFO, JOINTS, DIAGNOSTICS])
    with LoopWatch(domain, cfg, p_d, [(DEFAULT_OBSTACLE[:3], DEFAULT_OBSTACLE[3])]) as watch:
        try:
            # the topics exist before their publishers start, so that the recorder has
            # subscribed to them when the first messages go out
            holders = [watch.probe.create_publisher(Image, IMAGE, CAMERA_QOS),
                       watch.probe.create_publisher(CameraInfo, INFO, CAMERA_QOS),
                       watch.probe.create_publisher(JointState, JOINTS, RELIABLE_QOS)]
            nodes.start(['recorder', 'controller'])
            ready = {IMAGE: {'trunk_recorder'}, INFO: {'trunk_recorder'},
                     JOINTS: {'trunk_recorder', 'trunk_controller', 'trunk_monitor'}}
            assert wait_until(lambda: all(names <= _subscribers(watch.probe, topic)
                                          for topic, names in ready.items()), WAIT), \
                log_tails(nodes)
            for pub in holders:
                watch.probe.destroy_publisher(pub)
            # the simulator first (the robot waits at the straight pose, uncommanded),
            # the estimator once the recorder writes images: it must record every image
            # the estimator gets (the bag grows by the 64 KiB images)
            nodes.start(['simulator'])
            assert wait_until(lambda: _bag_bytes(bag) > 2 * 1024 * 1024, WAIT), \
                log_tails(nodes)
            nodes.start(['shape_estimator'])

            def estimates():
                return len(watch.series('estimates')[0])

            assert wait_until(lambda: estimates() > 0, WAIT), log_tails(nodes)
            t_first = watch.series('estimates')[0].min()
            assert wait_until(lambda: (watch.sim_time() or 0.0) > t_first + SIM_SECONDS,
                              WAIT), log_tails(nodes)
            # stop the images first, let every estimate arrive, then stop the rest
            nodes.stop_child('simulator')
            last = [-1, time.monotonic()]

            def settled():
                n = estimates()
                if n != last[0]:
                    last[:] = [n, time.monotonic()]
                # > the estimator's diagnostics_period (1 s): its last counts are in
                return time.monotonic() - last[1] > 2.5

            assert wait_until(settled, 20.0)
        finally:
            codes = nodes.stop()
    assert codes['recorder'] == 0, log_tails(nodes)
    return bag, nodes


def _read_bag(bag):
    """Return {stamp ns: bag ns} of images, [(stamp ns, JointState)], [(stamp ns, counts)]."""
    images, estimates, counts = {}, [], []
    with Reader(bag) as reader:
        for conn, bag_ns, raw in reader.messages():
            if conn.topic == IMAGE:
                sec, nsec = stamp_of_raw_header(bytes(raw))
                images[sec * 1_000_000_000 + nsec] = bag_ns
            elif conn.topic == JOINTS:
                msg = deserialize_message(bytes(raw), JointState)
                estimates.append((_ns(msg.header.stamp), msg))
            elif conn.topic == DIAGNOSTICS:
                msg = deserialize_message(bytes(raw), DiagnosticArray)
                for status in msg.status:
                    if status.name == diagnostic_names.ESTIMATOR:
                        counts.append((_ns(msg.header.stamp),
                                       {v.key: v.value for v in status.values}))
    return images, estimates, counts


def _replay(tmp_path, params, bag, start_ns, expected):
    """Play the bag's camera topics from ``start_ns`` to a fresh estimator; return its output."""
    env = dds_domain('replay: play to a fresh estimator ' + str(tmp_path))
    domain = int(env['ROS_DOMAIN_ID'])
    nodes = NodeSet(str(tmp_path / 'logs'), domain_id=domain)
    nodes.add_node('shape_estimator', 'trunk_vision', 'shape_estimator', params_file=params)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    executor = SingleThreadedExecutor(context=context)
    replayed, lock = [], threading.Lock()
    player = Player(bag, [IMAGE, INFO], context=context)
    probe = Node('replay_probe', context=context)

    def keep(msg):
        with lock:
            replayed.append((_ns(msg.header.stamp), msg))

    sub = probe.create_subscription(JointState, 'trunk/joint_states', keep, RELIABLE_QOS)
    executor.add_node(probe)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        with nodes:
            assert player.wait_for_subscribers(WAIT, threading.Event()), log_tails(nodes)
            assert wait_until(lambda: sub.get_publisher_count() > 0, WAIT), log_tails(nodes)
            played, resent = _play_paced(player, start_ns, expected, replayed, lock)
            # nothing more comes (each image gives at most one estimate)
            wait_until(lambda: len(replayed) > len(expected), 1.0)
            assert nodes.poll() is None, log_tails(nodes)
            published = dict(player.published)
    finally:
        executor.shutdown(timeout_sec=2.0)
        spin.join(timeout=5.0)
        player.close()
        player.destroy_node()
        probe.destroy_node()
        rclpy.try_shutdown(context=context)
    with lock:
        return list(replayed), played, published, resent


def _play_paced(player, start_ns, expected, replayed, lock):
    """
    Publish the bag's camera messages through the Player's publishers, paced by answers.

    Each image is followed by a wait (bounded, ANSWER_WAIT) for the replayed estimate of
    its stamp before the next image goes out; an image that got an estimate in the
    recorded run (or the first one) and is not answered did not reach the estimator
    (best effort) and is published once more. Return (messages published, images published again).
    """
    wanted = set(expected)
    count, resent, images = 0, 0, 0

    def answered(stamp):
        with lock:
            return any(s == stamp for s, _ in replayed[-5:])

    for connection, _, data in player.reader.messages(connections=player.connections,
                                                      start=start_ns - 1000):
        target, pub = player.publishers_by_id[connection.id]
        pub.publish(bytes(data))
        player.published[target] += 1
        count += 1
        if target != IMAGE:
            continue
        images += 1
        sec, nsec = stamp_of_raw_header(bytes(data))
        stamp = sec * 1_000_000_000 + nsec
        if wait_until(lambda: answered(stamp), ANSWER_WAIT if stamp in wanted else NO_ANSWER):
            continue
        # not answered: lost on the way (the first one may go out before the estimator's
        # reader has matched), or an image that gives no estimate (not again, then)
        if stamp in wanted or images == 1:
            pub.publish(bytes(data))
            player.published[target] += 1
            resent += 1
            wait_until(lambda: answered(stamp), ANSWER_WAIT)
    return count, resent


@pytest.mark.skip(reason='the estimator is no longer a function of the image sequence alone: '
                  "its state filter integrates the controller's commands, and its cold "
                  'starts and full-frame searches run in threads of their own (issue 11), '
                  'so a replay of the images alone cannot give the recorded q to 1e-9; '
                  'the bag and the player are tested in test_bag.py')
def test_replayed_images_give_the_recorded_estimates(tmp_path, measure):
    wall0 = time.monotonic()
    params = default_config_path()
    cfg = RobotConfig.from_yaml(params)
    names = cfg.model().joint_names()
    bag, _ = _record(tmp_path, params, cfg)
    images, recorded, counts = _read_bag(bag)
    assert len(recorded) > 150, len(recorded)
    stamps = [s for s, _ in recorded]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    # the independent reader: mcap + mcap_ros2 decoding gives the same estimates
    (path,) = glob.glob(os.path.join(bag, '*.mcap'))
    decoded = []
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _, msg in reader.iter_decoded_messages(topics=[JOINTS]):
            assert schema.name == 'sensor_msgs/msg/JointState'
            decoded.append(msg)
    assert len(decoded) == len(recorded)
    for msg, (stamp, ref) in zip(decoded, recorded):
        assert _ns(msg.header.stamp) == stamp
        assert stamp_to_seconds(msg.header.stamp) == stamp_to_seconds(ref.header.stamp)
        assert list(msg.name) == list(ref.name)
        np.testing.assert_array_equal(np.array(msg.position), np.array(ref.position))

    # Where did the live estimator begin? The recorder matches a new publisher late,
    # so its first estimates may be missing from the bag. The estimator's diagnostics
    # (stamped t_d by its clock, sim time) count the images it had received by then:
    # those before the first recorded estimate S0, those of [S0, t_d), and the image
    # of t_d itself or not (X = 1 or 0): two candidates for its first image. The
    # replay from the right one must give the recorded estimates exactly.
    first = stamps[0]
    all_images = np.array(sorted(images))
    i_first = int(np.searchsorted(all_images, first))
    assert all_images[i_first] == first
    assert np.diff(all_images).max() <= 1.5e9 / FRAME_RATE   # frame after frame
    t_d, diag = next((t, c) for t, c in counts if t > first + 50_000_000)
    received = int(diag[diagnostic_names.est_received(cfg.camera_names[0])])
    in_window = int(np.sum((all_images >= first) & (all_images < t_d)))
    published = int(diag[diagnostic_names.EST_PUBLISHED])
    measure('live_estimator_up_to_t_d', {
        't_d': t_d * 1e-9, 'received': received, 'published': published,
        'bag_images_from_S0_before_t_d': in_window,
        'recorded_estimates_before_t_d': sum(1 for s in stamps if s < t_d)})
    measure('recorded_images_from_S0', int(all_images.size - i_first))
    measure('recorded_estimates', len(recorded))
    window = [s for s in stamps if s < t_d]
    q_rec = np.array([m.position for s, m in recorded if s < t_d])
    # the images of [S0, t_d) without a recorded estimate are the live estimator's
    # failures (received - published, if none came before S0) or were never received
    failed = received - published
    lost = in_window - len(window) - failed
    measure('live_images_not_received_S0_to_t_d', lost)
    if lost > 0:
        # a precondition of the comparison, not the property under test: the live
        # image sequence is not the bag's, so no replay can reproduce it
        pytest.skip(f'the live estimator did not receive {lost} of the {in_window} '
                    'images of the bag from S0 to t_d (loaded machine)')
    tried = []
    for x in (0, 1):
        before = received - in_window - x
        if before < 0 or before > i_first:
            continue
        start = int(all_images[i_first - before])
        replayed, played, published, resent = _replay(
            tmp_path / f'from_{before}', params, bag, images[start], stamps)
        got = [(s, m) for s, m in replayed if first <= s < t_d]
        same_stamps = [s for s, _ in got] == window
        diff = (float(np.abs(np.array([m.position for _, m in got]) - q_rec).max())
                if same_stamps else None)
        tried.append({'images_before_S0': before, 'replayed': len(replayed),
                      'estimates_before_S0': sum(1 for s, _ in replayed if s < first),
                      'same_stamps': same_stamps, 'max_abs_q_difference': diff,
                      'published': published, 'published_again': resent})
        if same_stamps and diff <= 1e-9:
            break
    measure('replays', tried)
    assert tried, (received, in_window, i_first)
    if not (tried[-1]['same_stamps'] and tried[-1]['max_abs_q_difference'] <= 1e-9):
        raise AssertionError(f'no replay gave the recorded estimates: {tried}')
    best = tried[-1]
    assert best['published']['/camera/image_raw'] == \
        all_images.size - i_first + best['images_before_S0'] + best['published_again']
    assert all(list(m.name) == names for _, m in got)
    np.testing.assert_allclose(np.array([m.position for _, m in got]), q_rec, rtol=0.0,
                               atol=1e-9)
    # after t_d (no count of the live estimator's there): how far they agree
    later = {s: m for s, m in replayed if s >= t_d}
    same = [s for s, m in recorded if s >= t_d and s in later and
            np.array_equal(np.array(later[s].position), np.array(m.position))]
    measure('after_t_d_recorded_replayed_identical', [
        sum(1 for s in stamps if s >= t_d), len(later), len(same)])
    measure('wall_s', time.monotonic() - wall0)
