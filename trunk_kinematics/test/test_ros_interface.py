"""Message adapters shared by the nodes: obstacles, joint states, poses, the intake."""

import threading
import time

from builtin_interfaces.msg import Time
import numpy as np
from numpy.testing import assert_allclose
from trunk_kinematics import matrix_from_quaternion, quaternion_from_matrix, rot_x, rot_z
from trunk_kinematics.ros_interface import (DropCounter, joint_state_vector, JointStateProblem,
                                            make_joint_state, pose_from_matrix,
                                            sphere_markers, spheres_from_markers)


def test_spheres_round_trip_and_replace():
    obstacles = [(np.array([0.1, -0.2, 0.5]), 0.05), (np.array([0.0, 0.3, 0.2]), 0.1)]
    msg = sphere_markers(obstacles, Time(sec=3), replace=True)
    spheres, refused = spheres_from_markers(msg)
    assert refused == 0 and len(spheres) == 2
    for (c, r), (c2, r2) in zip(obstacles, spheres):
        assert_allclose(c2, c)
        assert r2 == r
    # a DELETEALL in front of new spheres replaces the old ones
    msg.markers = sphere_markers(obstacles[:1], Time()).markers + \
        sphere_markers(obstacles[1:], Time(), replace=True).markers
    spheres, _ = spheres_from_markers(msg)
    assert len(spheres) == 1 and spheres[0][1] == 0.1
    # non-finite or non-positive spheres are refused
    bad = sphere_markers([(np.array([np.nan, 0, 0]), 0.1), (np.zeros(3), 0.0)], Time())
    spheres, refused = spheres_from_markers(bad)
    assert spheres == [] and refused == 2


def test_joint_state_vector_orders_by_name():
    names = ['phi1', 'kappa1', 'phi2', 'kappa2']
    msg = make_joint_state(['kappa2', 'phi1', 'phi2', 'kappa1'], Time(),
                           velocity=[4.0, 1.0, 3.0, 2.0])
    v, problem = joint_state_vector(msg, names, 'velocity')
    assert problem is None
    assert_allclose(v, [1.0, 2.0, 3.0, 4.0])
    msg.name[0] = 'kappa1'
    assert joint_state_vector(msg, names, 'velocity') == (None, JointStateProblem.WRONG_NAMES)


def test_pose_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(100):
        R = rot_z(rng.uniform(-3, 3)) @ rot_x(rng.uniform(-3, 3)) @ rot_z(rng.uniform(-3, 3))
        T = np.eye(4)
        T[:3, :3] = R
        o = pose_from_matrix(T).orientation
        assert_allclose(matrix_from_quaternion([o.x, o.y, o.z, o.w]), R, atol=1e-12)
        assert quaternion_from_matrix(R)[3] >= 0.0


def test_raw_header_stamp_and_the_bytes_without_it():
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import CameraInfo
    from trunk_kinematics.ros_interface import raw_without_stamp, stamp_of_raw_header

    def info(sec, nanosec, fx):
        msg = CameraInfo()
        msg.header.stamp = Time(sec=sec, nanosec=nanosec)
        msg.header.frame_id = 'cam0_optical'
        msg.width, msg.height = 256, 256
        msg.k = [fx, 0.0, 128.0, 0.0, fx, 128.0, 0.0, 0.0, 1.0]
        return serialize_message(msg)

    a, b, c = info(7, 123456789, 240.0), info(8, 5, 240.0), info(7, 123456789, 241.0)
    assert stamp_of_raw_header(a) == (7, 123456789) and stamp_of_raw_header(b) == (8, 5)
    assert raw_without_stamp(a) == raw_without_stamp(b)      # only the stamps differ
    assert raw_without_stamp(a) != raw_without_stamp(c)      # K differs


def test_joint_state_encoder_gives_what_rclpy_serializes():
    import pytest
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState
    from trunk_kinematics.ros_interface import JointStateEncoder, same_serialized

    rng = np.random.default_rng(3)
    for n in (2, 8, 13):
        names = [f'joint_{k}' * (k % 3 + 1) for k in range(n)]    # names of odd lengths
        for fields in (('position',), ('velocity',), ('position', 'velocity')):
            enc = JointStateEncoder(names, 'odd_frame', **dict.fromkeys(fields, True))
            for _ in range(20):
                stamp = Time(sec=int(rng.integers(0, 2**31 - 1)),
                             nanosec=int(rng.integers(0, 10**9)))
                values = {f: rng.normal(0.0, 10.0, n) for f in fields}
                values[fields[0]][0] = -0.0
                raw = enc.encode(stamp, **values)
                # arrays are taken by their bytes, other sequences packed: the same bytes
                # (a list, a strided view)
                assert enc.encode(stamp, **{f: v.tolist() for f, v in values.items()}) == raw
                assert enc.encode(stamp, **{f: np.repeat(v, 2)[::2]
                                            for f, v in values.items()}) == raw
                sample = make_joint_state(names, stamp, 'odd_frame', **values)
                assert same_serialized(raw, sample)
                assert len(raw) == len(serialize_message(sample))
                msg = deserialize_message(raw, JointState)
                assert msg.name == names and msg.header.stamp == stamp
                for f in fields:
                    assert_allclose(getattr(msg, f), values[f], rtol=0, atol=0)
            # only the fields it was made for
            with pytest.raises(ValueError):
                enc.encode(stamp, **{f: np.zeros(n) for f in ('position', 'velocity')
                                     if f not in fields})
    with pytest.raises(ValueError):
        JointStateEncoder(['a'])


