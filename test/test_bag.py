"""
Record and replay over DDS: trunk_tools.recorder and trunk_tools.player as processes.

A test node publishes a burst of Images, JointStates and PoseStamped (three QoS
profiles); the recorder (another process) writes them into a bag. The bag must hold
every message, byte for byte, in order, with the publishers' QoS in metadata.yaml; an
independent reader (the ``mcap`` package with ``mcap-ros2-support`` decoding) must read
it back; the player must publish the same bytes in the same order, with topic
selection, remapping, start offset, rate and /clock.
"""

import os
import signal
import subprocess
import sys

from conftest import dds_domain
from geometry_msgs.msg import PoseStamped
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
from numpy.testing import assert_array_equal
import pytest
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState
from trunk_kinematics.testing import RosHarness
import yaml

IMAGE, JOINTS, POSE = '/camera/image_raw', '/trunk/joint_states', '/trunk/tip_pose'
N_IMAGES, N_JOINTS, N_POSES = 30, 40, 12
NAMES = ['phi1', 'kappa1', 'phi2', 'kappa2', 'phi3', 'kappa3', 'phi4', 'kappa4']
WAIT = 20.0
TYPES = {IMAGE: Image, JOINTS: JointState, POSE: PoseStamped}


def _messages(rng):
    """Return [(topic, msg)] in publishing order: the three types interleaved."""
    out = []
    for i in range(max(N_IMAGES, N_JOINTS, N_POSES)):
        if i < N_IMAGES:
            img = Image(height=256, width=256, encoding='mono8', is_bigendian=0, step=256)
            img.header.stamp.sec, img.header.stamp.nanosec = 100 + i, 7 * i
            img.header.frame_id = 'trunk_camera_optical'
            img.data = rng.integers(0, 256, 256 * 256, dtype=np.uint8).tobytes()
            out.append((IMAGE, img))
        if i < N_JOINTS:
            js = JointState(name=NAMES, position=rng.normal(size=8).tolist())
            js.header.stamp.sec = 100 + i
            out.append((JOINTS, js))
        if i < N_POSES:
            pose = PoseStamped()
            pose.header.frame_id = 'trunk_base'
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (
                float(v) for v in rng.normal(size=3))
            pose.pose.orientation.w = 1.0
            out.append((POSE, pose))
    return out


