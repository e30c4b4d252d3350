"""
Calibrate the cameras' poses from the robot itself, held at q_ref (issue 9, item 7).

Reads each camera's ``<camera>/image_raw`` from a rosbag2 bag (``--bag DIR``) or from
live topics (``--live``), detects the markers, takes per camera and marker the median
of its corners over the first ``--frames`` frames, estimates every camera's pose
(``trunk_vision.calibration``: PnP per camera, then one joint fit of all cameras with
a small correction of q_ref) and writes a complete parameters file (``--out``) with
the calibrated poses. Prints per camera the residual, the markers used and the
refusals. Exit status: 0 every camera calibrated, 1 some refused (the file keeps
their given poses), 2 nothing calibrated or bad input (no file written).

    calibrate_cameras --bag runs/ref/bag --params my_cameras.yaml --out calibrated.yaml
"""

import argparse
import sys
import time
from typing import Dict, List, Optional, Sequence

import numpy as np
from trunk_kinematics import default_config_path, MarkerSet, RobotConfig
from trunk_vision.calibration import ExtrinsicCalibrator, summary_lines, write_parameters
from trunk_vision.detection import MarkerDetector
import yaml

Frames = Dict[str, List[Dict[int, np.ndarray]]]
"""Camera name -> per frame, marker id -> (4, 2) raw pixel corners."""


def make_detector(markers: MarkerSet) -> MarkerDetector:
    """
    Return a detector of the robot's markers.

    Today's detector knows ids 1..N only (the flag rig); with the detector that takes
    the dictionary and the ids this line becomes
    ``MarkerDetector(dictionary=markers.dictionary, ids=markers.ids)``.
    """
    return MarkerDetector(markers.dictionary, markers.ids)


def image_topic(camera: str) -> str:
    """Return the absolute image topic of a camera."""
    return f'/{camera}/image_raw'


def median_corners(frames: Sequence[Dict[int, np.ndarray]], min_fraction: float = 0.5
                   ) -> Dict[int, np.ndarray]:
    """
    Return per marker the median of its corners over the frames that saw it.

    A marker seen in fewer than ``min_fraction`` of the frames is left out: a
    detection that comes and goes is not one to calibrate on.
    """
    seen: Dict[int, List[np.ndarray]] = {}
    for corners in frames:
        for mid, c in corners.items():
            seen.setdefault(int(mid), []).append(np.asarray(c, dtype=float))
    need = max(1, int(np.ceil(min_fraction * len(frames))))
    return {mid: np.median(np.stack(cs), axis=0) for mid, cs in seen.items()
            if len(cs) >= need}


def frames_from_bag(bag: str, cameras: Sequence[str], markers: MarkerSet,
                    max_frames: int) -> Frames:
    """Detect the markers in the first ``max_frames`` images of each camera in a bag."""
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from sensor_msgs.msg import Image
    from trunk_kinematics.ros_camera import image_to_mono

    topics = {image_topic(c): c for c in cameras}
    detectors = {c: make_detector(markers) for c in cameras}
    out: Frames = {c: [] for c in cameras}
    with Reader(bag) as reader:
        conns = [c for c in reader.connections
                 if ('/' + c.topic.lstrip('/')) in topics]
        for conn, _, raw in reader.messages(connections=conns):
            cam = topics['/' + conn.topic.lstrip('/')]
            if len(out[cam]) >= max_frames:
                if all(len(f) >= max_frames for f in out.values()):
                    break
                continue
            img, problem = image_to_mono(deserialize_message(bytes(raw), Image))
            if img is None:
                raise ValueError(f'{conn.topic}: {problem}')
            out[cam].append(dict(detectors[cam].detect(img).corners))
    return out


