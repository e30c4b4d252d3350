"""
Fuzz the running nodes: malformed messages on every subscription, then check the loop.

Usage (after `source src/bootstrap.sh`)::

    src/fuzz_nodes.py                        # 2000 messages per fuzzed topic
    src/fuzz_nodes.py --per-topic 10000 --rate 500 --seed 1

The simulator (real-time clock at a low frame rate), the shape estimator, the
controller and the shape publisher are started as processes, as the README does
(``trunk_tools.launch.NodeSet``, the default parameters file). Once the loop runs, each
subscribed topic in turn receives ``--per-topic`` malformed messages at ``--rate`` per
second, made from a seeded RNG (``FuzzMaker``): random field values, extreme numbers
(NaN, inf, 1e308, denormals), wrong lengths and names, random stamps (negative,
2038, nanosec >= 1e9, the future, backwards), images whose declared size, step or
encoding does not match the data, absurd camera_info, huge and far obstacle arrays, and
random bit flips of valid serialized messages published raw (``Publisher.publish``
takes the serialized bytes).

Meanwhile every output topic is watched (except the one being fuzzed, whose own
messages cannot be told from the nodes'): every number must be finite, and the
velocity commands within the controller's velocity limits. Afterwards:

- every process must still run (a crash is counted and the node restarted);
- every node must still answer valid input: the simulator keeps publishing frames;
  then, with the simulator restarted (the robot back at its start: the campaign's
  valid velocity commands and goals move it anywhere, also where no camera sees a
  section end, and there the estimator rightly withholds and the controller cannot
  bring it back), the estimator publishes estimates of the simulator's images, the
  controller answers them with commands stamped alike, the shape publisher answers
  them with markers;
- the watchdog must still fire: the estimator is killed, and a zero command must come
  within input_timeout plus one watchdog period (plus ``WATCHDOG_ALLOWANCE`` for the
  scheduling of a loaded machine) of the last estimate;
- a killed node, restarted, is timed until it is back in the loop: the estimator to
  its first estimate, the controller to its first command answering an estimate.

The table printed has one row per node and subscription: messages sent, refused as
counted by the node's /diagnostics (raw messages that do not deserialize never reach
the node and are not counted there), and per node the crashes, watchdog failures,
non-finite and out-of-limit outputs. test/test_fuzz.py runs the same campaign
(``run_campaign``) at 2000 messages per topic and asserts on its result.
"""

import argparse
from dataclasses import dataclass, field
import math
import os
import signal
import struct
import sys
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from trunk_kinematics import diagnostic_names
from trunk_tools.launch import wait_until

# The simulator's frame rate during the campaign (Hz): low, so that the 2-core machine
# has room for the fuzzing itself; the loop still closes at this rate.
FRAME_RATE = 30.0
WATCHDOG_ALLOWANCE = 0.25
"""Scheduling allowance (s) on top of input_timeout + watchdog_period on a loaded machine."""
DRAIN_TIMEOUT = 30.0
"""Wall seconds to wait for the fuzzer's end-of-topic sentinel to come back."""
CHECK_TIMEOUT = 300.0
"""Wall seconds the output checks may take to catch up after the campaign (a loaded
machine; a bound of a stuck checker, not a timing assertion)."""
SENTINEL_FRAME = 'fuzz_end'
"""frame_id of the JointState that ends a fuzzed JointState topic (refused: no values)."""
START_TIMEOUT = 120.0
"""Wall seconds the loop may take to start (imports, numba compilation on a busy machine)."""


@dataclass(frozen=True)
class Subscription:
    """One subscription of a node: its topic and the DropCounter name that counts refusals."""

    node: str
    topic: str
    what: str


@dataclass
class NodeFigures:
    """What the campaign found for one node."""

    crashes: int = 0
    watchdog_failures: int = 0
    non_finite: int = 0
    out_of_limit: int = 0


@dataclass
class CampaignResult:
    """The campaign's counts and measurements (see ``table``)."""

    sent: Dict[str, int] = field(default_factory=dict)
    """topic -> malformed messages sent."""
    refused: Dict[Tuple[str, str], Optional[int]] = field(default_factory=dict)
    """(node, topic) -> refused as counted by the node's diagnostics (None: not read)."""
    nodes: Dict[str, NodeFigures] = field(default_factory=dict)
    subscriptions: List[Subscription] = field(default_factory=list)
    answers: Dict[str, bool] = field(default_factory=dict)
    """Check -> whether the node answered valid input after the campaign."""
    watched: Dict[str, int] = field(default_factory=dict)
    """Output topic -> messages checked."""
    watchdog_delay: Optional[float] = None
    """Last estimate -> first zero command after the estimator was killed (s, wall)."""
    watchdog_bound: float = 0.0
    restart_estimator: Optional[float] = None
    """Estimator restart -> its first estimate (s, wall)."""
    restart_controller: Optional[float] = None
    """Controller restart -> its first command answering an estimate (s, wall)."""
    duration: float = 0.0
    problems: List[str] = field(default_factory=list)

    def table(self) -> str:
        """Return the Markdown table per node and subscription, then the figures."""
        lines = ['| node | subscription | sent | refused (diagnostics) | crashes | '
                 'watchdog failures | non-finite outputs | out-of-limit outputs |',
                 '|---|---|---:|---:|---:|---:|---:|---:|']
        seen = set()
        for sub in self.subscriptions:
            fig = self.nodes[sub.node]
            first = sub.node not in seen
            seen.add(sub.node)
            refused = self.refused.get((sub.node, sub.topic))
            cells = [sub.node if first else '', sub.topic, str(self.sent.get(sub.topic, 0)),
                     '?' if refused is None else str(refused)]
            if first:
                cells += [str(fig.crashes), str(fig.watchdog_failures), str(fig.non_finite),
                          str(fig.out_of_limit)]
            else:
                cells += [''] * 4
            lines.append('| ' + ' | '.join(cells) + ' |')
        lines.append('')
        answered = ', '.join(f'{k} {"yes" if v else "NO"}' for k, v in self.answers.items())
        lines.append(f'Answers valid input afterwards: {answered}.')
        watched = ', '.join(f'{k} {v}' for k, v in self.watched.items())
        lines.append(f'Outputs checked: {watched}.')
        lines.append(f'Watchdog: first zero command {_s(self.watchdog_delay)} after the last '
                     f'estimate (bound {self.watchdog_bound:.3f} s).')
        lines.append(f'Restart to back in the loop: estimator {_s(self.restart_estimator)} '
                     f'(to its first estimate), controller {_s(self.restart_controller)} '
                     '(to its first command answering an estimate).')
        lines.append(f'Campaign {self.duration:.0f} s; problems: '
                     + ('; '.join(self.problems) if self.problems else 'none') + '.')
        return '\n'.join(lines)

    @property
    def ok(self) -> bool:
        """Tell whether the campaign found nothing wrong."""
        return not self.problems


