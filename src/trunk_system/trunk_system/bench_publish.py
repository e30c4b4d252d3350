"""
Benchmark: what one message of the loop costs its writer, per reader in another process.

Usage (after `source src/bootstrap.sh`)::

    python src/bench_publish.py [--messages 2000] [--readers 0 1 2] [--period 0.001]

Times ``Publisher.publish()`` of the loop's frame-rate messages, serialized as the nodes
serialize them, to 0, 1 and 2 subscribing processes on this host (the workspace's DDS
settings: shared memory, localhost):

- ``joint_state``: a JointState of the default robot's 2N values
  (``JointStateEncoder``), reliable depth 10 on both sides: the estimator's
  trunk/joint_states and the controller's trunk/velocity_command;
- ``image``: a 256 x 256 mono8 Image (``ImageEncoder``), the simulator's reliable
  writer to the estimator's best-effort reader of depth one.

A message every ``--period`` s (the camera's rate), after 200 unmeasured ones; the
median, p90 and p99 of the time ``publish()`` took. The writer holds the interpreter
for that time (rclpy's publish does not release it). This is the cost that running
the estimator and the controller in one process saves on each of the two messages
(README, "The closed loop in real time"). Then what reading one JointState costs
its node: rclpy's conversion and checks against ``JointStateDecoder``; and what the
shape publisher spends on each estimate at the camera's rate (in-process calls of its
callback, no reader of its outputs), with ``max_rate`` 0 (every shape) and its
default. Figures only; no asserts.
"""

import argparse
import os
import random
import sys
import time
from typing import Dict, Sequence

from trunk_system.workspace import workspace_root
from trunk_tools.dds import apply_dds_environment
from trunk_tools.launch import NodeSet

TOPIC = 'bench_publish'
KINDS = ('joint_state', 'image')
WARMUP = 200


def _qos(kind: str, reader: bool):
    from trunk_kinematics.ros_interface import RELIABLE_QOS
    from trunk_sim.simulator_node import IMAGE_QOS
    from trunk_vision.shape_estimator_node import NEWEST_ONLY
    if kind == 'joint_state':
        return RELIABLE_QOS
    return NEWEST_ONLY if reader else IMAGE_QOS


def _msg_type(kind: str):
    from sensor_msgs.msg import Image, JointState
    return JointState if kind == 'joint_state' else Image


