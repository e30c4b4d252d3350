"""
The run's video and 3-D animation, from small synthetic bags (no DDS).

Each bag is written with rosbags' writer (MCAP, as the recorder writes) and holds
debug images, ground truth, goals and an obstacle as the main job records them.
"""

import os

import cv2
from geometry_msgs.msg import PoseStamped
import numpy as np
from PIL import Image as PilImage
import pytest
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from sensor_msgs.msg import Image, JointState
from trunk_kinematics import RobotConfig
from trunk_system.report import load_run, write_report
from trunk_system.video import (animation_times, save_still, STRIP_HEIGHT,
                                tip_error_series, write_animation, write_video)
from trunk_tools.bagio import MessageDefinitions
from visualization_msgs.msg import Marker, MarkerArray

W, H = 256, 256


@pytest.fixture(scope='module')
def cfg():
    return RobotConfig.from_yaml()


def _stamp(msg, t):
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(t), int(round((t % 1) * 1e9))


def _debug_image(i, t):
    """Return a mono8 Image and its array: a bright square that moves with i."""
    img = np.full((H, W), 40, np.uint8)
    x = 10 + (37 * i) % (W - 50)
    img[100:140, x:x + 40] = 230
    msg = Image(height=H, width=W, encoding='mono8', is_bigendian=0, step=W,
                data=img.tobytes())
    _stamp(msg, t)
    return msg, img


def _q(model, t):
    n = model.n_sections
    q = np.zeros(2 * n)
    q[0::2] = 0.3 * t
    q[1::2] = 0.4 * np.sin(t + np.arange(n)) / model.section_lengths
    return q


def _write_bag(path, cfg, image_times=(), truth_times=(), goal_times=(0.0,)):
    """Write a bag; return the debug images (grey arrays) in order."""
    model = cfg.model()
    defs = MessageDefinitions()
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}

    def write(topic, msg, t):
        type_name = type(msg).__module__.split('.')[0] + '/msg/' + type(msg).__name__
        if topic not in conns:
            msgdef, rihs01 = defs.definition(type_name)
            conns[topic] = writer.add_connection(topic, type_name, msgdef=msgdef,
                                                 rihs01=rihs01)
        writer.write(conns[topic], int(t * 1e9) + 1_000_000_000, serialize_message(msg))

    images = []
    events = []
    for i, t in enumerate(image_times):
        msg, img = _debug_image(i, t)
        images.append(img)
        events.append((t, '/vision/debug_image', msg))
    for t in truth_times:
        js = JointState(name=model.joint_names(), position=_q(model, t).tolist())
        _stamp(js, t)
        events.append((t, '/trunk/joint_states_true', js))
    for k, t in enumerate(goal_times):
        goal = PoseStamped()
        _stamp(goal, t)
        p = model.tip_frame(_q(model, 1.0 + k))[:3, 3]
        goal.pose.position.x, goal.pose.position.y, goal.pose.position.z = map(float, p)
        goal.pose.orientation.w = 1.0
        events.append((t, '/trunk/goal_pose', goal))
    sphere = Marker(type=Marker.SPHERE, action=Marker.ADD)
    sphere.pose.position.x, sphere.pose.position.z = 0.2, 0.4
    sphere.pose.orientation.w = 1.0
    sphere.scale.x = sphere.scale.y = sphere.scale.z = 0.08
    events.append((0.0, '/trunk/obstacles', MarkerArray(markers=[sphere])))
    for t, topic, msg in sorted(events, key=lambda e: e[0]):
        write(topic, msg, t)
    writer.close()
    return images


def _decode(path):
    cap = cv2.VideoCapture(path)
    assert cap.isOpened(), path
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


def test_video_subsamples_to_fps_with_the_error_strip(tmp_path, cfg):
    # 100 Hz of debug images for 2 s, 25 fps of video: one frame per 4 images.
    times = np.arange(200) * 0.01
    bag = str(tmp_path / 'bag')
    images = _write_bag(bag, cfg, times, truth_times=np.arange(400) * 0.005)
    run = load_run(bag, cfg.model().joint_names())
    out = str(tmp_path / 'run.mp4')
    result = write_video(bag, run, cfg.model(), out, fps=25.0)
    assert result.path == out and os.path.getsize(out) > 0
    assert result.debug_images == 200
    assert (result.frames, result.width, result.height) == (50, 512, 512 + STRIP_HEIGHT)
    frames = _decode(out)
    assert len(frames) == 50
    assert frames[0].shape == (512 + STRIP_HEIGHT, 512, 3)
    # Frame k shows debug image 4 k, scaled 2x; lossy, so compared on average.
    for k in (0, 17, 49):
        want = cv2.resize(images[4 * k], (512, 512), interpolation=cv2.INTER_NEAREST)
        tile = frames[k][:512, :, 1].astype(float)
        assert np.abs(tile - want).mean() < 6.0, k
        other = cv2.resize(images[4 * k + 2], (512, 512), interpolation=cv2.INTER_NEAREST)
        assert np.abs(tile - other).mean() > 3 * np.abs(tile - want).mean(), k
    # The strip's curve (blue-ish on white) grows with time.

    def curve_pixels(frame):
        strip = frame[512:].astype(int)
        return int(np.sum((strip[..., 0] - strip[..., 2]) > 80))
    assert curve_pixels(frames[0]) < curve_pixels(frames[25]) < curve_pixels(frames[49])
    # The README's still: the middle frame, scaled to 384 wide.
    png = str(tmp_path / 'still.png')
    assert save_still(out, png, 0.5, 384) == (384, 489)
    assert cv2.imread(png).shape == (489, 384, 3)