def _s(value: Optional[float]) -> str:
    return 'not measured' if value is None else f'{value:.3f} s'


def subscriptions(camera_names: Sequence[str]) -> List[Subscription]:
    """Return every subscription of the four nodes (the DropCounter names they count in)."""
    subs = [Subscription('simulator', 'trunk/velocity_command', 'velocity commands'),
            Subscription('simulator', 'trunk/obstacles', 'obstacle markers')]
    for cam in camera_names:
        subs += [Subscription('shape_estimator', f'{cam}/image_raw', f'{cam} images'),
                 Subscription('shape_estimator', f'{cam}/camera_info', f'{cam} camera_info')]
    subs += [Subscription('shape_estimator', 'trunk/velocity_command', 'velocity commands'),
             Subscription('controller', 'trunk/joint_states', 'joint_states'),
             Subscription('controller', 'trunk/goal_pose', 'goal_pose'),
             Subscription('controller', 'trunk/obstacles', 'obstacle markers'),
             Subscription('shape_publisher', 'trunk/joint_states', 'joint_states')]
    return subs


DIAGNOSTIC_NAMES = {
    'simulator': diagnostic_names.SIMULATOR,
    'shape_estimator': diagnostic_names.ESTIMATOR,
    'controller': diagnostic_names.CONTROLLER,
    'shape_publisher': diagnostic_names.SHAPE_PUBLISHER,
}
"""Node (child) name -> the name of its /diagnostics status."""

OUTPUTS = {
    'trunk/velocity_command': ('controller',),
    'trunk/joint_states': ('shape_estimator',),
    'trunk/tip_pose': ('shape_estimator', 'shape_publisher'),
    'trunk/tip_pose_covariance': ('shape_estimator',),
    'trunk/section_poses': ('shape_estimator', 'shape_publisher'),
    'trunk/markers': ('shape_publisher',),
    'trunk/joint_states_true': ('simulator',),
}
"""Output topic -> the nodes that publish it (a bad number counts for each)."""


def fuzz_node_set(output_dir: str, domain: int, params_file: str):
    """Return the four nodes as a NodeSet (not started): the simulator in real time."""
    from trunk_tools.launch import NodeSet
    nodes = NodeSet(output_dir, domain_id=domain)
    nodes.add_node('simulator', 'trunk_sim', 'simulator', params_file=params_file,
                   parameters={'frame_rate': FRAME_RATE, 'clock_mode': 'realtime'})
    nodes.add_node('shape_estimator', 'trunk_vision', 'shape_estimator',
                   params_file=params_file)
    nodes.add_node('controller', 'trunk_controller', 'controller', params_file=params_file)
    nodes.add_node('shape_publisher', 'trunk_kinematics', 'shape_publisher',
                   params_file=params_file)
    return nodes


# ------------------------------------------------------------------ the messages
EXTREMES = (math.nan, math.inf, -math.inf, 1e308, -1e308, 1.7e154, -1.3e154, 5e-324,
            -0.0, 0.0, 1e10, -1e6)


