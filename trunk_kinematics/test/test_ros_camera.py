"""ros_camera: Image and CameraInfo messages <-> arrays and CameraModel; bad ones refused."""

from builtin_interfaces.msg import Time
import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from sensor_msgs.msg import Image
from trunk_kinematics import RobotConfig
from trunk_kinematics.ros_camera import (camera_from_info, camera_info_msg, image_msg,
                                         image_to_mono)


@pytest.fixture(scope='module')
def camera():
    return RobotConfig.from_yaml().cameras[1].replace(distortion=[0.01, -0.002, 0, 0, 0])


def test_image_round_trip():
    img = np.random.default_rng(0).integers(0, 256, (48, 64), dtype=np.uint8)
    msg = image_msg(img, Time(sec=3, nanosec=7), 'cam1_optical')
    assert (msg.height, msg.width, msg.step, msg.encoding) == (48, 64, 64, 'mono8')
    assert msg.header.frame_id == 'cam1_optical' and msg.header.stamp.nanosec == 7
    back, reason = image_to_mono(msg)
    assert reason is None
    assert_array_equal(back, img)
    bad = Image(height=48, width=64, step=64, encoding='mono8', data=bytes(100))
    assert image_to_mono(bad) == (None, 'size != step * height')
    assert image_to_mono(Image())[0] is None
    rgb = Image(height=2, width=2, step=6, encoding='rgb8', data=bytes(range(12)))
    assert image_to_mono(rgb)[0].shape == (2, 2)
    assert image_to_mono(Image(height=1, width=1, step=1, encoding='yuv', data=b'1'))[0] \
        is None


def test_image_encoder_and_restamped_info_give_what_rclpy_serializes(camera):
    from rclpy.serialization import deserialize_message, serialize_message
    from trunk_kinematics.ros_camera import ImageEncoder
    from trunk_kinematics.ros_interface import restamped, same_serialized

    rng = np.random.default_rng(4)
    for shape in ((48, 64), (17, 31), (256, 256)):
        enc = ImageEncoder(*shape, 'cam1_optical')
        for _ in range(5):
            img = rng.integers(0, 256, shape, dtype=np.uint8)
            stamp = Time(sec=int(rng.integers(0, 2**31 - 1)), nanosec=int(rng.integers(0, 10**9)))
            raw = enc.encode(img, stamp)
            assert same_serialized(raw, image_msg(img, stamp, 'cam1_optical'))
            back, reason = image_to_mono(deserialize_message(raw, Image))
            assert reason is None
            assert_array_equal(back, img)
        # a view (not contiguous) is encoded as its pixels
        wide = rng.integers(0, 256, (shape[0], 2 * shape[1]), dtype=np.uint8)
        assert same_serialized(enc.encode(wide[:, ::2], stamp),
                               image_msg(wide[:, ::2], stamp, 'cam1_optical'))
        with pytest.raises(ValueError):
            enc.encode(np.zeros((shape[0] + 1, shape[1]), np.uint8), stamp)
        with pytest.raises(ValueError):
            enc.encode(np.zeros(shape, np.float32), stamp)
    # camera_info serialized once, restamped per frame
    raw = serialize_message(camera_info_msg(camera, Time(sec=1)))
    stamp = Time(sec=1797000000, nanosec=5)
    assert same_serialized(restamped(raw, stamp), camera_info_msg(camera, stamp))
    # a changed field shows
    other = camera_info_msg(camera, stamp)
    other.k[0] += 1.0
    assert not same_serialized(restamped(raw, stamp), other)


def test_mono_from_raw_reads_what_image_to_mono_reads_and_survives_bad_bytes():
    from rclpy.serialization import serialize_message
    from trunk_kinematics.ros_camera import mono_from_raw

    rng = np.random.default_rng(5)
    cases = [image_msg(rng.integers(0, 256, (48, 64), dtype=np.uint8),
                       Time(sec=3, nanosec=7), 'cam1_optical'),
             Image(height=4, width=4, step=12, encoding='rgb8', data=bytes(range(48))),
             Image(height=3, width=5, step=16, encoding='bgr8', data=bytes(range(48))),
             Image(height=2, width=3, step=4, encoding='mono8', data=bytes(range(8))),
             Image(height=48, width=64, step=64, encoding='mono8', data=bytes(100)),
             Image(), Image(height=1, width=1, step=1, encoding='yuv', data=b'1')]
    for k, msg in enumerate(cases):
        msg.header.frame_id = 'f' * k            # frame ids of every length modulo 4
        msg.header.stamp = Time(sec=100 + k, nanosec=k)
        img, stamp, problem = mono_from_raw(serialize_message(msg))
        want, want_problem = image_to_mono(msg)
        assert problem == want_problem and stamp == (100 + k, k)
        if want is not None:
            assert_array_equal(img, want)
    img, _, _ = mono_from_raw(serialize_message(cases[0]))
    assert not img.flags.writeable and img.flags.c_contiguous     # a view of the bytes
    # bytes that are not an Image: every truncation, and random corruption
    raw = serialize_message(cases[1])
    for n in range(len(raw)):
        img, _, problem = mono_from_raw(raw[:n])
        assert img is None and problem is not None
    for _ in range(300):
        bad = bytearray(raw)
        for i in rng.integers(0, len(raw), 3):
            bad[i] = int(rng.integers(0, 256))
        img, _, problem = mono_from_raw(bytes(bad))
        assert (img is None) == (problem is not None)