def test_video_repeats_frames_where_debug_images_are_sparse(tmp_path, cfg):
    # 10 Hz for 1 s at 25 fps: intervals floor(2.5 i) = 0, 2, 5, ..., 22: 23 frames.
    times = np.arange(10) * 0.1
    bag = str(tmp_path / 'bag')
    images = _write_bag(bag, cfg, times, truth_times=np.arange(100) * 0.01)
    run = load_run(bag, cfg.model().joint_names())
    result = write_video(bag, run, cfg.model(), str(tmp_path / 'v.mp4'), fps=25.0)
    assert result.frames == 23
    frames = _decode(result.path)
    assert len(frames) == 23

    def nearest(frame):
        tile = frame[:512, :, 1].astype(float)
        return int(np.argmin([np.abs(tile - cv2.resize(img, (512, 512),
                                                       interpolation=cv2.INTER_NEAREST)).mean()
                              for img in images]))
    shown = [nearest(f) for f in frames]
    # Image i opens interval floor(2.5 i); the intervals after it, until the next
    # image's, show it again: 0 0 1 1 1 2 2 3 3 3 ...
    bins = [int(np.floor(2.5 * i + 1e-9)) for i in range(10)]
    assert shown == [max(i for i in range(10) if bins[i] <= k) for k in range(23)]
    assert shown[:10] == [0, 0, 1, 1, 1, 2, 2, 3, 3, 3]


def test_no_debug_images_no_video_and_the_report_says_so(tmp_path, cfg):
    bag = str(tmp_path / 'bag')
    _write_bag(bag, cfg, (), truth_times=np.arange(50) * 0.02)
    summary = write_report(bag, str(tmp_path))
    assert summary['video'] is None
    assert 'no /vision/debug_image' in summary['video_note']
    assert not os.path.exists(tmp_path / 'run_video.mp4')
    assert summary['animation'] == 'backbone_3d.gif'
    assert PilImage.open(tmp_path / 'backbone_3d.gif').n_frames == summary['animation_frames']


def test_animation_frames_and_goals(tmp_path, cfg):
    bag = str(tmp_path / 'bag')
    _write_bag(bag, cfg, (), truth_times=np.arange(200) * 0.01, goal_times=(0.0, 1.0))
    run = load_run(bag, cfg.model().joint_names())
    assert len(run.goals) == 2
    # 1.99 s at 10 frames per second: frames at 0, 0.1, ..., 1.9 s.
    idx, dt = animation_times(run.t_true, 10.0, 120)
    assert dt == pytest.approx(0.1) and len(idx) == 20
    np.testing.assert_allclose(run.t_true[idx], np.arange(20) * 0.1, atol=1e-9)
    path = str(tmp_path / 'a.gif')
    assert write_animation(run, cfg, path, fps=10.0, max_frames=120) == 20
    gif = PilImage.open(path)
    assert gif.n_frames == 20
    assert gif.info['duration'] == pytest.approx(100, abs=10)
    # A long run is capped at max_frames.
    assert write_animation(run, cfg, str(tmp_path / 'b.gif'), fps=10.0, max_frames=8) == 8
    assert PilImage.open(tmp_path / 'b.gif').n_frames == 8
    assert save_still(path, str(tmp_path / 'a.png')) == gif.size


def test_tip_error_series_is_the_distance_to_the_goal_in_force(tmp_path, cfg):
    bag = str(tmp_path / 'bag')
    model = cfg.model()
    _write_bag(bag, cfg, (), truth_times=np.arange(30) * 0.1, goal_times=(0.0, 1.0))
    run = load_run(bag, model.joint_names())
    t, err = tip_error_series(run, model)
    assert len(t) == 30
    for i in (0, 12, 29):
        goal = model.tip_frame(_q(model, 1.0 + (1 if t[i] >= 1.0 else 0)))[:3, 3]
        tip = model.tip_frame(_q(model, t[i]))[:3, 3]
        assert err[i] == pytest.approx(np.linalg.norm(tip - goal) * 1e3, rel=1e-9)
    # At t = 1.0 the tip is at the first goal; the second goal applies from then on.
    assert err[10] > 1.0