class FuzzMaker:
    """Malformed messages of each fuzzed topic, from one seeded RNG."""

    def __init__(self, config, seed: int) -> None:
        """Keep the robot description (names, cameras) and seed the RNG."""
        self.config = config
        self.names = list(config.model().joint_names())
        self.rng = np.random.default_rng(seed)
        self.cameras = {c.name: c for c in config.cameras}

    # -------------------------------------------------------------- numbers
    def number(self) -> float:
        """Return an extreme number, or a random one over 600 decades."""
        r = self.rng
        if r.random() < 0.5:
            return float(EXTREMES[r.integers(len(EXTREMES))])
        return float(r.standard_normal() * 10.0 ** r.uniform(-300, 300))

    def value(self, scale: float = 1.0) -> float:
        """Return a normal draw of std ``scale`` or, often, an extreme number."""
        if self.rng.random() < 0.4:
            return self.number()
        return float(self.rng.normal(0.0, scale))

    def values(self, n: int, scale: float = 1.0) -> List[float]:
        """Return a list of about n such numbers (often of a wrong length)."""
        r = self.rng
        if r.random() < 0.3:
            n = int(r.choice([0, 1, max(0, n - 1), n + 1, 2 * n, int(r.integers(0, 100))]))
        return [self.value(scale) for _ in range(n)]

    def stamp(self):
        """Return a random stamp: now, the past, the future, negative, 2038, bad nanosec."""
        from builtin_interfaces.msg import Time
        r = self.rng
        now = time.time()
        kind = int(r.integers(8))
        if kind == 0:
            sec, nsec = -int(r.integers(1, 2 ** 31)), int(r.integers(0, 10 ** 9))
        elif kind == 1:
            sec, nsec = 2 ** 31 - 1, int(r.integers(0, 10 ** 9))
        elif kind == 2:
            sec, nsec = int(now + r.uniform(1.0, 1e5)), 0
        elif kind == 3:
            sec, nsec = int(now), 4294967295
        elif kind == 4:
            sec, nsec = int(now - r.uniform(0.0, 1e6)), int(r.integers(0, 10 ** 9))
        elif kind == 5:
            sec, nsec = 0, 0
        else:
            t = now + r.uniform(-0.2, 0.4)
            sec, nsec = int(t), int((t % 1.0) * 1e9)
        return Time(sec=sec, nanosec=nsec)

    def frame_id(self) -> str:
        """Return the base frame, empty, or another."""
        return str(self.rng.choice(['trunk_base', '', 'world', 'x' * 300, 'trunk_base\x00']))

    # -------------------------------------------------------------- messages
    def joint_state(self, field_name: str):
        """Return a JointState with random names, lengths, values and stamp."""
        from sensor_msgs.msg import JointState
        r = self.rng
        msg = JointState()
        msg.header.stamp = self.stamp()
        msg.header.frame_id = self.frame_id()
        names = list(self.names)
        kind = r.random()
        if kind < 0.15:
            names = names[::-1]
        elif kind < 0.3:
            names = [str(x) for x in r.choice(names + ['phi9', ''], len(names))]
        elif kind < 0.4:
            names = []
        elif kind < 0.45:
            names = names + ['extra']
        msg.name = names
        setattr(msg, field_name, self.values(len(self.names), 2.0))
        if r.random() < 0.2:
            other = 'position' if field_name == 'velocity' else 'velocity'
            setattr(msg, other, self.values(len(self.names)))
        return msg

    def goal(self):
        """Return a PoseStamped with random, huge or zero quaternions and far positions."""
        from geometry_msgs.msg import PoseStamped
        msg = PoseStamped()
        msg.header.stamp = self.stamp()
        msg.header.frame_id = self.frame_id()
        p, o = msg.pose.position, msg.pose.orientation
        p.x, p.y, p.z = (self.value(0.5) for _ in range(3))
        o.x, o.y, o.z, o.w = (self.value(1.0) for _ in range(4))
        if self.rng.random() < 0.1:
            o.x = o.y = o.z = o.w = 0.0
        return msg

    def obstacles(self):
        """Return a MarkerArray: many, far, huge, NaN spheres and other marker types."""
        from visualization_msgs.msg import Marker, MarkerArray
        r = self.rng
        msg = MarkerArray()
        count = int(r.choice([0, 1, 2, 5, 20, 200, 3000], p=[.05, .3, .2, .2, .2, .045, .005]))
        frame = self.frame_id() if r.random() < 0.2 else 'trunk_base'
        for i in range(count):
            m = Marker()
            m.header.frame_id = frame
            m.id = i
            m.type = Marker.SPHERE if r.random() < 0.85 else int(r.integers(-5, 20))
            m.action = Marker.ADD if r.random() < 0.9 else int(r.integers(0, 5))
            pos = m.pose.position
            pos.x, pos.y, pos.z = (self.value(0.5) for _ in range(3))
            m.pose.orientation.w = 1.0
            size = abs(self.value(0.1))
            m.scale.x = m.scale.y = m.scale.z = size
            if r.random() < 0.1:
                m.scale.y = self.value(0.1)
            msg.markers.append(m)
        return msg

    def image(self, camera: str):
        """Return an Image whose size, step, encoding, data or stamp is wrong."""
        from sensor_msgs.msg import Image
        r = self.rng
        cam = self.cameras[camera]
        msg = Image()
        msg.header.stamp = self.stamp()
        msg.header.frame_id = f'{camera}_optical'
        msg.encoding = str(r.choice(['mono8', 'mono8', 'rgb8', 'bgr8', '16UC1', '', 'jpeg',
                                     'mono16']))
        channels = 3 if msg.encoding in ('rgb8', 'bgr8') else 1
        w, h = cam.width, cam.height
        kind = int(r.integers(6))
        if kind == 0:
            w, h = int(r.integers(0, 2 * w)), int(r.integers(0, 2 * h))
        elif kind == 1:
            w, h = 2 ** 32 - 1, 2 ** 32 - 1
        msg.width, msg.height = w, h
        step = w * channels
        if r.random() < 0.3:
            step = int(r.integers(0, 2 ** 32))
        msg.step = step
        length = min(step * h, cam.width * cam.height * 3)
        if kind in (2, 3) or r.random() < 0.3:
            length = int(r.integers(0, cam.width * cam.height + 10))
        msg.data = r.integers(0, 256, length, dtype=np.uint8).tobytes()
        return msg

    def camera_info(self, camera: str):
        """Return a CameraInfo with absurd K, bad D, other models and sizes."""
        from trunk_kinematics.ros_camera import camera_info_msg
        r = self.rng
        msg = camera_info_msg(self.cameras[camera], self.stamp())
        kind = int(r.integers(5))
        if kind == 0:
            msg.k = [self.value(300.0) for _ in range(9)]
        elif kind == 1:
            i = int(r.integers(9))
            k = list(msg.k)
            k[i] = self.number()
            msg.k = k
        elif kind == 2:
            msg.d = self.values(5, 0.1)
        elif kind == 3:
            msg.width, msg.height = (int(r.integers(0, 2 ** 32)) for _ in range(2))
        else:
            msg.distortion_model = str(r.choice(['equidistant', 'rational_polynomial', '',
                                                 'fisheye', 'plumb_bob']))
            msg.d = self.values(int(r.choice([0, 3, 4, 5, 8, 14])), 0.1)
        if r.random() < 0.2:
            msg.p = self.values(12, 300.0)
        return msg

    def flipped(self, msg) -> bytes:
        """Return ``msg`` serialized with a few random bits flipped, or cut, or extended."""
        from rclpy.serialization import serialize_message
        r = self.rng
        data = bytearray(serialize_message(msg))
        kind = r.random()
        if kind < 0.7 and len(data) > 4:
            for _ in range(int(r.integers(1, 9))):
                i = int(r.integers(4, len(data)))   # past the CDR header, mostly
                data[i] ^= 1 << int(r.integers(8))
        elif kind < 0.85:
            data = data[:int(r.integers(0, len(data) + 1))]
        else:
            data += r.integers(0, 256, int(r.integers(1, 64)), dtype=np.uint8).tobytes()
        return bytes(data)

    def valid(self, topic: str):
        """Return a well-formed message of a topic (the seed of the bit flips)."""
        from builtin_interfaces.msg import Time
        from trunk_kinematics.ros_camera import camera_info_msg, image_msg
        from trunk_kinematics.ros_interface import make_joint_state, pose_stamped
        now = time.time()
        stamp = Time(sec=int(now), nanosec=int((now % 1.0) * 1e9))
        n = len(self.names)
        if topic == 'trunk/velocity_command':
            return make_joint_state(self.names, stamp, velocity=np.zeros(n))
        if topic == 'trunk/joint_states':
            return make_joint_state(self.names, stamp, position=np.array(self.config.q_ref))
        if topic == 'trunk/goal_pose':
            T = np.eye(4)
            T[2, 3] = 0.8
            return pose_stamped(T, stamp)
        if topic == 'trunk/obstacles':
            from trunk_kinematics.ros_interface import sphere_markers
            return sphere_markers([(np.array([0.2, 0.0, 0.5]), 0.04)], stamp)
        camera, kind = topic.split('/')
        cam = self.cameras[camera]
        if kind == 'image_raw':
            return image_msg(np.zeros((cam.height, cam.width), np.uint8), stamp,
                             f'{camera}_optical')
        return camera_info_msg(cam, stamp)

    def make(self, topic: str):
        """Return one malformed message (or raw bytes) for ``topic``."""
        if self.rng.random() < 0.25:
            return self.flipped(self.valid(topic))
        if topic == 'trunk/velocity_command':
            return self.joint_state('velocity')
        if topic == 'trunk/joint_states':
            return self.joint_state('position')
        if topic == 'trunk/goal_pose':
            return self.goal()
        if topic == 'trunk/obstacles':
            return self.obstacles()
        camera, kind = topic.split('/')
        return self.image(camera) if kind == 'image_raw' else self.camera_info(camera)