def test_mono_decoder_reads_a_stream_as_mono_from_raw_does():
    # the decoder keeps the last Image's layout: a stream of one camera, then Images
    # of another layout, cut or corrupted, read as mono_from_raw reads each of them
    from rclpy.serialization import serialize_message
    from trunk_kinematics.ros_camera import mono_from_raw, MonoDecoder

    rng = np.random.default_rng(11)

    def stream(shape, frame_id, n):
        return [serialize_message(image_msg(rng.integers(0, 256, shape, dtype=np.uint8),
                                            Time(sec=10 + k, nanosec=7 * k), frame_id))
                for k in range(n)]

    raws = stream((48, 64), 'cam0_optical', 4) + stream((48, 64), 'cam1_optical', 2) + \
        stream((40, 64), 'cam1_optical', 2) + stream((48, 64), 'cam0_optical', 2)
    rgb = Image(height=4, width=4, step=12, encoding='rgb8', data=bytes(range(48)))
    raws += [serialize_message(rgb)] * 2
    good = raws[0]
    raws += [good[:len(good) - 1], good, good + b'\0\0\0\0', good]
    for _ in range(200):
        bad = bytearray(good)
        for i in rng.integers(0, 40, 2):          # the header and the stamp
            bad[i] = int(rng.integers(0, 256))
        raws += [bytes(bad), good]
    decoder = MonoDecoder()
    for raw in raws:
        img, stamp, problem = decoder.decode(raw)
        want, want_stamp, want_problem = mono_from_raw(raw)
        assert (stamp, problem) == (want_stamp, want_problem)
        assert (img is None) == (want is None)
        if want is not None:
            assert_array_equal(img, want)
            assert img.shape == want.shape


def test_camera_info_round_trip(camera):
    info = camera_info_msg(camera, Time(sec=1))
    assert info.header.frame_id == camera.frame_id == 'cam1_optical'
    assert info.distortion_model == 'plumb_bob'
    assert_allclose(np.reshape(info.p, (3, 4))[:, :3], camera.K)
    back, reason = camera_from_info(info, camera)
    assert reason is None
    assert_allclose(back.K, camera.K)
    assert_allclose(back.distortion, camera.distortion)
    assert_allclose(back.R0, camera.R0)
    assert_allclose(back.x0, camera.x0)
    assert back.name == camera.name
    # K and D come from the message, the pose from the base
    info.k[0] = info.k[4] = 300.0
    info.d = []
    other, reason = camera_from_info(info, camera)
    assert reason is None and other.K[0, 0] == 300.0
    assert_array_equal(other.distortion, np.zeros(5))
    info.distortion_model = 'rational_polynomial'
    info.d = [0.0] * 8
    assert camera_from_info(info, camera)[0] is not None


def _broken(camera, **change):
    info = camera_info_msg(camera, Time())
    for name, value in change.items():
        if name.startswith('k'):
            k = list(info.k)
            k[int(name[1:])] = value
            info.k = k
        else:
            setattr(info, name, value)
    return info


@pytest.mark.parametrize('change, words', [
    ({'k0': 1e10}, 'fx'), ({'k2': 1e6}, 'principal point'), ({'k1': 1e300}, 'skew'),
    ({'k0': 1e300}, 'fx'), ({'k4': np.nan}, 'finite'), ({'k0': np.inf}, 'finite'),
    ({'k3': 0.5}, 'upper triangular'), ({'k8': 2.0}, 'upper triangular'),
    ({'d': [0.01, 0.0, 0.0]}, '5 coefficients'), ({'d': [np.nan] * 5}, 'finite'),
    ({'distortion_model': 'equidistant'}, "'equidistant' is not supported"),
    ({'distortion_model': 'rational_polynomial', 'd': [0.1] + [0.0] * 7}, 'zero'),
    ({'width': 640}, 'size'), ({'height': 0}, 'size'),
])
def test_bad_camera_info_is_refused(camera, change, words):
    info = _broken(camera, **change)
    model, reason = camera_from_info(info, camera)
    assert model is None
    assert words in reason, reason


def test_size_is_checked_against_the_images(camera):
    info = camera_info_msg(camera.scaled(2.0), Time())
    assert camera_from_info(info, camera)[0] is None
    model, reason = camera_from_info(info, camera, image_size=(512, 512))
    assert reason is None and (model.width, model.height) == (512, 512)
