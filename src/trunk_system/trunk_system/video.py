"""
A run's video and its animated 3-D view, from the run's bag.

- ``write_video``: an MP4 (OpenCV VideoWriter, fourcc 'mp4v') of the estimator's
  ``vision/debug_image`` (one image that tiles every camera, with the detected
  corners and the fitted model drawn), each frame with a strip underneath: the true
  tip position error against the goal (log axis) up to that frame's time. The video
  runs at ``fps`` frames per second of the run's (sim) time: frame k shows the first
  debug image stamped in [t0 + k / fps, t0 + (k + 1) / fps); where no debug image
  falls in that interval, the previous frame is shown again, so that the video's time
  is the run's time. A 955 Hz stream of debug images is subsampled to ``fps``.
- ``write_animation``: a GIF (matplotlib's PillowWriter) of the true backbone
  (``TrunkModel.backbone`` of ``trunk/joint_states_true``), subsampled in time, with
  the goal in force at each frame, the earlier goals and the obstacles.

Both take a ``RunData`` (``trunk_system.report.load_run``) for the ground truth and
the goals.
"""

from dataclasses import dataclass
import math
from typing import Iterator, Optional, Tuple

import numpy as np
from trunk_controller.controller import task_error

DEBUG_IMAGE_TOPIC = '/vision/debug_image'
VIDEO_FOURCC = 'mp4v'
"""MPEG-4 Part 2: the pip OpenCV's FFmpeg has no H.264 encoder ('avc1' does not open)."""
MIN_VIDEO_WIDTH = 512
STRIP_HEIGHT = 140


@dataclass
class VideoResult:
    """What ``write_video`` wrote."""

    path: Optional[str]
    """The MP4, or None when nothing was written (``reason`` says why)."""
    frames: int
    width: int
    height: int
    fps: float
    debug_images: int
    """Debug images read from the bag (decodable ones)."""
    reason: str = ''