# ------------------------------------------------------------------ watching
_FIELDS: Dict[type, Tuple[str, ...]] = {}
"""Field names of each message class met (``numbers`` walks a message's fields)."""


def numbers(msg) -> np.ndarray:
    """Return every float of a message (recursively), as one array."""
    out: List[float] = []

    def walk(v) -> None:
        if isinstance(v, float):
            out.append(v)
        elif isinstance(v, (list, tuple)):
            for x in v:
                walk(x)
        elif hasattr(v, 'typecode'):            # array.array of a sequence field
            if v.typecode in 'fd':
                out.extend(v)
        elif isinstance(v, np.ndarray):
            if v.dtype.kind == 'f':
                out.extend(v.ravel().tolist())
        elif hasattr(v, 'get_fields_and_field_types'):
            cls = type(v)
            names = _FIELDS.get(cls)
            if names is None:
                names = _FIELDS[cls] = tuple(cls.get_fields_and_field_types())
            for name in names:
                walk(getattr(v, name))

    walk(msg)
    return np.asarray(out, dtype=float)


def raw_stamp(topic: str, raw: bytes) -> float:
    """
    Return the stamp (s) of a serialized output message, read from its bytes.

    Every output starts with a std_msgs/Header except the MarkerArray, whose markers'
    stamp is read from its first marker (nan when it has none).
    """
    from trunk_kinematics.ros_interface import stamp_of_raw_header

    if topic == 'trunk/markers':
        # CDR: encapsulation (4 bytes), the sequence's length, then the first Header
        (count,) = struct.unpack('<I' if raw[1] == 1 else '>I', raw[4:8])
        if count == 0:
            return math.nan
        sec, nanosec = stamp_of_raw_header(raw[:4] + raw[8:16])
    else:
        sec, nanosec = stamp_of_raw_header(raw)
    return sec + 1e-9 * nanosec