def read(kind: str, seconds: float) -> int:
    """Subscribe to the bench's topic (raw) and take what comes for ``seconds``."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    node = rclpy.create_node(f'bench_publish_reader_{os.getpid()}')
    node.create_subscription(_msg_type(kind), TOPIC, lambda raw: None, _qos(kind, True),
                             raw=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _message(kind: str) -> bytes:
    import numpy as np
    from builtin_interfaces.msg import Time
    from trunk_kinematics import default_config_path, RobotConfig
    from trunk_kinematics.ros_camera import ImageEncoder
    from trunk_kinematics.ros_interface import JointStateEncoder

    stamp = Time(sec=1, nanosec=2)
    if kind == 'joint_state':
        names = RobotConfig.from_yaml(default_config_path()).model().joint_names()
        return JointStateEncoder(names, position=True).encode(
            stamp, position=np.zeros(len(names)))
    return ImageEncoder(256, 256, 'cam0_optical').encode(np.zeros((256, 256), np.uint8),
                                                         stamp)


def measure(kind: str, readers: int, messages: int, period: float, domain: int,
            out: str) -> Dict[str, float]:
    """Return publish() times (us: median, p90, p99) of ``kind`` to ``readers`` readers."""
    import numpy as np
    import rclpy
    from rclpy.context import Context

    seconds = 30.0 + (messages + WARMUP) * period * 3
    nodes = NodeSet(out, domain_id=domain)
    for k in range(readers):
        nodes.add(f'reader{k}', [sys.executable, '-m', 'trunk_system.bench_publish',
                                 '--reader', kind, '--reader-seconds', f'{seconds:g}'])
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('bench_publish_writer', context=context,
                             start_parameter_services=False, enable_rosout=False)
    pub = node.create_publisher(_msg_type(kind), TOPIC, _qos(kind, False))
    msg = _message(kind)
    try:
        nodes.start()
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() < readers:
            dead = nodes.poll()
            if dead is not None:
                raise RuntimeError(dead.describe())
            if time.monotonic() > deadline:
                raise RuntimeError(f'{pub.get_subscription_count()} of {readers} readers '
                                   f'matched in 30 s; logs in {out}')
            time.sleep(0.05)
        times = []
        for i in range(WARMUP + messages):
            t0 = time.perf_counter()
            pub.publish(msg)
            t1 = time.perf_counter()
            if i >= WARMUP:
                times.append(t1 - t0)
            time.sleep(max(0.0, period - (time.perf_counter() - t0)))
    finally:
        nodes.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    us = np.array(times) * 1e6
    return {'median': float(np.median(us)), 'p90': float(np.percentile(us, 90)),
            'p99': float(np.percentile(us, 99)), 'bytes': len(msg)}


def reading_costs(messages: int) -> Dict[str, Dict[str, float]]:
    """
    Return what reading one JointState costs its node (us: median, p90, p99), by path.

    The estimate as the controller takes it (its serialized bytes, no DDS): rclpy's
    conversion into a JointState and ``joint_state_vector``'s checks (the path of any
    message the decoder does not read itself), against ``JointStateDecoder.decode``.
    """
    import numpy as np
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from trunk_kinematics.ros_interface import joint_state_vector, JointStateDecoder

    raw = _message('joint_state')
    names = deserialize_message(raw, JointState).name
    decoder = JointStateDecoder(names, 'position')
    paths = {
        'deserialize_message + joint_state_vector':
            lambda: joint_state_vector(deserialize_message(raw, JointState), names),
        'JointStateDecoder.decode': lambda: decoder.decode(raw),
    }
    out = {}
    for name, path in paths.items():
        times = np.empty(messages)
        for k in range(WARMUP + messages):
            t0 = time.perf_counter()
            path()
            if k >= WARMUP:
                times[k - WARMUP] = time.perf_counter() - t0
        times *= 1e6
        out[name] = {'median': float(np.median(times)),
                     'p90': float(np.percentile(times, 90)),
                     'p99': float(np.percentile(times, 99))}
    return out


def shape_publisher_costs(messages: int, rate: float = 955.0) -> Dict[float, Dict[str, float]]:
    """
    Return the shape publisher's CPU per JointState (us) and shapes published, by max_rate.

    JointStates of a bent q stamped at ``rate`` (serialized, as the node takes them)
    go to its callback in this thread; its thread CPU time per message, over
    ``messages`` after WARMUP. ROS_DOMAIN_ID must be set (apply_dds_environment).
    """
    import numpy as np
    import rclpy
    from builtin_interfaces.msg import Time as TimeMsg
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from trunk_kinematics.ros_interface import make_joint_state
    from trunk_kinematics.shape_publisher_node import (SHAPE_PUBLISHER_PARAMETERS,
                                                       ShapePublisher)

    out = {}
    for max_rate in (0.0, SHAPE_PUBLISHER_PARAMETERS['max_rate'].default):
        context = Context()
        rclpy.init(context=context)
        try:
            node = ShapePublisher(context=context, parameter_overrides=[
                Parameter('max_rate', value=float(max_rate))])
            q = np.tile([0.4, 1.5], node.model.n_sections)
            raws = []
            for k in range(WARMUP + messages):
                ns = 10 ** 9 + int(k * 1e9 / rate)
                raws.append(serialize_message(make_joint_state(
                    node.names, TimeMsg(sec=ns // 10 ** 9, nanosec=ns % 10 ** 9),
                    position=q)))
            for raw in raws[:WARMUP]:
                node.on_joint_state(raw)
            published = node.published
            t0 = time.thread_time()
            for raw in raws[WARMUP:]:
                node.on_joint_state(raw)
            out[max_rate] = {'cpu': (time.thread_time() - t0) / messages * 1e6,
                             'published': node.published - published}
            node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
    return out


def main(argv: Sequence[str] = None) -> int:
    """Print the table (or, with --reader, be one reader process)."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    p.add_argument('--messages', type=int, default=2000, help='measured messages per case')
    p.add_argument('--readers', type=int, nargs='+', default=[0, 1, 2],
                   help='numbers of reader processes')
    p.add_argument('--period', type=float, default=0.001, help='s between messages')
    p.add_argument('--kinds', nargs='+', choices=KINDS, default=list(KINDS))
    p.add_argument('--out', default=None, help="folder for the readers' logs")
    p.add_argument('--reader', choices=KINDS, default=None, help=argparse.SUPPRESS)
    p.add_argument('--reader-seconds', type=float, default=60.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.reader:
        return read(args.reader, args.reader_seconds)
    if args.messages < 1 or args.period < 0 or min(args.readers) < 0:
        p.error('--messages >= 1, --period >= 0 and --readers >= 0')
    domain = random.randint(101, 200)
    apply_dds_environment(domain)
    out = args.out or os.path.join(workspace_root(), 'log', 'bench_publish')
    print(f'Publisher.publish() of serialized messages, one every {args.period * 1e3:g} ms, '
          f'{args.messages} measured per case, to reader processes on this host\n')
    print('| message | bytes | readers | median (us) | p90 (us) | p99 (us) |')
    print('|---|---|---|---|---|---|')
    for kind in args.kinds:
        for readers in args.readers:
            r = measure(kind, readers, args.messages, args.period, domain,
                        os.path.join(out, f'{kind}_{readers}'))
            print(f"| {kind} | {r['bytes']} | {readers} | {r['median']:.1f} "
                  f"| {r['p90']:.1f} | {r['p99']:.1f} |", flush=True)
    print(f'\nReading one JointState (the estimate, {len(_message("joint_state"))} bytes) in '
          f'its node, {args.messages} measured per path\n')
    print('| path | median (us) | p90 (us) | p99 (us) |')
    print('|---|---|---|---|')
    for name, r in reading_costs(args.messages).items():
        print(f"| {name} | {r['median']:.1f} | {r['p90']:.1f} | {r['p99']:.1f} |")
    print(f'\nThe shape publisher at 955 Hz of estimates ({args.messages} JointStates to its '
          'callback, no reader of its outputs)\n')
    print('| max_rate (Hz) | CPU per JointState (us) | shapes published |')
    print('|---|---|---|')
    for max_rate, r in shape_publisher_costs(args.messages).items():
        print(f"| {max_rate:g}{' (default)' if max_rate else ''} | {r['cpu']:.1f} "
              f"| {r['published']} |")
    return 0


if __name__ == '__main__':
    sys.exit(main())