def _stop(proc, sig=signal.SIGINT, timeout=30.0):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError('process did not stop:\n' + out)
    return proc.returncode, out


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    """Record the burst once; return the bag, its bytes, the messages, the recorder output."""
    env = dds_domain('bag: record')
    bag = str(tmp_path_factory.mktemp('bags') / 'burst')
    rec = subprocess.Popen(
        [sys.executable, '-m', 'trunk_tools.recorder', '-o', bag, IMAGE, 'trunk/joint_states',
         POSE], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    everything = str(tmp_path_factory.mktemp('bags') / 'all')
    rec_all = subprocess.Popen(
        [sys.executable, '-m', 'trunk_tools.recorder', '-o', everything, '--all', '--exclude',
         '^/(rosout|parameter_events)$'], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    msgs = {IMAGE: [], JOINTS: [], POSE: []}
    deep = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    try:
        with RosHarness(int(env['ROS_DOMAIN_ID'])) as ros:
            node = ros.node('burst_publisher')
            pubs = {IMAGE: node.create_publisher(Image, IMAGE, deep),
                    JOINTS: node.create_publisher(JointState, JOINTS, deep),
                    POSE: node.create_publisher(PoseStamped, POSE, latched)}
            for pub in pubs.values():
                assert ros.wait_for_subscribers(pub, 2, timeout=WAIT), \
                    'the recorders did not subscribe'
            for topic, msg in _messages(np.random.default_rng(6)):
                pubs[topic].publish(msg)
                msgs[topic].append(msg)
            # Reliable, histories deeper than the burst: every sample is delivered; a
            # bounded wait for the acknowledgements before the recorder is stopped.
            for pub in pubs.values():
                assert pub.wait_for_all_acked(Duration(seconds=10.0))
        rc, out = _stop(rec)
        assert rc == 0, out
        rc_all, out_all = _stop(rec_all)
        assert rc_all == 0, out_all
    finally:
        for proc in (rec, rec_all):
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    # The bag's bytes (what the player must publish unchanged). They are not compared
    # with rclpy's serialize_message of the sent messages: that leaves its padding
    # bytes uninitialised. That they are the messages sent is checked by decoding them
    # and comparing with ``msgs``, the message objects that were published.
    bag_bytes = {IMAGE: [], JOINTS: [], POSE: []}
    with Reader(bag) as reader:
        for connection, _, data in reader.messages():
            bag_bytes[connection.topic].append(bytes(data))
    return {'bag': bag, 'bag_bytes': bag_bytes, 'msgs': msgs, 'out': out,
            'all_bag': everything, 'all_out': out_all}


def _counts(out):
    import json
    lines = [x for x in out.splitlines() if x.startswith('counts: ')]
    assert lines, out
    return json.loads(lines[-1][len('counts: '):])


def test_recorder_writes_every_message_with_qos(recorded):
    counts = _counts(recorded['out'])
    for topic, n in ((IMAGE, N_IMAGES), (JOINTS, N_JOINTS), (POSE, N_POSES)):
        assert counts[topic] == {'received': n, 'written': n}, recorded['out']
    with open(os.path.join(recorded['bag'], 'metadata.yaml')) as f:
        meta = yaml.safe_load(f)['rosbag2_bagfile_information']
    assert meta['version'] == 9
    assert meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == N_IMAGES + N_JOINTS + N_POSES
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert topics[IMAGE]['topic_metadata']['type'] == 'sensor_msgs/msg/Image'
    assert topics[IMAGE]['message_count'] == N_IMAGES
    assert topics[JOINTS]['topic_metadata']['type'] == 'sensor_msgs/msg/JointState'
    assert topics[POSE]['topic_metadata']['type'] == 'geometry_msgs/msg/PoseStamped'
    qos = {name: t['topic_metadata']['offered_qos_profiles'] for name, t in topics.items()}
    # What discovery tells of the publishers (DDS does not carry history and depth).
    assert [(q['reliability'], q['durability']) for q in qos[IMAGE]] == [
        ('reliable', 'volatile')]
    assert [(q['reliability'], q['durability']) for q in qos[POSE]] == [
        ('reliable', 'transient_local')]
    assert {'history', 'depth', 'deadline', 'lifespan', 'liveliness',
            'liveliness_lease_duration', 'avoid_ros_namespace_conventions'} <= set(qos[POSE][0])
    assert topics[IMAGE]['topic_metadata']['type_description_hash'].startswith('RIHS01_')
    # Every message, in publishing order: the bag decoded against the message objects
    # that were published (not against anything read from the bag).
    stamps = []
    with Reader(recorded['bag']) as reader:
        got = {IMAGE: [], JOINTS: [], POSE: []}
        for connection, stamp, data in reader.messages():
            got[connection.topic].append(deserialize_message(bytes(data),
                                                             TYPES[connection.topic]))
            stamps.append(stamp)
    assert np.all(np.diff(stamps) >= 0)
    for topic, sent in recorded['msgs'].items():
        assert len(got[topic]) == len(sent), topic
        for i, (back, msg) in enumerate(zip(got[topic], sent)):
            assert back == msg, (topic, i)


def test_independent_mcap_reader_reads_every_message(recorded):
    path = os.path.join(recorded['bag'], os.path.basename(recorded['bag']) + '.mcap')
    raw = {IMAGE: [], JOINTS: [], POSE: []}
    decoded = {IMAGE: [], JOINTS: [], POSE: []}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary.statistics.message_count == N_IMAGES + N_JOINTS + N_POSES
        for schema, channel, message, ros_msg in reader.iter_decoded_messages():
            assert channel.message_encoding == 'cdr'
            assert schema.encoding == 'ros2msg'
            assert 'offered_qos_profiles' in channel.metadata
            raw[channel.topic].append(bytes(message.data))
            decoded[channel.topic].append((schema.name, ros_msg))
    assert raw == recorded['bag_bytes']
    for (name, img), sent in zip(decoded[IMAGE], recorded['msgs'][IMAGE]):
        assert name == 'sensor_msgs/msg/Image'
        assert (img.height, img.width, img.encoding, img.step) == (256, 256, 'mono8', 256)
        assert (img.header.stamp.sec, img.header.stamp.nanosec) == (
            sent.header.stamp.sec, sent.header.stamp.nanosec)
        assert_array_equal(np.frombuffer(bytes(img.data), np.uint8),
                           np.frombuffer(bytes(sent.data), np.uint8))
    for (name, js), sent in zip(decoded[JOINTS], recorded['msgs'][JOINTS]):
        assert name == 'sensor_msgs/msg/JointState'
        assert list(js.name) == NAMES
        assert_array_equal(js.position, sent.position)
    for (name, pose), sent in zip(decoded[POSE], recorded['msgs'][POSE]):
        assert name == 'geometry_msgs/msg/PoseStamped'
        p, s = pose.pose.position, sent.pose.position
        assert_array_equal([p.x, p.y, p.z], [s.x, s.y, s.z])
    assert [len(decoded[t]) for t in (IMAGE, JOINTS, POSE)] == [N_IMAGES, N_JOINTS, N_POSES]


def _player(env, bag, *args):
    return subprocess.Popen(
        [sys.executable, '-m', 'trunk_tools.player', bag, '--wait-for-subscribers', str(WAIT),
         '--delay', '0.5'] + list(args),
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _assert_matched_and_acknowledged(out):
    """Check the player saw every subscriber before playing and got every ack at the end."""
    assert 'not every topic has a subscriber' not in out, out
    assert 'not acknowledged' not in out, out


def _raw_subscriber(node, topic, msg_type, qos, sink):
    return node.create_subscription(msg_type, topic, sink.append, qos, raw=True)


def test_player_publishes_the_same_bytes_in_order(recorded):
    env = dds_domain('bag: play')
    got = {IMAGE: [], JOINTS: [], POSE: []}
    deep = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with RosHarness(int(env['ROS_DOMAIN_ID'])) as ros:
        node = ros.node('replay_probe')
        _raw_subscriber(node, IMAGE, Image, deep, got[IMAGE])
        _raw_subscriber(node, JOINTS, JointState, deep, got[JOINTS])
        _raw_subscriber(node, POSE, PoseStamped, latched, got[POSE])
        player = _player(env, recorded['bag'])
        try:
            assert ros.spin_until(lambda: all(len(got[t]) >= len(recorded['bag_bytes'][t])
                                              for t in got), timeout=30.0), \
                {t: (len(v), [i for i, b in enumerate(recorded['bag_bytes'][t]) if b not in v])
                 for t, v in got.items()}
            out, _ = player.communicate(timeout=30.0)   # it ends after one pass
            rc = player.returncode
        finally:
            if player.poll() is None:
                player.kill()
                player.communicate()
    assert rc == 0, out
    _assert_matched_and_acknowledged(out)
    assert got == recorded['bag_bytes']
    for topic, sent in recorded['msgs'].items():
        assert [deserialize_message(b, TYPES[topic]) for b in got[topic]] == sent, topic
    assert f'total  published {N_IMAGES + N_JOINTS + N_POSES}' in out


def test_player_topics_remap_offset_rate_clock(recorded):
    with Reader(recorded['bag']) as reader:
        start = reader.start_time
        stamps = [stamp for c, stamp, _ in reader.messages() if c.topic == JOINTS]
        end = reader.end_time
    mid = N_JOINTS // 2
    offset = (stamps[mid] - start - 1000) / 1e9   # 1 us before the middle JointState
    want = recorded['bag_bytes'][JOINTS][mid:]
    env = dds_domain('bag: remap')
    replayed, original, images, clock = [], [], [], []
    deep = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    with RosHarness(int(env['ROS_DOMAIN_ID'])) as ros:
        node = ros.node('remap_probe')
        _raw_subscriber(node, '/replayed/joint_states', JointState, deep, replayed)
        _raw_subscriber(node, JOINTS, JointState, deep, original)
        _raw_subscriber(node, IMAGE, Image, deep, images)
        node.create_subscription(Clock, '/clock', clock.append, 10)
        player = _player(env, recorded['bag'], '--topics', JOINTS, '--remap',
                         'trunk/joint_states:=/replayed/joint_states', '--start-offset',
                         f'{offset:.9f}', '--rate', '2.0', '--clock', '200')
        try:
            assert ros.spin_until(lambda: len(replayed) >= len(want) and player.poll()
                                  is not None, timeout=30.0), len(replayed)
            ros.spin_for(0.2)   # anything still in flight (there must be nothing else)
            out, _ = player.communicate(timeout=30.0)
            rc = player.returncode
        finally:
            if player.poll() is None:
                player.kill()
                player.communicate()
    assert rc == 0, out
    _assert_matched_and_acknowledged(out)
    assert replayed == want
    assert ([deserialize_message(b, JointState) for b in replayed]
            == recorded['msgs'][JOINTS][mid:])
    assert original == [] and images == []
    assert clock, 'no /clock'
    t = np.array([c.clock.sec * 1_000_000_000 + c.clock.nanosec for c in clock])
    assert np.all(np.diff(t) >= 0)
    assert t[0] >= start + int(offset * 1e9) - 1 and t[-1] <= end


def test_recorder_all_topics_with_exclude(recorded):
    got = {}
    with Reader(recorded['all_bag']) as reader:
        for connection, _, data in reader.messages():
            got.setdefault(connection.topic, []).append(bytes(data))
    assert got == recorded['bag_bytes']
    counts = _counts(recorded['all_out'])
    assert sorted(counts) == sorted(recorded['bag_bytes'])


def test_recorder_stops_at_duration_with_a_valid_bag(tmp_path):
    env = dds_domain('bag: duration')
    bag = str(tmp_path / 'empty')
    proc = subprocess.run([sys.executable, '-m', 'trunk_tools.recorder', '-o', bag,
                           '/nobody/publishes', '--duration', '0.5'], env=env,
                          capture_output=True, text=True, timeout=WAIT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    with Reader(bag) as reader:
        assert reader.message_count == 0
    # An existing bag is never overwritten.
    again = subprocess.run([sys.executable, '-m', 'trunk_tools.recorder', '-o', bag,
                            '/x', '--duration', '0.1'], env=env, capture_output=True,
                           text=True, timeout=WAIT)
    assert again.returncode == 2 and 'exists already' in again.stderr


def test_message_definitions_from_the_installed_msg_files():
    from trunk_tools.bagio import MessageDefinitions
    reference = MessageDefinitions().definition('sensor_msgs/msg/JointState')
    defs = MessageDefinitions()
    # Types the type store does not know are read from share/<package>/msg/*.msg.
    for name in ('sensor_msgs/msg/JointState', 'std_msgs/msg/Header',
                 'builtin_interfaces/msg/Time'):
        del defs.typestore.fielddefs[name]
    assert defs.definition('sensor_msgs/msg/JointState') == reference
    assert reference[1].startswith('RIHS01_')


def test_qos_survives_the_metadata_round_trip():
    from rclpy.qos import qos_profile_sensor_data
    from trunk_tools.bagio import qos_from_bag, qos_to_bag
    for profile in (qos_profile_sensor_data,
                    QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL,
                               deadline=Duration(seconds=2, nanoseconds=5))):
        back = qos_from_bag(qos_to_bag(profile))
        assert (back.reliability, back.durability, back.history, back.depth) == (
            profile.reliability, profile.durability, profile.history, profile.depth)
        assert back.deadline == profile.deadline