class Watch:
    """
    The campaign's ROS side: fuzz publishers, output checks and the diagnostics read.

    The outputs are taken raw, in batches (``trunk_system.monitor.Poller``), and each
    message's arrival is the middleware's time of receipt. The poll thread reads only
    what the campaign waits on (stamps, the joint vectors, the sentinel); every number
    of every output is checked by a thread of its own, which may lag behind a flood of
    answers on a loaded machine without delaying those waits (a MarkerArray takes
    milliseconds to deserialize and walk). ``wait_checked`` waits for it to catch up.
    """

    def __init__(self, domain: int, config, topics: Sequence[str], velocity_limits) -> None:
        """Start a private context, publishers, the polled watchers and the checker."""
        from collections import deque

        import rclpy
        from rclpy.context import Context
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
        from sensor_msgs.msg import CameraInfo, Image, JointState
        from trunk_kinematics.ros_interface import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS
        from trunk_system.monitor import Poller, WATCH_QOS
        from visualization_msgs.msg import MarkerArray

        self.config = config
        self.names = list(config.model().joint_names())
        self.limits = np.asarray(velocity_limits, dtype=float)
        self.lock = threading.Lock()
        self.fuzzing: Optional[str] = None      # the topic being fuzzed: not checked
        self.bad: Dict[str, Dict[str, int]] = {t: {'non-finite': 0, 'out of limit': 0}
                                               for t in OUTPUTS}
        self.watched: Dict[str, int] = dict.fromkeys(OUTPUTS, 0)
        self.events: Dict[str, List[Tuple[float, object]]] = {t: [] for t in OUTPUTS}
        self.diagnostics: Dict[str, Dict[str, str]] = {}
        self.diagnostics_at: Dict[str, float] = {}
        self.sentinel_seen = threading.Event()
        self._unchecked = deque()               # (topic, message class, bytes or message)
        self._checking = threading.Condition(self.lock)
        self._in_check = 0                      # messages taken by the checker, not done
        self._stopping = False
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('fuzzer', context=self.context)
        types = {'trunk/velocity_command': (JointState, RELIABLE_QOS),
                 'trunk/joint_states': (JointState, RELIABLE_QOS),
                 'trunk/goal_pose': (PoseStamped, LATCHED_QOS),
                 'trunk/obstacles': (MarkerArray, LATCHED_QOS)}
        for cam in config.camera_names:
            types[f'{cam}/image_raw'] = (Image, SENSOR_QOS)
            types[f'{cam}/camera_info'] = (CameraInfo, SENSOR_QOS)
        self.pubs = {t: self.node.create_publisher(types[t][0], t, types[t][1])
                     for t in topics}
        out_types = {'trunk/velocity_command': JointState, 'trunk/joint_states': JointState,
                     'trunk/tip_pose': PoseStamped,
                     'trunk/tip_pose_covariance': PoseWithCovarianceStamped,
                     'trunk/section_poses': PoseArray, 'trunk/markers': MarkerArray,
                     'trunk/joint_states_true': JointState}
        self._checker = threading.Thread(target=self._check_loop, name='fuzz_check',
                                         daemon=True)
        self._checker.start()
        self.poller = Poller(self.context, name='fuzzer_watch')
        for topic, kind in out_types.items():
            self.poller.add(kind, topic, WATCH_QOS,
                            lambda raw, arrival, t=topic, k=kind: self._on_output(
                                t, k, raw, arrival), raw=True)
        self.poller.add(DiagnosticArray, '/diagnostics', WATCH_QOS, self._on_diagnostics,
                        raw=False)

    def close(self) -> None:
        """Stop the poll and check threads and shut the context down."""
        import rclpy
        with self._checking:
            self._stopping = True
            self._checking.notify_all()
        self.poller.stop()
        self._checker.join(timeout=5.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    @staticmethod
    def _monotonic(arrival: float) -> float:
        # the middleware's receipt (s since the epoch) on the campaign's clock
        return arrival - (time.time() - time.monotonic())

    def _on_output(self, topic: str, kind, raw: bytes, arrival: float) -> None:
        from rclpy.serialization import deserialize_message

        now = self._monotonic(arrival)
        with self.lock:
            own = self.fuzzing == topic
        if own:
            # the fuzzer's own messages are on this topic too: not checked; only the
            # sentinel that ends them is looked for
            if SENTINEL_FRAME.encode() in raw:
                try:
                    msg = deserialize_message(raw, kind)
                except Exception:  # a bit-flipped message of the fuzzer's: not it
                    return
                if msg.header.frame_id == SENTINEL_FRAME:
                    self.sentinel_seen.set()
            return
        value, stamp, msg = None, math.nan, None
        try:
            if kind.__name__ == 'JointState':
                # the vectors the campaign reads (watchdog zeros): cheap to deserialize,
                # and handed to the checker as they are
                msg = deserialize_message(raw, kind)
                value = np.asarray(msg.velocity if topic == 'trunk/velocity_command'
                                   else msg.position, dtype=float)
                stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            else:
                stamp = raw_stamp(topic, raw)
        except Exception:  # undecodable: the checker counts it as bad
            pass
        with self._checking:
            self.events[topic].append((now, (stamp, value)))
            self.watched[topic] += 1
            self._unchecked.append((topic, kind, raw if msg is None else msg))
            self._checking.notify()

    def _check_loop(self) -> None:
        from rclpy.serialization import deserialize_message

        while True:
            with self._checking:
                while not self._unchecked and not self._stopping:
                    self._checking.wait()
                if self._stopping:
                    return
                topic, kind, item = self._unchecked.popleft()
                self._in_check += 1
            msg = item
            if isinstance(item, bytes):
                try:
                    msg = deserialize_message(item, kind)
                except Exception:  # an output that does not decode counts as a bad one
                    msg = None
            finite, out_of_limit = msg is not None, False
            if finite:
                finite = bool(np.all(np.isfinite(numbers(msg))))
            if finite and topic == 'trunk/velocity_command':
                v = np.asarray(msg.velocity, dtype=float)
                out_of_limit = bool(v.size != self.limits.size or np.any(
                    np.abs(v) > self.limits * (1.0 + 1e-9)))
            with self._checking:
                self._in_check -= 1
                if not finite:
                    self.bad[topic]['non-finite'] += 1
                elif out_of_limit:
                    self.bad[topic]['out of limit'] += 1
                self._checking.notify_all()

    def wait_checked(self, timeout: float) -> int:
        """Wait until every output taken so far is checked; return how many are left."""
        deadline = time.monotonic() + timeout
        with self._checking:
            while self._unchecked or self._in_check:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._checking.wait(min(left, 1.0))
            return len(self._unchecked) + self._in_check

    def _on_diagnostics(self, msg, arrival: float) -> None:
        now = self._monotonic(arrival)
        with self.lock:
            for status in msg.status:
                self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}
                self.diagnostics_at[status.name] = now

    def since(self, topic: str, t0: float) -> List[Tuple[float, object]]:
        """Return the (receipt time, (stamp, vector)) of a topic received after t0."""
        with self.lock:
            return [e for e in self.events[topic] if e[0] > t0]

    def trim(self, keep: float = 30.0) -> None:
        """Forget events older than ``keep`` seconds (a long campaign stays small)."""
        cut = time.monotonic() - keep
        with self.lock:
            for topic, events in self.events.items():
                self.events[topic] = [e for e in events if e[0] > cut]

    def diagnostics_after(self, t: float) -> bool:
        """Tell whether every node's /diagnostics has come since ``t`` (monotonic)."""
        with self.lock:
            return all(self.diagnostics_at.get(name, -math.inf) > t
                       for name in DIAGNOSTIC_NAMES.values())

    def refused(self, node: str, what: str) -> Optional[int]:
        """Return a node's count of refused ``what`` from its latest diagnostics."""
        with self.lock:
            values = self.diagnostics.get(DIAGNOSTIC_NAMES[node])
        if values is None or f'{what} dropped' not in values:
            return None
        return int(values[f'{what} dropped'])