def tip_error_series(run, model) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the true tip position error against the goal in force over time.

    Returns
    -------
    t : np.ndarray, (T,)
        The ground truth's stamps (s).
    err_mm : np.ndarray, (T,)
        ||p_tip(q_true) - p_d|| (mm), NaN before any goal.

    """
    from .report import goal_at
    if len(run.t_true) == 0 or not run.goals:
        return np.zeros(0), np.zeros(0)
    p = np.array([model.task_pose(q) for q in run.q_true])
    e = task_error(p, goal_at(run.goals, run.t_true))
    return run.t_true.copy(), np.linalg.norm(e[:, :3], axis=1) * 1e3


def image_to_bgr(msg) -> Optional[np.ndarray]:
    """Return a sensor_msgs/Image as an (H, W, 3) uint8 BGR array; None if unsupported."""
    import cv2
    channels = {'mono8': 1, '8UC1': 1, 'bgr8': 3, 'rgb8': 3, '8UC3': 3}.get(msg.encoding)
    h, w = int(msg.height), int(msg.width)
    if channels is None or h <= 0 or w <= 0 or msg.step < w * channels \
            or len(msg.data) < msg.step * h:
        return None
    rows = np.frombuffer(bytes(msg.data), np.uint8)[:msg.step * h].reshape(h, msg.step)
    img = rows[:, :w * channels].reshape(h, w, channels)
    if channels == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if msg.encoding == 'rgb8':
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    return np.ascontiguousarray(img)


def debug_images(bag_path: str, topic: str = DEBUG_IMAGE_TOPIC
                 ) -> Iterator[Tuple[float, np.ndarray]]:
    """Yield (stamp (s), BGR image) of every decodable debug image, in bag order."""
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from sensor_msgs.msg import Image
    from trunk_kinematics.ros_interface import stamp_to_seconds

    with Reader(bag_path) as reader:
        wanted = [c for c in reader.connections
                  if ('/' + c.topic.lstrip('/')) == topic]
        if not wanted:
            return
        for _, _, raw in reader.messages(connections=wanted):
            msg = deserialize_message(bytes(raw), Image)
            img = image_to_bgr(msg)
            if img is not None:
                yield stamp_to_seconds(msg.header.stamp), img


def count_debug_images(bag_path: str, topic: str = DEBUG_IMAGE_TOPIC) -> int:
    """Return how many messages the bag holds on the debug image topic."""
    from rosbags.rosbag2 import Reader
    with Reader(bag_path) as reader:
        return sum(c.msgcount for c in reader.connections
                   if ('/' + c.topic.lstrip('/')) == topic)


class ErrorStrip:
    """Draws the tip-error plot under a video frame: log axis, the curve up to a time."""

    def __init__(self, t: np.ndarray, err_mm: np.ndarray, t0: float, t1: float,
                 width: int, height: int = STRIP_HEIGHT) -> None:
        """Keep the series (t (T,), err_mm (T,)) and fix the axes over [t0, t1]."""
        ok = np.isfinite(err_mm)
        self.t, self.e = t[ok], np.maximum(err_mm[ok], 1e-3)
        self.t0, self.t1 = t0, max(t1, t0 + 1e-9)
        self.width, self.height = width, height
        if len(self.e):
            self.lo = math.floor(math.log10(self.e.min()))
            self.hi = max(math.ceil(math.log10(self.e.max())), self.lo + 1)
        else:
            self.lo, self.hi = -1, 3
        self.left, self.right, self.top, self.bottom = 56, 10, 22, 22

    def _xy(self, t: np.ndarray, e: np.ndarray) -> np.ndarray:
        w = self.width - self.left - self.right
        h = self.height - self.top - self.bottom
        x = self.left + (t - self.t0) / (self.t1 - self.t0) * w
        y = self.top + (self.hi - np.log10(e)) / (self.hi - self.lo) * h
        return np.stack([x, y], axis=1)

    def draw(self, t_now: float) -> np.ndarray:
        """Return the strip (height, width, 3) BGR, the curve drawn up to ``t_now``."""
        import cv2
        strip = np.full((self.height, self.width, 3), 255, np.uint8)
        font = cv2.FONT_HERSHEY_SIMPLEX
        x0, x1 = self.left, self.width - self.right
        for d in range(self.lo, self.hi + 1):
            y = int(round(self._xy(np.array([self.t0]), np.array([10.0 ** d]))[0, 1]))
            cv2.line(strip, (x0, y), (x1, y), (220, 220, 220), 1)
            cv2.putText(strip, f'{10.0 ** d:g}', (4, y + 4), font, 0.35, (90, 90, 90), 1,
                        cv2.LINE_AA)
        cv2.rectangle(strip, (x0, self.top), (x1, self.height - self.bottom), (0, 0, 0), 1)
        n = int(np.searchsorted(self.t, t_now, side='right'))
        if n >= 2:
            pts = np.rint(self._xy(self.t[:n], self.e[:n])).astype(np.int32)
            cv2.polylines(strip, [pts.reshape(-1, 1, 2)], False, (200, 80, 0), 2, cv2.LINE_AA)
        now = f'{self.e[n - 1]:.3g} mm' if n >= 1 else '-'
        cv2.putText(strip, f'true tip error (mm, log): {now}', (x0, 15), font, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(strip, f't = {t_now - self.t0:.2f} s', (x0, self.height - 6), font, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        return strip


def _even(n: int) -> int:
    return n + (n % 2)


def write_video(bag_path: str, run, model, out_path: str, fps: float = 30.0,
                topic: str = DEBUG_IMAGE_TOPIC) -> VideoResult:
    """
    Write the run's MP4: the debug images with the tip-error strip underneath.

    Parameters
    ----------
    bag_path : str
        The run's rosbag2 folder.
    run : trunk_system.report.RunData
        The run's ground truth and goals (for the strip).
    model : trunk_kinematics.TrunkModel
        The robot (tip pose of the true q).
    out_path : str
        The MP4 to write.
    fps : float
        Video frames per second of the run's time (> 0).
    topic : str
        The debug image topic.

    Returns
    -------
    VideoResult
        ``path`` None (and ``reason``) when the bag has no debug images.

    """
    import cv2
    if not fps > 0:
        raise ValueError(f'fps must be > 0, got {fps}')
    if count_debug_images(bag_path, topic) == 0:
        return VideoResult(None, 0, 0, 0, fps, 0, f'the bag has no {topic}: no video')
    t_err, err_mm = tip_error_series(run, model)
    # The strip's time axis: the whole run (the ground truth), else the images' stamps.
    span = (float(t_err[0]), float(t_err[-1])) if len(t_err) else None
    t0 = None
    writer = None
    size = None
    frames = images = 0
    last_bin = None
    last_frame = None
    strip = None
    try:
        for stamp, img in debug_images(bag_path, topic):
            images += 1
            if t0 is None:
                t0 = stamp   # the video's time origin: the first debug image
            k = int(math.floor((stamp - t0) * fps + 1e-6))
            if last_bin is not None and k <= last_bin:
                continue   # this interval of the video has its frame already
            if writer is None:
                h, w = img.shape[:2]
                scale = max(1, math.ceil(MIN_VIDEO_WIDTH / w))
                size = (_even(w * scale), _even(h * scale))
                lo, hi = span or (t0, t0 + 1.0)
                strip = ErrorStrip(t_err, err_mm, lo, hi, size[0])
                shape = (size[0], size[1] + STRIP_HEIGHT)
                writer = cv2.VideoWriter(out_path, cv2.VideoWriter_fourcc(*VIDEO_FOURCC),
                                         float(fps), shape)
                if not writer.isOpened():
                    raise RuntimeError(f'OpenCV cannot write {out_path} with fourcc '
                                       f'{VIDEO_FOURCC!r}')
            if last_frame is not None:
                # Intervals without a debug image repeat the frame before them.
                for _ in range(k - last_bin - 1):
                    writer.write(last_frame)
                    frames += 1
            # A size change (cameras added mid-run) is fitted into the first size.
            tile = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST)
            last_frame = np.vstack([tile, strip.draw(stamp)])
            writer.write(last_frame)
            frames += 1
            last_bin = k
    finally:
        if writer is not None:
            writer.release()
    if writer is None:
        return VideoResult(None, 0, 0, 0, fps, 0,
                           f'no decodable image on {topic} (mono8, bgr8, rgb8): no video')
    return VideoResult(out_path, frames, size[0], size[1] + STRIP_HEIGHT, fps, images)


def animation_times(t: np.ndarray, fps: float, max_frames: int) -> Tuple[np.ndarray, float]:
    """
    Choose the animation's frames among sorted stamps ``t`` (T,).

    Frame k shows the last sample at or before t[0] + k dt, dt = max(1 / fps,
    duration / (max_frames - 1)), for k = 0 .. floor(duration / dt). Returns the
    indices into ``t`` (K,) and dt (s).
    """
    if not fps > 0 or max_frames < 1:
        raise ValueError(f'fps must be > 0 and max_frames >= 1, got {fps}, {max_frames}')
    if len(t) == 0:
        return np.zeros(0, int), 1.0 / fps
    duration = float(t[-1] - t[0])
    dt = max(1.0 / fps, duration / max(max_frames - 1, 1))
    n = int(math.floor(duration / dt + 1e-9)) + 1
    wanted = t[0] + dt * np.arange(n)
    idx = np.clip(np.searchsorted(t, wanted + 1e-9, side='right') - 1, 0, len(t) - 1)
    return idx, dt


def write_animation(run, cfg, out_path: str, fps: float = 10.0, max_frames: int = 120,
                    points_per_section: int = 20) -> int:
    """
    Write the animated 3-D view of the true backbone, the goals and the obstacles (GIF).

    Parameters
    ----------
    run : trunk_system.report.RunData
        The run (ground truth, goals over time, obstacles).
    cfg : trunk_kinematics.RobotConfig
        The robot and the camera (drawn too).
    out_path : str
        The GIF to write.
    fps : float
        Frames per second of the run's time, at most (fewer for a long run).
    max_frames : int
        Upper bound of the frame count.
    points_per_section : int
        Backbone samples per section.

    Returns
    -------
    int
        The number of frames written (0 when the bag has no ground truth).

    """
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib.animation import FuncAnimation, PillowWriter
    import matplotlib.pyplot as plt

    model = cfg.model()
    picks, dt = animation_times(run.t_true, fps, max_frames)
    if len(picks) == 0:
        return 0
    t0 = run.t_true[0]
    shapes = np.array([model.backbone(run.q_true[k], points_per_section) for k in picks])
    goal_times = np.array([g[0] for g in run.goals])
    goals = np.array([g[1][:3] for g in run.goals]).reshape(-1, 3)
    cam = -cfg.R0.T @ cfg.x0
    span = [shapes.reshape(-1, 3), goals, cam[None]]
    for centre, radius in run.obstacles:
        span.append(np.array([centre - radius, centre + radius]))
    span = np.vstack(span)
    mid, half = (span.max(0) + span.min(0)) / 2, (span.max(0) - span.min(0)).max() / 2

    fig = plt.figure(figsize=(4.8, 4.8), dpi=80)
    ax = fig.add_subplot(projection='3d')
    u, v = np.mgrid[0:2 * np.pi:16j, 0:np.pi:8j]
    for centre, radius in run.obstacles:
        ax.plot_surface(centre[0] + radius * np.cos(u) * np.sin(v),
                        centre[1] + radius * np.sin(u) * np.sin(v),
                        centre[2] + radius * np.cos(v), color='r', alpha=0.3)
    ax.scatter(*cam, c='b', marker='^', s=50, label='camera')
    ax.quiver(*cam, *(cfg.R0.T @ np.array([0.0, 0.0, 0.25])), color='b')
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.set_zlabel('z (m)')
    body, = ax.plot([], [], [], lw=3, color='tab:green', label='backbone (true)')
    tip, = ax.plot([], [], [], 'o', color='tab:green', ms=4)
    old_goals, = ax.plot([], [], [], 'x', color='0.5', ms=6, label='earlier goals')
    goal, = ax.plot([], [], [], '*', color='k', ms=12, label='goal')
    ax.legend(fontsize=7, loc='upper left')
    title = ax.set_title('')

    def frame(i: int):
        pts = shapes[i]
        t = run.t_true[picks[i]]
        body.set_data_3d(pts[:, 0], pts[:, 1], pts[:, 2])
        tip.set_data_3d(pts[-1:, 0], pts[-1:, 1], pts[-1:, 2])
        # The goal in force: the last one stamped at or before t (the first one before).
        g = max(int(np.searchsorted(goal_times, t, side='right')) - 1, 0) if len(goals) \
            else -1
        if g >= 0:
            goal.set_data_3d(goals[g:g + 1, 0], goals[g:g + 1, 1], goals[g:g + 1, 2])
            old_goals.set_data_3d(goals[:g, 0], goals[:g, 1], goals[:g, 2])
        title.set_text(f'ground truth in trunk_base, t = {t - t0:.2f} s')
        return body, tip, goal, old_goals, title

    anim = FuncAnimation(fig, frame, frames=len(picks), blit=False)
    # Played at 1 / dt frames per second: the animation's time is the run's time.
    anim.save(out_path, writer=PillowWriter(fps=1.0 / dt))
    plt.close(fig)
    return len(picks)


def save_still(movie: str, out_png: str, fraction: float = 0.5,
               max_width: int = 0) -> Tuple[int, int]:
    """
    Save one frame of an MP4 or GIF as a PNG (for the README); return its (width, height).

    The frame is the one at ``fraction`` (0..1) of the movie's frame count; with
    ``max_width`` > 0 it is scaled down to at most that width.
    """
    import cv2
    if movie.lower().endswith('.gif'):
        from PIL import Image as PilImage
        with PilImage.open(movie) as gif:
            gif.seek(min(int(fraction * gif.n_frames), gif.n_frames - 1))
            frame = cv2.cvtColor(np.array(gif.convert('RGB')), cv2.COLOR_RGB2BGR)
    else:
        cap = cv2.VideoCapture(movie)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.set(cv2.CAP_PROP_POS_FRAMES, min(int(fraction * count), max(count - 1, 0)))
        ok, frame = cap.read()
        cap.release()
        if not ok:
            raise RuntimeError(f'cannot read a frame of {movie}')
    h, w = frame.shape[:2]
    if 0 < max_width < w:
        frame = cv2.resize(frame, (max_width, int(round(h * max_width / w))),
                           interpolation=cv2.INTER_AREA)
    if not cv2.imwrite(out_png, frame, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise RuntimeError(f'cannot write {out_png}')
    return frame.shape[1], frame.shape[0]


def main(argv=None) -> int:
    """Command line: stills of a run's video and animation (for the README)."""
    import argparse
    import os
    parser = argparse.ArgumentParser(
        description='Save PNG stills of the run_video.mp4 and backbone_3d.gif of a run.')
    parser.add_argument('run', help='the run folder (holds run_video.mp4, backbone_3d.gif)')
    parser.add_argument('--out', default='doc', help='folder of the stills (default doc/)')
    parser.add_argument('--at', type=float, default=0.5,
                        help='where in the movie, as a fraction of it (default 0.5)')
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    for movie, still, width in (('run_video.mp4', 'run_video_still.png', 384),
                                ('backbone_3d.gif', 'backbone_3d_still.png', 0)):
        path = os.path.join(args.run, movie)
        if not os.path.exists(path):
            print(f'no {path}', flush=True)
            continue
        w, h = save_still(path, os.path.join(args.out, still), args.at, width)
        print(f'{os.path.join(args.out, still)}: {w} x {h} from {path}', flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