def frames_from_topics(cameras: Sequence[str], markers: MarkerSet, max_frames: int,
                       duration: float, ros_args: Sequence[str] = ()) -> Frames:
    """Detect the markers in live images: up to ``max_frames`` per camera or ``duration`` s."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image
    from trunk_tools.dds import apply_dds_environment
    from trunk_kinematics.ros_camera import image_to_mono

    apply_dds_environment()
    context = Context()
    rclpy.init(args=['calibrate_cameras'] + list(ros_args), context=context)
    out: Frames = {c: [] for c in cameras}
    detectors = {c: make_detector(markers) for c in cameras}
    node = None
    try:
        node = rclpy.create_node('calibrate_cameras', context=context)

        def callback(cam):
            def on_image(msg: Image) -> None:
                if len(out[cam]) >= max_frames:
                    return
                img, problem = image_to_mono(msg)
                if img is None:
                    node.get_logger().warning(f'{cam}: {problem}')
                    return
                out[cam].append(dict(detectors[cam].detect(img).corners))
            return on_image

        # relative names: remappable with --ros-args -r
        subs = [node.create_subscription(Image, f'{c}/image_raw', callback(c),
                                         qos_profile_sensor_data) for c in cameras]
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + float(duration)
        while time.monotonic() < deadline and \
                not all(len(f) >= max_frames for f in out.values()):
            executor.spin_once(timeout_sec=0.1)
        del subs
        executor.shutdown()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='calibrate_cameras', description=__doc__.split('\n')[1],
        epilog='Arguments after --ros-args go to rclpy (--live: remaps, domain).')
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument('--bag', metavar='DIR', help='rosbag2 bag with <camera>/image_raw')
    source.add_argument('--live', action='store_true', help='subscribe to <camera>/image_raw')
    parser.add_argument('--params', metavar='YAML', default=None,
                        help='description: robot, rig, q_ref, cameras with intrinsics and '
                        'guessed poses (default: the default Elephant Trunk file)')
    parser.add_argument('--out', metavar='YAML', required=True,
                        help='the calibrated parameters file to write')
    parser.add_argument('--frames', type=int, default=20,
                        help='frames per camera whose corners are averaged (median)')
    parser.add_argument('--duration', type=float, default=5.0,
                        help='--live: listen at most this long (s)')
    parser.add_argument('--min-markers', type=int, default=2,
                        help='a camera that sees fewer markers is refused')
    parser.add_argument('--corner-sigma', type=float, default=0.3,
                        help='corner noise assumed for the posterior (px)')
    parser.add_argument('--q-sigma', type=float, default=0.02,
                        help='prior std of the correction of q_ref, phi and bend (rad)')
    parser.add_argument('--fixed-q', action='store_true',
                        help='hold the robot at q_ref exactly (fit the cameras only)')
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Calibrate, print the table, write the file; see the module docstring."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args: List[str] = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_args = argv[:i], argv[i:]
    args = _parser().parse_args(argv)
    if args.frames < 1:
        print('calibrate_cameras: --frames must be at least 1', file=sys.stderr)
        return 2
    path = args.params or default_config_path()
    try:
        cfg = RobotConfig.from_yaml(path)
        with open(path, 'r', encoding='utf-8') as stream:
            document = yaml.safe_load(stream)
        calibrator = ExtrinsicCalibrator(
            cfg.model(), cfg.markers, cfg.q_ref, min_markers=args.min_markers,
            corner_sigma=args.corner_sigma, q_sigma=args.q_sigma,
            estimate_q=not args.fixed_q)
    except (ValueError, OSError) as err:
        print(f'calibrate_cameras: {err}', file=sys.stderr)
        return 2
    names = cfg.camera_names
    try:
        if args.bag:
            frames = frames_from_bag(args.bag, names, cfg.markers, args.frames)
        else:
            frames = frames_from_topics(names, cfg.markers, args.frames, args.duration,
                                        ros_args)
    except (ValueError, OSError) as err:
        print(f'calibrate_cameras: {err}', file=sys.stderr)
        return 2
    for cam in names:
        print(f'{cam}: {len(frames[cam])} frames from {image_topic(cam)}')
    corners = {cam: median_corners(frames[cam]) for cam in names}
    result = calibrator.calibrate(cfg.cameras, corners)
    lines = summary_lines(result)
    print('\n'.join(lines))
    calibrated = [c for c in result.cameras.values() if c.ok]
    if not calibrated:
        print('calibrate_cameras: no camera calibrated; nothing written', file=sys.stderr)
        return 2
    source = f'bag {args.bag}' if args.bag else 'live topics'
    header = (f'Camera poses calibrated by calibrate_cameras from {source}, robot held at '
              f'q_ref = {list(np.round(cfg.q_ref, 6))}, description {path}.\n'
              'Refused cameras keep the given pose.\n' + '\n'.join(lines))
    write_parameters(args.out, document, result.calibrated_cameras(cfg.cameras), header)
    print(f'wrote {args.out}')
    return 0 if len(calibrated) == len(names) else 1


if __name__ == '__main__':
    raise SystemExit(main())