def _sentinel():
    from sensor_msgs.msg import JointState
    msg = JointState()
    msg.header.frame_id = SENTINEL_FRAME
    return msg


# ------------------------------------------------------------------ the campaign
def run_campaign(output_dir: str, domain: int, per_topic: int = 2000, rate: float = 500.0,
                 seed: int = 0, params_file: Optional[str] = None,
                 log: Callable[[str], None] = lambda text: None) -> CampaignResult:
    """
    Start the nodes, fuzz every subscribed topic, check the loop; return what was found.

    Parameters
    ----------
    output_dir : str
        Folder of the nodes' logs.
    domain : int
        ROS_DOMAIN_ID of the nodes and the fuzzer.
    per_topic : int
        Malformed messages per topic.
    rate : float
        Messages per second (one topic at a time).
    seed : int
        Seed of the messages.
    params_file : str, optional
        Parameters file of the nodes (default: the installed one).
    log : callable
        Takes progress lines.

    """
    from trunk_controller.controller import ControllerConfig, SetpointController
    from trunk_kinematics import default_config_path, load_parameters, RobotConfig
    from trunk_kinematics.ros_interface import pose_stamped, sphere_markers
    from trunk_tools.dds import apply_dds_environment

    params_file = os.path.abspath(params_file or default_config_path())
    config = RobotConfig.from_parameters(load_parameters(params_file))
    model = config.model()
    core = ControllerConfig.from_yaml(params_file)
    limits = SetpointController.from_config(model, core, config.body_radius).velocity_limits
    ctrl = load_parameters(params_file, 'trunk_controller')
    from trunk_controller.controller_node import CONTROLLER_NODE_PARAMETERS
    defaults = CONTROLLER_NODE_PARAMETERS.defaults()
    input_timeout = float(ctrl.get('input_timeout', defaults['input_timeout']))
    watchdog_period = float(ctrl.get('watchdog_period', defaults['watchdog_period']))

    result = CampaignResult()
    result.subscriptions = subscriptions(config.camera_names)
    result.nodes = {n: NodeFigures() for n in DIAGNOSTIC_NAMES}
    result.watchdog_bound = input_timeout + watchdog_period + WATCHDOG_ALLOWANCE
    topics = list(dict.fromkeys(s.topic for s in result.subscriptions))
    maker = FuzzMaker(config, seed)
    apply_dds_environment(domain)
    nodes = fuzz_node_set(output_dir, domain, params_file)
    start = time.monotonic()
    watch = Watch(domain, config, topics, limits)

    def check_alive() -> None:
        dead = nodes.poll()
        while dead is not None:
            result.nodes[dead.name].crashes += 1
            result.problems.append(f'{dead.name} exited ({dead.returncode})')
            log(dead.describe())
            nodes.restart(dead.name)
            dead = nodes.poll()

    try:
        nodes.start()
        # a reachable goal, so that the controller has work to do throughout
        goal_msg = pose_stamped(model.frames(np.array(config.q_ref) + 0.2)[-1],
                                watch.node.get_clock().now().to_msg())
        watch.pubs['trunk/goal_pose'].publish(goal_msg)
        up = wait_until(lambda: nodes.poll() is not None or (
            len(watch.since('trunk/joint_states', start)) > 5
            and len(watch.since('trunk/velocity_command', start)) > 5
            and len(watch.since('trunk/markers', start)) > 5), START_TIMEOUT)
        check_alive()
        if not up:
            result.problems.append(f'the loop did not start within {START_TIMEOUT:g} s')
            return result
        log(f'[fuzz] loop running after {time.monotonic() - start:.1f} s')
        period = 1.0 / rate
        readers = {t: sum(1 for s in result.subscriptions if s.topic == t) for t in topics}
        for topic in topics:
            with watch.lock:
                watch.fuzzing = topic
            # every node's reader matched first (the watch's own reader counts too)
            own = 1 if topic in OUTPUTS else 0
            wanted = readers[topic] + own
            if not wait_until(lambda: watch.pubs[topic].get_subscription_count() >= wanted,
                              20.0):
                result.problems.append(f'{topic}: not every subscriber matched')
            t0 = time.monotonic()
            sent = 0
            for i in range(per_topic):
                msg = maker.make(topic)
                watch.pubs[topic].publish(msg)
                sent += 1
                # bounded rate: never ahead of the schedule
                ahead = t0 + (i + 1) * period - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
                if i % 500 == 499:
                    check_alive()
                    watch.trim()
            result.sent[topic] = sent
            # the fuzzer's own messages still in flight are not the nodes' outputs: on a
            # watched (reliable) topic, checks resume once a sentinel published after them
            # has come back, so that every earlier one has
            if topic in OUTPUTS:
                watch.sentinel_seen.clear()
                watch.pubs[topic].publish(_sentinel())
                if not watch.sentinel_seen.wait(DRAIN_TIMEOUT):
                    result.problems.append(f'{topic}: the end sentinel did not come back')
            with watch.lock:
                watch.fuzzing = None
            # the latched topics are left with a valid message (the loop's goal, none)
            if topic == 'trunk/goal_pose':
                goal_msg.header.stamp = watch.node.get_clock().now().to_msg()
                watch.pubs[topic].publish(goal_msg)
            elif topic == 'trunk/obstacles':
                watch.pubs[topic].publish(sphere_markers([], goal_msg.header.stamp,
                                                         replace=True))
            check_alive()
            log(f'[fuzz] {topic}: {sent} sent in {time.monotonic() - t0:.1f} s')
        # the nodes' own counts: diagnostics sent a period (1 s) after the campaign, when
        # the callbacks have caught up with what was sent
        t_end = time.monotonic()
        if not wait_until(lambda: watch.diagnostics_after(t_end + 1.0), 15.0):
            result.problems.append('not every node published /diagnostics after the campaign')
        for sub in result.subscriptions:
            result.refused[(sub.node, sub.topic)] = watch.refused(sub.node, sub.what)
        check_alive()
        _answers(nodes, watch, result, t_end, log)
        _watchdog_and_restarts(nodes, watch, result, input_timeout, watchdog_period, log)
        check_alive()
        left = watch.wait_checked(CHECK_TIMEOUT)
        if left:
            result.problems.append(f'{left} outputs were not checked within '
                                   f'{CHECK_TIMEOUT:g} s')
        for topic, publishers in OUTPUTS.items():
            for node in publishers:
                result.nodes[node].non_finite += watch.bad[topic]['non-finite']
                result.nodes[node].out_of_limit += watch.bad[topic]['out of limit']
            if watch.bad[topic]['non-finite'] or watch.bad[topic]['out of limit']:
                result.problems.append(f'bad numbers on {topic}: {watch.bad[topic]}')
        result.watched = dict(watch.watched)
        for sub in result.subscriptions:
            if result.refused[(sub.node, sub.topic)] is None:
                result.problems.append(f'{sub.node} reported no count of {sub.what}')
        for name, ok in result.answers.items():
            if not ok:
                result.problems.append(f'no answer to valid input: {name}')
        return result
    finally:
        result.duration = time.monotonic() - start
        watch.close()
        nodes.stop()