def _same_answer(got, msg, names, field):
    values, problem = joint_state_vector(msg, names, field)
    stamp, got_values, got_problem = got
    assert stamp == msg.header.stamp and got_problem == problem
    assert (got_values is None and values is None) or \
        np.array_equal(got_values, values, equal_nan=True)


def test_joint_state_decoder_answers_as_rclpy_and_joint_state_vector():
    import pytest
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState
    from trunk_kinematics.ros_interface import JointStateDecoder, JointStateEncoder

    rng = np.random.default_rng(5)
    names = ['phi1', 'kappa1', 'phi2', 'kappa2', 'phi3', 'kappa3']
    decoders = {f: JointStateDecoder(names, f) for f in ('position', 'velocity')}
    read = 0
    for _ in range(600):
        msg = JointState()
        msg.header.stamp = Time(sec=int(rng.integers(0, 2**31 - 1)),
                                nanosec=int(rng.integers(0, 10**9)))
        msg.header.frame_id = 'f' * int(rng.integers(0, 12))    # shifts what follows
        kind = rng.random()
        msg.name = (list(names) if kind < 0.6 else list(rng.permutation(names))
                    if kind < 0.8 else names[:int(rng.integers(0, len(names)))])
        for f in ('position', 'velocity', 'effort'):
            n = len(names) if rng.random() < 0.7 else int(rng.integers(0, 9))
            values = rng.normal(size=n)
            if n and rng.random() < 0.1:
                values[int(rng.integers(n))] = rng.choice([np.nan, np.inf, -np.inf])
            setattr(msg, f, list(values))
        raw = serialize_message(msg)
        for f, decoder in decoders.items():
            _same_answer(decoder.decode(raw), msg, names, f)
            if msg.name == names and len(getattr(msg, f)) == len(names):
                # the common message is read from the bytes, not through rclpy
                assert decoder._parse(raw) is not None
                read += 1
    assert read > 300
    # what the nodes publish (JointStateEncoder), with bits flipped, cut or extended:
    # where rclpy reads a message, the decoder gives its answer
    encoder = JointStateEncoder(names, velocity=True)
    agreed = 0
    for _ in range(3000):
        data = bytearray(encoder.encode(Time(sec=3, nanosec=4), velocity=rng.normal(size=6)))
        kind = rng.random()
        if kind < 0.7:
            for _ in range(int(rng.integers(1, 9))):
                data[int(rng.integers(4, len(data)))] ^= 1 << int(rng.integers(8))
        elif kind < 0.85:
            data = data[:int(rng.integers(0, len(data) + 1))]
        else:
            data += bytes(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8))
        raw = bytes(data)
        try:
            msg = deserialize_message(raw, JointState)
        except Exception:  # noqa: B902 - rclpy raises several kinds
            continue
        _same_answer(decoders['velocity'].decode(raw), msg, names, 'velocity')
        agreed += 1
    assert agreed > 1000
    with pytest.raises(ValueError):
        JointStateDecoder(names, 'speed')