def _answers(nodes, watch: Watch, result: CampaignResult, t_end: float,
             log: Callable[[str], None]) -> None:
    """Check that each node answers valid input after the campaign (bounded waits)."""
    result.answers['simulator frames'] = wait_until(
        lambda: len(watch.since('trunk/joint_states_true', t_end)) >= 10, 20.0)
    # the world back at its start: the campaign's valid commands and goals can leave the
    # robot where no camera sees a section end (seen once: the tip's four markers hidden
    # from all four cameras), and then no estimate can come and no command move it
    log(f'[fuzz] the simulator restarted (the robot back at its start) from the true q '
        f'{_true_q(watch)}')
    nodes.restart('simulator', signal.SIGTERM)
    t_world = time.monotonic()

    def estimates():
        return watch.since('trunk/joint_states', t_world)

    result.answers['estimator estimates'] = wait_until(lambda: len(estimates()) >= 5, 60.0)
    if result.answers['estimator estimates']:
        # a robot moved home in one frame leaves the estimator's prior behind: it is
        # found again by a re-acquisition (the count is of the whole campaign)
        t = time.monotonic() - t_world
        with watch.lock:
            said = watch.diagnostics.get(diagnostic_names.ESTIMATOR, {})
            again = said.get(diagnostic_names.EST_REACQUISITIONS, '?')
        log(f'[fuzz] the estimator answered {t:.1f} s after the restart '
            f'(re-acquisitions so far: {again})')

    def answered(topic: str) -> bool:
        stamps = {s for _, (s, _) in estimates()}
        return any(s in stamps for _, (s, _) in watch.since(topic, t_end))

    result.answers['controller commands'] = wait_until(
        lambda: answered('trunk/velocity_command'), 20.0)
    result.answers['shape_publisher markers'] = wait_until(lambda: answered('trunk/markers'), 20.0)
    if not result.answers['estimator estimates']:
        result.problems.append('the estimator answered no image: ' + _why_no_estimate(watch))


def _true_q(watch: Watch) -> str:
    """Return the last true joints the watch received, as text."""
    with watch.lock:
        truth = watch.events['trunk/joint_states_true'][-1:]
    return np.array2string(truth[0][1][1], precision=3) if truth else 'none received'


def _why_no_estimate(watch: Watch) -> str:
    """Tell what the estimator and the simulator last reported, and the true joints."""
    d = diagnostic_names
    with watch.lock:
        est = dict(watch.diagnostics.get(d.ESTIMATOR, {}))
        sim = dict(watch.diagnostics.get(d.SIMULATOR, {}))
    said = {k: v for k, v in est.items()
            if k.startswith('no estimate') or k.startswith('cold starts')
            or k in (d.STATUS, d.EST_REACQUISITIONS)}
    return (f'its last diagnostics {said or "none"}; the simulator draws '
            f'{sim.get("obstacles", "?")} obstacles; the true q {_true_q(watch)}')


def _watchdog_and_restarts(nodes, watch: Watch, result: CampaignResult, input_timeout: float,
                           watchdog_period: float, log: Callable[[str], None]) -> None:
    """Kill the estimator (the watchdog must fire), restart it and the controller, timed."""
    def watchdog_commands(t0: float) -> List[float]:
        # zero commands that answer no estimate: the watchdog's (stamped with its clock)
        stamps = {s for _, (s, _) in watch.since('trunk/joint_states', t0 - 10.0)}
        return [t for t, (s, v) in watch.since('trunk/velocity_command', t0)
                if v is not None and v.size and not np.any(v) and s not in stamps]

    killed = time.monotonic()
    nodes.stop_child('shape_estimator', first_signal=signal.SIGKILL)
    if wait_until(lambda: watchdog_commands(killed) != [], 5.0):
        first = min(watchdog_commands(killed))
        before = [t for t, _ in watch.since('trunk/joint_states', killed - 10.0) if t < first]
        if before:
            result.watchdog_delay = first - max(before)
    if result.watchdog_delay is None or result.watchdog_delay > result.watchdog_bound:
        result.nodes['controller'].watchdog_failures += 1
        result.problems.append(f'watchdog: first zero command {_s(result.watchdog_delay)} '
                               f'after the last estimate (bound {result.watchdog_bound:.3f} s)')
    log(f'[fuzz] watchdog: {_s(result.watchdog_delay)}')
    # restart the estimator: time to its first estimate
    t0 = time.monotonic()
    nodes.start(['shape_estimator'])
    if wait_until(lambda: watch.since('trunk/joint_states', t0) != [], 60.0):
        result.restart_estimator = watch.since('trunk/joint_states', t0)[0][0] - t0
    else:
        result.problems.append('the restarted estimator published no estimate in 60 s')
    # restart the controller: time to its first command answering an estimate
    nodes.stop_child('controller', first_signal=signal.SIGKILL)
    t0 = time.monotonic()
    nodes.start(['controller'])

    def first_answer() -> Optional[float]:
        stamps = {s for _, (s, _) in watch.since('trunk/joint_states', t0 - 1.0)}
        times = [t for t, (s, _) in watch.since('trunk/velocity_command', t0) if s in stamps]
        return min(times) if times else None

    if wait_until(lambda: first_answer() is not None, 60.0):
        result.restart_controller = first_answer() - t0
    else:
        result.problems.append('the restarted controller answered no estimate in 60 s')
    log(f'[fuzz] restart: estimator {_s(result.restart_estimator)}, controller '
        f'{_s(result.restart_controller)}')


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the campaign; print the table; exit 1 when anything was found wrong."""
    from trunk_system.workspace import workspace_root

    p = argparse.ArgumentParser(prog='src/fuzz_nodes.py',
                                description=__doc__.split('\n\n')[0].strip())
    p.add_argument('--per-topic', type=int, default=2000,
                   help='malformed messages per fuzzed topic (default 2000)')
    p.add_argument('--rate', type=float, default=500.0,
                   help='messages per second, one topic at a time (default 500)')
    p.add_argument('--seed', type=int, default=0, help='seed of the messages')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID (default: a random one in 101..200)')
    p.add_argument('--params', default=None, help='parameters file of the nodes')
    p.add_argument('--out', default=None, help='log folder (default: log/fuzz)')
    p.add_argument('--verbose', action='store_true', help='print progress')
    args = p.parse_args(argv)
    if args.per_topic < 1 or not args.rate > 0:
        p.error('--per-topic must be >= 1 and --rate > 0')
    import random
    domain = args.domain_id if args.domain_id is not None else random.randint(101, 200)
    out = args.out or os.path.join(workspace_root(), 'log', 'fuzz')
    log = (lambda text: print(text, file=sys.stderr, flush=True)) if args.verbose else \
        (lambda text: None)
    result = run_campaign(out, domain, args.per_topic, args.rate, args.seed, args.params,
                          log=log)
    print(f'{args.per_topic} malformed messages per topic at {args.rate:g}/s, seed '
          f'{args.seed}; nodes as the README starts them (simulator real time at '
          f'{FRAME_RATE:g} Hz):\n')
    print(result.table())
    return 0 if result.ok else 1


if __name__ == '__main__':
    sys.exit(main())