def test_direct_intake_takes_in_the_waiting_thread_not_the_executor():
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from trunk_kinematics.ros_interface import DirectIntake, RELIABLE_QOS
    from trunk_kinematics.testing import RosHarness

    with RosHarness() as ros:
        node = ros.node('intake_owner')
        intake = DirectIntake(node)
        got, raw = [], []
        intake.subscribe(JointState, 'intake_test', lambda m: got.append(
            (m.position[0], threading.current_thread().name)), RELIABLE_QOS)
        intake.subscribe(JointState, 'intake_test', raw.append, RELIABLE_QOS, raw=True)
        pub = ros.node('intake_probe').create_publisher(JointState, 'intake_test',
                                                        RELIABLE_QOS)
        assert ros.wait_for_subscribers(pub, 2, 10.0)
        for k in range(3):
            pub.publish(make_joint_state(['a'], Time(sec=1, nanosec=k), position=[float(k)]))
        # the executor spins and never hands the intake's messages over
        ros.spin_for(0.3)
        assert got == [] and raw == []

        def worker():
            deadline = time.monotonic() + 10.0
            while len(got) < 3 and time.monotonic() < deadline:
                intake.wait(0.5)

        thread = threading.Thread(target=worker, name='intake_worker')
        thread.start()
        thread.join(15.0)
        assert got == [(0.0, 'intake_worker'), (1.0, 'intake_worker'), (2.0, 'intake_worker')]
        assert [deserialize_message(r, JointState).position[0] for r in raw] == [0.0, 1.0, 2.0]
        # nothing to take: wait runs out its time; wake() ends a wait at once
        t0 = time.monotonic()
        assert intake.wait(0.2) == 0
        assert time.monotonic() - t0 >= 0.15
        waker = threading.Timer(0.1, intake.wake)
        waker.start()
        t0 = time.monotonic()
        assert intake.wait(30.0) == 0
        assert time.monotonic() - t0 < 20.0
        waker.join()

        # a subscription that does not wake: its message waits for the time to run out,
        # or for one that wakes, and is taken then
        quiet = []
        intake.subscribe(JointState, 'intake_quiet', quiet.append, RELIABLE_QOS, raw=True,
                         wakes=False)
        quiet_pub = ros.node('intake_quiet_probe').create_publisher(
            JointState, 'intake_quiet', RELIABLE_QOS)
        assert ros.wait_for_subscribers(quiet_pub, 1, 10.0)
        quiet_pub.publish(make_joint_state(['a'], Time(sec=2), position=[5.0]))
        t0 = time.monotonic()
        intake.wait(1.0)
        assert time.monotonic() - t0 >= 0.9       # not ended by the quiet message
        deadline = time.monotonic() + 20.0
        while not quiet and time.monotonic() < deadline:
            intake.wait(1.0)
        assert len(quiet) == 1
        # a message that wakes brings the quiet ones that came before it
        quiet_pub.publish(make_joint_state(['a'], Time(sec=3), position=[6.0]))
        pub.publish(make_joint_state(['a'], Time(sec=4), position=[7.0]))
        deadline = time.monotonic() + 20.0
        while (len(got) < 4 or len(quiet) < 2) and time.monotonic() < deadline:
            intake.wait(1.0)
        assert time.monotonic() < deadline
        assert got[-1][0] == 7.0 and len(quiet) == 2

        # one that does not wake, with a poll period: taken at most once a period (a
        # period on one that wakes, or below 0, is refused)
        import pytest
        for wakes, period in ((True, 0.5), (False, -1.0)):
            with pytest.raises(ValueError, match='poll period'):
                intake.subscribe(JointState, 'intake_polled', print, RELIABLE_QOS,
                                 wakes=wakes, poll_period=period)
        polled = []
        intake.subscribe(JointState, 'intake_polled', polled.append, RELIABLE_QOS, raw=True,
                         wakes=False, poll_period=0.5)
        polled_pub = ros.node('intake_polled_probe').create_publisher(
            JointState, 'intake_polled', RELIABLE_QOS)
        assert ros.wait_for_subscribers(polled_pub, 1, 10.0)
        deadline = time.monotonic() + 20.0
        while not polled and time.monotonic() < deadline:
            polled_pub.publish(make_joint_state(['a'], Time(sec=5), position=[8.0]))
            intake.wait(0.1)
        taken_at = time.monotonic()
        assert len(polled) >= 1
        first = len(polled)
        polled_pub.publish(make_joint_state(['a'], Time(sec=6), position=[9.0]))
        while time.monotonic() - taken_at < 0.3:
            intake.wait(0.02)                       # each ends in a take
        if time.monotonic() - taken_at < 0.45:     # still within the period
            assert len(polled) == first
        deadline = time.monotonic() + 20.0
        while len(polled) == first and time.monotonic() < deadline:
            intake.wait(0.1)
        assert time.monotonic() - taken_at >= 0.5
        assert deserialize_message(polled[-1], JointState).position[0] == 9.0


def test_drop_counter_counts_per_reason_and_names_errors_alike():
    warned = []

    class _Logger:
        def warning(self, text):
            warned.append(text)

    class _Node:
        def get_logger(self):
            return _Logger()

    drops = DropCounter(_Node(), 'images', throttle_s=3600.0)
    drops.drop('wrong size')
    drops.drop('wrong size', 2)
    try:
        float('x')
    except ValueError as err:
        drops.drop_error(err)
    assert drops.counts == {'wrong size': 3,
                            "error ValueError: could not convert string to float: 'x'": 1}
    assert drops.total == 4
    values = {kv.key: kv.value for kv in drops.key_values()}
    assert values['images dropped'] == '4'
    assert values['images dropped (wrong size)'] == '3'
    # warned once within the throttle, with the first reason and the count so far
    assert warned == ['dropped images: wrong size (1 dropped so far)']
