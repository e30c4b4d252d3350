"""
ROS adapters shared by every node of the workspace (messages <-> numpy, parameters).

This is the one module of trunk_kinematics that imports rclpy and message types; the
cores never import it. Nodes of the other packages use it so that they declare the
shared robot description, check JointStates and count bad input the same way.
"""

from contextlib import ExitStack
from dataclasses import dataclass
import enum
import math
import os
import struct
import sys
import time
from typing import (Any, Callable, Collection, Dict, Iterable, List, Optional, Sequence,
                    Tuple)

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray, PoseStamped
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from sensor_msgs.msg import JointState
import yaml

from .config import (describe_shared, robot_values, RobotConfig,
                     shared_parameter_names)
from .params import ParamError, ParamSpec, ParamTable, ParamType
from .transforms import quaternion_from_matrix

BASE_FRAME = 'trunk_base'
CAMERA_FRAME = 'trunk_camera_optical'

SENSOR_QOS = qos_profile_sensor_data
"""Images: best effort, keep last 5 (REP 2003)."""
RELIABLE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          history=HistoryPolicy.KEEP_LAST)
"""Commands and state: reliable, depth 10."""
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         history=HistoryPolicy.KEEP_LAST)
"""One-shot data (goal, obstacles, camera_info of a still setup): transient local."""


# ------------------------------------------------------------------ parameters
def describe(description: str, read_only: bool = False,
             range_min: Optional[float] = None, range_max: Optional[float] = None,
             ) -> ParameterDescriptor:
    """Make a ParameterDescriptor with a description (give units) and optional range."""
    d = ParameterDescriptor(description=description, read_only=read_only)
    if range_min is not None and range_max is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(range_min),
                                                     to_value=float(range_max))]
    return d


def declare_robot_parameters(node: Node) -> RobotConfig:
    """
    Declare the shared robot, markers and cameras parameters (read-only); return them.

    The values come whole from the node's parameters file when it describes a robot,
    else from the installed default file (config.robot_values); every name used is
    declared read-only with its value, so ``ros2 param`` shows the description.

    Raises
    ------
    ConfigError
        Naming the parameter, when the description is missing a value or inconsistent:
        a node must not start on a bad configuration.

    """
    overrides = {name: p.value for name, p in
                 getattr(node, '_parameter_overrides', {}).items()}
    values = robot_values(overrides)
    config = RobotConfig.from_parameters(values)
    for name in shared_parameter_names(values):
        value = values[name]
        if isinstance(value, (tuple, list)) and value and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            # a YAML list that mixes 0 and 0.5 is a list of doubles to ROS
            if any(isinstance(v, float) for v in value):
                value = [float(v) for v in value]
        if isinstance(value, tuple):
            value = list(value)
        node.declare_parameter(name, value, describe(describe_shared(name),
                                                     read_only=True))
    return config


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """
    Return the ParameterDescriptor of a spec: description, read_only, range, dynamic.

    Dynamic typing lets a value of another type (a YAML ``2`` for a float, a string
    for a number) reach ``ParamTable.check``, which coerces or refuses it by name,
    instead of an rclpy type exception.
    """
    d = ParameterDescriptor(description=spec.description, read_only=spec.read_only,
                            dynamic_typing=True)
    if spec.range is not None and not spec.type.is_list:
        lo, hi = spec.range
        if spec.type is ParamType.INT:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        elif spec.type is ParamType.FLOAT:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
    if spec.choices is not None:
        d.additional_constraints = 'one of ' + ', '.join(str(c) for c in spec.choices)
    return d


def _full_name(namespace: str, name: str) -> str:
    return f'{namespace}.{name}' if namespace else name


def declare_table(node: Node, table: ParamTable, namespace: str = '') -> Dict[str, Any]:
    """
    Declare every parameter of a table and return the start values, coerced and checked.

    Parameters
    ----------
    node : Node
        The node that declares.
    table : ParamTable
        Its parameters; every spec must have a default.
    namespace : str
        Prefix of the names (``cam0`` declares ``cam0.fx``); the returned dict is keyed
        by the table's own names.

    Raises
    ------
    ParamError
        Naming the parameter, when a start value (from --params-file or -p) is refused.

    """
    values: Dict[str, Any] = {}
    for spec in table:
        full = _full_name(namespace, spec.name)
        if spec.default is None:
            raise ParamError(full, 'the table gives no default (the node must supply one)')
        default = list(spec.default) if isinstance(spec.default, tuple) else spec.default
        # the start value is checked before rclpy sees it, so that the reason is ours
        # (rclpy's range check would otherwise answer first, e.g. for a NaN)
        start = _overrides(node).get(full)
        if start is not None:
            _, reason = table.check(spec.name, start.value)
            if reason:
                raise ParamError(full, reason)
        try:
            node.declare_parameter(full, default, _descriptor(spec))
        except InvalidParameterValueException as err:
            # rclpy's own range check of a scalar start value
            raise ParamError(full, ' '.join(str(err).split())) from None
        value, reason = table.check(spec.name, node.get_parameter(full).value)
        if reason:
            raise ParamError(full, reason)
        values[spec.name] = value
    return values


def watch_table(node: Node, table: ParamTable, apply: Callable[[Dict[str, Any]], None],
                namespace: str = '',
                validate: Optional[Callable[[Dict[str, Any]], Optional[str]]] = None
                ) -> None:
    """
    Validate changes of a table's parameters on set, and apply them after set.

    The on-set callback only validates: each changed value goes through
    ``ParamTable.check`` and, when given, ``validate(changes)`` (rules across
    parameters, or ones that need the node's robot) returns the reason a change
    is refused or None; nothing is changed there. The post-set callback calls
    ``apply(changed)`` with the coerced values of the accepted change, keyed by the
    table's names, so that the node reconfigures its core without rebuilding it.
    Call it after ``declare_table`` (declaring would call the callbacks).
    """
    prefix = f'{namespace}.' if namespace else ''

    def own(params: List[Parameter]) -> Dict[str, Parameter]:
        out = {}
        for p in params:
            name = p.name[len(prefix):] if p.name.startswith(prefix) else None
            if name is not None and name in table:
                out[name] = p
        return out

    def on_set(params: List[Parameter]) -> SetParametersResult:
        changes = {}
        for name, p in own(params).items():
            value, reason = table.check(name, p.value)
            if reason:
                return SetParametersResult(successful=False, reason=f'{p.name}: {reason}')
            changes[name] = value
        if changes and validate is not None:
            reason = validate(changes)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def post_set(params: List[Parameter]) -> None:
        changes = {name: table.check(name, p.value)[0] for name, p in own(params).items()}
        if changes:
            apply(changes)

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


def _overrides(node: Node) -> Dict[str, Parameter]:
    """Return the node's start values: files, -p and parameter_overrides, merged."""
    # rclpy keeps them in this attribute and has no public accessor for them
    return getattr(node, '_parameter_overrides', None) or {}


# names rclpy itself reads from the overrides without declaring them all
_ROS_PREFIXES = ('qos_overrides.',)


def refuse_unknown_parameters(node: Node, allowed_prefixes: Sequence[str] = (),
                              allowed_names: Collection[str] = ()) -> None:
    """
    Refuse, by name, start values that the node has not declared (a misspelt name).

    Call it at the end of the node's ``__init__``: every name given to the node (its
    own section and the ``/**`` section of the parameters file, ``-p``, or
    ``parameter_overrides``) must be one it declared, one of ``allowed_names`` (those
    of another node of the same process: ``-p`` gives a name to every node of a
    process), or start with one of ``allowed_prefixes`` (names the node reads later
    or leaves to others).

    Raises
    ------
    ParamError
        Naming the first unknown parameter (sorted), and how many there are.

    """
    overrides = _overrides(node)
    prefixes = tuple(allowed_prefixes) + _ROS_PREFIXES
    allowed = frozenset(allowed_names)
    unknown = sorted(name for name in overrides if not node.has_parameter(name)
                     and name not in allowed and not name.startswith(prefixes))
    if unknown:
        more = f' (and {len(unknown) - 1} more: {", ".join(unknown[1:])})' \
            if len(unknown) > 1 else ''
        raise ParamError(unknown[0], f'unknown to node {node.get_name()}{more}')


# ------------------------------------------------------------------ messages
class JointStateProblem(enum.Enum):
    """Why a JointState was refused (None of these: accepted)."""

    WRONG_NAMES = 'wrong joint names'
    WRONG_LENGTH = 'wrong number of values'
    NOT_FINITE = 'non-finite value'


def joint_state_vector(msg: JointState, names: Sequence[str], field: str = 'position'
                       ) -> Tuple[Optional[np.ndarray], Optional[JointStateProblem]]:
    """
    Return ``msg.<field>`` ordered as ``names``, or the reason it is refused.

    Names may come in any order (they are matched); an empty name list is accepted
    when the length matches (q's order assumed).
    """
    values = list(getattr(msg, field))
    n = len(names)
    if len(values) != n:
        return None, JointStateProblem.WRONG_LENGTH
    if len(msg.name) == 0:
        vec = np.asarray(values, dtype=float)
    else:
        if len(msg.name) != n or set(msg.name) != set(names):
            return None, JointStateProblem.WRONG_NAMES
        index = {name: i for i, name in enumerate(msg.name)}
        vec = np.array([values[index[name]] for name in names], dtype=float)
    return checked_vector(vec, n)


def clock_ns(clock) -> int:
    """
    Return an rclpy Clock's time in integer nanoseconds (``clock.now().nanoseconds``).

    Without the Time object ``now()`` builds and checks: 1.4 us against 3.3 here, for
    the reads a node makes at the camera's rate (a stamp's check, a command's age).
    """
    handle = clock.handle
    with handle:
        return handle.get_now().nanoseconds


def time_msg(ns: int) -> TimeMsg:
    """Return the builtin_interfaces Time of ``ns`` nanoseconds (>= 0)."""
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def checked_vector(values, n: int
                   ) -> Tuple[Optional[np.ndarray], Optional[JointStateProblem]]:
    """
    Return ``values`` as a float vector of length ``n``, or the reason it is refused.

    The checks of ``joint_state_vector`` on a vector without a message: the path of a
    q or q dot handed over between nodes of one process.
    """
    vec = np.asarray(values, dtype=float)
    if vec.shape != (n,):
        return None, JointStateProblem.WRONG_LENGTH
    # the array's own all(): np.all() adds two Python calls (a few us each at the
    # camera's rate, where this runs twice a frame set)
    if not np.isfinite(vec).all():
        return None, JointStateProblem.NOT_FINITE
    return vec, None


def make_joint_state(names: Sequence[str], stamp: TimeMsg, frame_id: str = BASE_FRAME,
                     position: Optional[np.ndarray] = None,
                     velocity: Optional[np.ndarray] = None) -> JointState:
    """Make a JointState with the given names and position and/or velocity."""
    msg = JointState()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.name = list(names)
    if position is not None:
        msg.position = [float(v) for v in position]
    if velocity is not None:
        msg.velocity = [float(v) for v in velocity]
    return msg


def same_serialized(raw: bytes, msg) -> bool:
    """
    Tell whether ``raw`` is a serialization of ``msg``: rclpy's length, the same fields.

    Not a comparison of bytes: CDR's alignment padding is not initialised by rclpy's
    serializer, so two serializations of one message can differ there.
    """
    from rclpy.serialization import deserialize_message, serialize_message

    return len(raw) == len(serialize_message(msg)) and \
        deserialize_message(raw, type(msg)) == msg


class JointStateEncoder:
    """
    Serialize JointStates of fixed names straight to CDR bytes, for Publisher.publish.

    Building a JointState and letting rclpy convert it costs about 100 us per message
    on this project's machines, a share of a frame at 955 Hz that the estimator, the
    controller and the simulator each pay per frame. Only the stamp and the values
    change from one message to the next, so the rest of the bytes are taken once from
    rclpy's own serialization of a sample (with ``position`` and/or ``velocity`` of
    len(names) values, no effort), and ``encode`` packs the stamp and the values
    into them. The construction checks a second sample against rclpy's bytes
    (``same_serialized``), and raises RuntimeError where they differ.
    """

    def __init__(self, names: Sequence[str], frame_id: str = BASE_FRAME,
                 position: bool = False, velocity: bool = False) -> None:
        from rclpy.serialization import serialize_message

        if not (position or velocity):
            raise ValueError('a JointStateEncoder encodes position, velocity or both')
        self.names = list(names)
        self.frame_id = frame_id
        self.position, self.velocity = bool(position), bool(velocity)
        n = len(self.names)
        # distinct values whose bytes occur once in the sample
        fields = {f: 1.0e6 + 0.123456789 * (k + 1) + 17.0 * np.arange(n)
                  for k, f in enumerate(('position', 'velocity')) if getattr(self, f)}
        raw = serialize_message(self._message(TimeMsg(sec=1, nanosec=2), fields))
        self._order = '<' if raw[1] == 1 else '>'
        self._values = struct.Struct(f'{self._order}{n}d')
        self._dtype = np.dtype(f'{self._order}f8')
        self._given = tuple(k for k, f in enumerate(('position', 'velocity'))
                            if getattr(self, f))        # encode's arguments to pack
        # the constant pieces between the stamp and each field's doubles
        self._pieces: List[bytes] = []
        at = 12
        for f, v in fields.items():
            where = raw.find(self._values.pack(*v), at)
            if where < 0 or raw.find(self._values.pack(*v), where + 1) >= 0:
                raise RuntimeError(f'JointStateEncoder: the {f} values are not found once')
            self._pieces.append(raw[at:where])
            at = where + self._values.size
        self._pieces.append(raw[at:])
        self._head = raw[:4]
        check = {f: np.linspace(-3.0, 2.0, n) * (k + 1) for k, f in enumerate(fields)}
        stamp = TimeMsg(sec=1797000000, nanosec=123456789)
        if not same_serialized(self.encode(stamp, **check), self._message(stamp, check)):
            raise RuntimeError("JointStateEncoder: the bytes differ from rclpy's")

    def _message(self, stamp: TimeMsg, fields) -> JointState:
        return make_joint_state(self.names, stamp, self.frame_id, position=fields.get('position'),
                                velocity=fields.get('velocity'))

    def encode(self, stamp: TimeMsg, position: Optional[Sequence[float]] = None,
               velocity: Optional[Sequence[float]] = None) -> bytes:
        """Return the serialized JointState of this stamp and these values (len(names))."""
        parts = [self._head, stamp_bytes(self._head, stamp)]
        given = (position, velocity)
        values = [given[k] for k in self._given]
        if any(v is None for v in values) or sum(v is not None for v in given) != len(values):
            raise ValueError('encode takes exactly the fields the encoder was made for')
        n = len(self.names)
        for piece, v in zip(self._pieces, values):
            parts.append(piece)
            # an array's own bytes as doubles: the same as the pack, a microsecond less
            # (the encoders run twice a frame set at the camera's rate)
            if isinstance(v, np.ndarray) and v.shape == (n,):
                parts.append(v.astype(self._dtype, copy=False).tobytes())
            else:
                parts.append(self._values.pack(*v))
        parts.append(self._pieces[-1])
        return b''.join(parts)


_U32_LE = struct.Struct('<I')
_STAMP_LE = struct.Struct('<iI')
_JOINT_STATE_FIELDS = ('position', 'velocity', 'effort')
_JOINT_STATE_SLACK = 12


class JointStateDecoder:
    """
    Read the stamp and one field of serialized JointStates, as ``joint_state_vector`` does.

    The input side of ``JointStateEncoder``: rclpy's conversion of a JointState into
    Python objects and ``joint_state_vector``'s checks cost a node 30-40 us per message
    on this project's machines, and the simulator, the estimator and the controller
    each take one per frame. ``decode`` reads the common message straight from its
    bytes: little-endian CDR with these names in this order. The stamp is read from
    the header, the frame_id is skipped, each name is compared with its bytes, and the
    field is read as doubles. Anything else (other names, another order, no names,
    big-endian, bytes that do not parse to their end) goes through rclpy's
    deserialisation and ``joint_state_vector``, so that the answer is theirs.
    """

    def __init__(self, names: Sequence[str], field: str = 'position') -> None:
        if field not in _JOINT_STATE_FIELDS:
            raise ValueError(f'field must be one of {_JOINT_STATE_FIELDS}, got {field!r}')
        self.names = list(names)
        self.field = field
        self._field_index = _JOINT_STATE_FIELDS.index(field)
        self._name_bytes = [name.encode('utf-8') + b'\0' for name in self.names]

    def decode(self, raw: bytes
               ) -> Tuple[TimeMsg, Optional[np.ndarray], Optional[JointStateProblem]]:
        """
        Return (stamp, values ordered as names, None) or (stamp, None, the reason refused).

        Raises what ``rclpy.serialization.deserialize_message`` raises for bytes that are
        not a JointState.
        """
        parsed = self._parse(raw)
        if parsed is None:
            from rclpy.serialization import deserialize_message

            msg = deserialize_message(raw, JointState)
            values, problem = joint_state_vector(msg, self.names, self.field)
            return msg.header.stamp, values, problem
        sec, nanosec, values = parsed
        values, problem = checked_vector(values, len(self.names))
        return TimeMsg(sec=sec, nanosec=nanosec), values, problem

    def _parse(self, raw: bytes) -> Optional[Tuple[int, int, np.ndarray]]:
        """Return (sec, nanosec, the field's values) of the common message, else None."""
        # CDR (XCDR1) little-endian: a 4-byte encapsulation header (0, 1, options),
        # then the fields, each aligned to its size counted from the end of that header
        if len(raw) < 16 or raw[0] != 0 or raw[1] != 1:
            return None
        try:
            sec, nanosec = _STAMP_LE.unpack_from(raw, 4)
            (size,) = _U32_LE.unpack_from(raw, 12)          # frame_id, with its NUL
            at = 16 + size
            at = (at + 3) & ~3
            (count,) = _U32_LE.unpack_from(raw, at)
            if count != len(self._name_bytes):
                return None
            at += 4
            for name in self._name_bytes:
                at = (at + 3) & ~3
                (size,) = _U32_LE.unpack_from(raw, at)
                end = at + 4 + size
                if raw[at + 4:end] != name:
                    return None
                at = end
            values = None
            for k in range(len(_JOINT_STATE_FIELDS)):
                at = (at + 3) & ~3
                (count,) = _U32_LE.unpack_from(raw, at)
                at += 4
                if count:
                    at = 4 + ((at - 4 + 7) & ~7)            # doubles: 8-aligned
                end = at + 8 * count
                if end > len(raw):
                    return None
                if k == self._field_index:
                    values = np.frombuffer(raw, '<f8', count, at).astype(float)
                at = end
        except struct.error:
            return None
        # the whole message read: rclpy's serialization ends up to 12 bytes after the
        # last field (its size counts an 8-alignment for each empty sequence of
        # doubles), and a length that a bit flip moved mostly shows here
        if not at <= len(raw) <= at + _JOINT_STATE_SLACK:
            return None
        return sec, nanosec, values


def pose_from_matrix(T: np.ndarray) -> Pose:
    """Return the geometry_msgs/Pose of a (4, 4) transform."""
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    x, y, z, w = quaternion_from_matrix(T[:3, :3])
    pose.orientation.x, pose.orientation.y = float(x), float(y)
    pose.orientation.z, pose.orientation.w = float(z), float(w)
    return pose


def pose_stamped(T: np.ndarray, stamp: TimeMsg, frame_id: str = BASE_FRAME) -> PoseStamped:
    """Return the PoseStamped of a (4, 4) transform."""
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.pose = pose_from_matrix(T)
    return msg


def pose_array(frames: Iterable[np.ndarray], stamp: TimeMsg,
               frame_id: str = BASE_FRAME) -> PoseArray:
    """Return the PoseArray of several (4, 4) transforms."""
    msg = PoseArray()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.poses = [pose_from_matrix(T) for T in frames]
    return msg


def stamp_of_raw_header(raw: bytes) -> Tuple[int, int]:
    """Return (sec, nanosec) of a serialized message that starts with a std_msgs/Header."""
    # CDR: 4-byte encapsulation header, then int32 sec, uint32 nanosec.
    little = raw[1] == 1
    return struct.unpack('<iI' if little else '>iI', raw[4:12])


def raw_without_stamp(raw: bytes) -> bytes:
    """
    Return a serialized message that starts with a std_msgs/Header, without its stamp.

    Two messages that differ only in their stamps give the same bytes (e.g. the same
    camera_info with every image).
    """
    return bytes(raw[:4]) + bytes(raw[12:])


_STAMPS = {'<': struct.Struct('<iI'), '>': struct.Struct('>iI')}


def stamp_bytes(raw: bytes, stamp: TimeMsg) -> bytes:
    """
    Return the CDR bytes of ``stamp`` in the byte order of the serialized message ``raw``.

    builtin_interfaces/Time is an int32 sec and a uint32 nanosec; in a message that
    starts with a std_msgs/Header they are bytes 4-12, after the encapsulation header
    (whose second byte says the order: 1 little-endian). The encoders below pack every
    stamp with this.
    """
    return _STAMPS['<' if raw[1] == 1 else '>'].pack(stamp.sec, stamp.nanosec)


def restamped(raw: bytes, stamp: TimeMsg) -> bytes:
    """
    Return a serialized message that starts with a std_msgs/Header, with another stamp.

    A message whose other fields stay (a camera's camera_info) is serialized once and
    restamped for every frame, instead of being converted by rclpy every time.
    """
    return b''.join((raw[:4], stamp_bytes(raw, stamp), raw[12:]))


def stamp_to_seconds(stamp: TimeMsg) -> float:
    """Return a builtin_interfaces/Time as float seconds."""
    return stamp.sec + 1e-9 * stamp.nanosec


# ------------------------------------------------------------------ intake in a thread
class _NotSpun(CallbackGroup):
    """A callback group that no executor runs: its entities are a DirectIntake's."""

    def can_execute(self, entity) -> bool:
        """Never: the executor leaves these entities out of its wait set."""
        return False

    def beginning_execution(self, entity) -> bool:
        """Never begin (no executor ever asks, since can_execute says no)."""
        return False

    def ending_execution(self, entity) -> None:
        """Nothing to end."""


def _never_called(msg) -> None:
    """Do nothing: a DirectIntake's subscriptions are taken, never called back."""


class _IntakeEntry:
    """One subscription of a DirectIntake and how it is taken."""

    __slots__ = ('sub', 'handler', 'with_info', 'poll_period', 'polled_at')

    def __init__(self, sub, handler, with_info: bool, poll_period: float) -> None:
        self.sub, self.handler, self.with_info = sub, handler, with_info
        self.poll_period = poll_period
        self.polled_at = -math.inf


class DirectIntake:
    """
    Subscriptions of a node that a thread of the node's own waits on and takes.

    rclpy's executor rebuilds its wait set in Python for every callback it runs; at a
    camera's rate that costs more of the interpreter than the work itself (py-spy,
    one camera at 955 Hz: 79 % of the shape estimator's GIL samples were in the
    executor). These subscriptions belong to a callback group no executor runs, and
    the thread that calls ``wait`` (the node's worker) blocks in rcl_wait with the
    interpreter released, then takes every message that came and hands each to its
    handler, in that thread. The node's other entities (parameters, services,
    timers) stay with the executor.
    """

    def __init__(self, node: Node) -> None:
        self.node = node
        self.group = _NotSpun()
        self._entries: List[_IntakeEntry] = []
        self._waking: List[Any] = []         # the subscriptions whose messages end a wait
        self._wait_set = None                # (waking count, WaitSet), rebuilt when they change
        self._wake = node.create_guard_condition(_never_called, callback_group=self.group)

    def subscribe(self, msg_type, topic: str, handler: Callable[..., None],
                  qos: QoSProfile, raw: bool = False, with_info: bool = False,
                  wakes: bool = True, poll_period: float = 0.0):
        """
        Subscribe as ``create_subscription``: the messages (or bytes) go to ``handler``.

        With ``with_info`` the handler also takes the message info (a dict with the
        middleware's ``source_timestamp`` and ``received_timestamp``, ns). With
        ``wakes`` False a message does not end a ``wait``: it is taken with those that
        do, or when the wait's time is up (input that is only read when something else
        comes or is due, such as the commands a frame thread applies at its next
        frame: no wake-up of the thread for each); with a ``poll_period`` (s) as well,
        at most once a period (input that comes with every frame and rarely changes,
        such as camera_info: its reader keeps the newest, and the takes and the
        comparison are not paid at every frame). ValueError for a poll period on a
        subscription that wakes (its messages are taken as they come) or below 0.
        """
        poll_period = float(poll_period)
        if poll_period < 0.0 or (wakes and poll_period > 0.0):
            raise ValueError(f'{topic}: a poll period (here {poll_period} s) is >= 0, and '
                             'only for a subscription that does not wake')
        sub = self.node.create_subscription(msg_type, topic, _never_called, qos,
                                            callback_group=self.group, raw=raw)
        entry = _IntakeEntry(sub, handler, bool(with_info), poll_period)
        self._entries = self._entries + [entry]
        if wakes:
            self._waking = self._waking + [sub]
        return sub

    def wake(self) -> None:
        """Make the current (or next) ``wait`` return at once."""
        self._wake.trigger()

    def take(self) -> int:
        """
        Hand the messages that have arrived to their handlers; return how many.

        Every subscription is tried (a camera's image that comes while another's is
        taken belongs to the frame set being gathered), one with a poll period once a
        period.
        """
        n = 0
        now = None
        for entry in self._entries:
            sub = entry.sub
            if entry.poll_period > 0.0:
                now = time.monotonic() if now is None else now
                if now - entry.polled_at < entry.poll_period:
                    continue
                entry.polled_at = now
            while True:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    break
                if entry.with_info:
                    entry.handler(*taken)
                else:
                    entry.handler(taken[0])
                n += 1
        return n

    def wait(self, timeout: float) -> int:
        """
        Wait up to ``timeout`` s for a message that wakes (or ``wake``), then ``take``.

        Returns how many messages were handed over (0 when the time ran out and none
        had come that does not wake). A timeout of 0 only takes: no wait set is built
        (the estimator's worker does so before every frame set).
        """
        if timeout <= 0.0:
            return self.take()
        waking = self._waking
        if self._wait_set is None or self._wait_set[0] != len(waking):
            self._wait_set = (len(waking), _rclpy.WaitSet(
                len(waking), 1, 0, 0, 0, 0, self.node.context.handle))
        wait_set = self._wait_set[1]
        wait_set.clear_entities()
        with ExitStack() as handles:
            for sub in waking:
                handles.enter_context(sub.handle)
                wait_set.add_subscription(sub.handle)
            handles.enter_context(self._wake.handle)
            wait_set.add_guard_condition(self._wake.handle)
            wait_set.wait(max(0, int(timeout * 1e9)))
        return self.take()

    def serve(self, timeout: float, what: str) -> bool:
        """
        ``wait(timeout)`` for a node's thread: errors are logged, not raised.

        Returns False once the node's context is shut down (the thread should end),
        True otherwise; a node stops its thread by its own flag before it is destroyed.
        """
        try:
            self.wait(timeout)
            return True
        except Exception as err:  # noqa: B902 - the node's thread must survive anything
            if not self.node.context.ok():
                return False
            self.node.get_logger().error(f'taking {what} failed: {err}',
                                         throttle_duration_sec=2.0)
            return True


def holding(lock, callback: Callable[..., Any]) -> Callable[..., Any]:
    """Return ``callback`` made to hold ``lock`` while it runs (an executor's callback)."""
    def run(*args):
        with lock:
            return callback(*args)
    return run


# ------------------------------------------------------------------ bad input
@dataclass
class DropCounter:
    """Counts refused input per reason and warns, throttled, through a node's logger."""

    node: Node
    what: str
    throttle_s: float = 2.0

    def __post_init__(self) -> None:
        """Start with no drops."""
        self.counts: Dict[str, int] = {}
        self._last_warn = -math.inf

    @property
    def total(self) -> int:
        """Return the number of drops so far."""
        return sum(self.counts.values())

    def drop(self, reason: str, count: int = 1) -> None:
        """Count ``count`` refused items and warn at most once per ``throttle_s``."""
        self.counts[reason] = self.counts.get(reason, 0) + int(count)
        now = time.monotonic()
        if now - self._last_warn >= self.throttle_s:
            self._last_warn = now
            self.node.get_logger().warning(
                f'dropped {self.what}: {reason} ({self.total} dropped so far)')

    def drop_error(self, err: BaseException) -> None:
        """Count one item whose handling raised ``err``, as ``error <type>: <what>``."""
        self.drop(f'error {type(err).__name__}: {err}')

    def key_values(self) -> List[KeyValue]:
        """Return the counts as diagnostic key/values."""
        out = [KeyValue(key=f'{self.what} dropped', value=str(self.total))]
        out += [KeyValue(key=f'{self.what} dropped ({k})', value=str(v))
                for k, v in sorted(self.counts.items())]
        return out


def diagnostic_array(node: Node, name: str, level: int, message: str,
                     values: Dict[str, object], hardware_id: str = 'trunk',
                     extra: Sequence[KeyValue] = ()) -> DiagnosticArray:
    """Make a DiagnosticArray of one status, values turned to strings."""
    status = DiagnosticStatus(level=bytes([level]) if isinstance(level, int) else level,
                              name=name, message=message, hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    status.values += list(extra)
    msg = DiagnosticArray()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.status = [status]
    return msg


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f'{v:.6g}'
    return str(v)


# ------------------------------------------------------------------ other nodes' parameters
class RemoteParameters:
    """
    Set parameters of another node through its set_parameters service (``ros2 param set``).

    ``request`` never blocks: it returns the call's future, or None while the service is
    not there yet; ``refusals`` reads the reasons out of a done future. The caller's node
    must be spun (an executor, or ``spin_until_future_complete``) for the future to
    complete.
    """

    def __init__(self, node: Node, target: str) -> None:
        self.node = node
        self.target = target if target.startswith('/') else '/' + target
        self.client = node.create_client(SetParameters, f'{self.target}/set_parameters')

    def request(self, parameters: Sequence[Parameter]):
        """Ask for these parameters; return the future of the answer, or None (no service)."""
        if not self.client.service_is_ready():
            return None
        request = SetParameters.Request(parameters=[p.to_parameter_msg() for p in parameters])
        return self.client.call_async(request)

    @staticmethod
    def refusals(future) -> List[str]:
        """Return the reasons of the parameters a done ``request`` future says were refused."""
        return [r.reason or 'refused' for r in future.result().results if not r.successful]

    def destroy(self) -> None:
        """Destroy the service client."""
        self.node.destroy_client(self.client)


# ------------------------------------------------------------------ main()
def _one_line(err: BaseException) -> str:
    """Return an exception as one line (rclpy's messages span several)."""
    text = ' '.join(str(err).split())
    return text if isinstance(err, ParamError) else f'{type(err).__name__}: {text}'


def _params_file_problem(args: Sequence[str]) -> Optional[str]:
    """Return why a --params-file of the command line cannot be read, or None."""
    args = list(args)
    for i, arg in enumerate(args[:-1]):
        if arg != '--params-file':
            continue
        path = args[i + 1]
        if not os.path.isfile(path):
            return f'--params-file {path}: no such file'
        try:
            with open(path, 'r', encoding='utf-8') as stream:
                yaml.safe_load(stream)
        except (OSError, yaml.YAMLError) as err:
            return f'--params-file {path}: {" ".join(str(err).split())}'
    return None


def spin_node(node_factory: Callable[[], Any], args=None, executor_factory=None) -> int:
    """
    Run a node in Jazzy's main() shape: init, spin one executor, clean shutdown.

    ``node_factory`` returns a node, or a sequence of nodes that share the process and
    the executor (it destroys those it made when a later one fails). A bad start is
    reported in one line and the process exits with status 2: a node whose
    construction raises anything (a ParamError naming the parameter, a ValueError of
    a core, rclpy's parameter exceptions), or an rclpy.init that fails (a missing or
    unparsable --params-file). A shutdown (SIGINT, SIGTERM) ends it with status 0,
    also when it races the executor's wait set.
    """
    logger = rclpy.logging.get_logger('trunk')
    problem = _params_file_problem(sys.argv if args is None else args)
    if problem:
        # rcl would log its own line before raising: checked here, the report is one line
        logger.fatal(f'refusing to start: {problem}')
        return 2
    try:
        rclpy.init(args=args)
    except Exception as err:  # noqa: B902 - rcl raises RCLError and others: one line
        logger.fatal(f'refusing to start: {_one_line(err)}')
        return 2
    nodes: List[Node] = []
    code = 0
    try:
        try:
            made = node_factory()
        except Exception as err:  # noqa: B902 - any bad configuration: one line, rc 2
            logger.fatal(f'refusing to start: {_one_line(err)}')
            return 2
        nodes = [made] if isinstance(made, Node) else list(made)
        executor = executor_factory() if executor_factory else SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:
        # the signal handler shuts the context down from another thread: an executor
        # building its wait set just then raises RCLError ('the given context is not
        # valid'), a known race of rclpy (ros2/rclpy#398, ros2/ros2cli#854), not a
        # fault of the node. Seen on SIGTERM after the fuzz campaign.
        if rclpy.ok():
            raise
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


# ------------------------------------------------------------------ RViz markers
def shape_markers(frames: np.ndarray, backbone: np.ndarray, stamp: TimeMsg,
                  markers, body_radius: float = 0.03,
                  obstacles: Sequence[Tuple[np.ndarray, float]] = (),
                  frame_id: str = BASE_FRAME, ns: str = 'trunk'):
    """
    Make a MarkerArray of the backbone (LINE_STRIP), the markers (CUBEs) and obstacles.

    ``frames`` (N+1, 4, 4) section end frames; ``backbone`` (M, 3) points; ``markers``
    the robot's MarkerSet (a thin white CUBE per ArUco marker at its pose, id = its
    ArUco id); ``obstacles`` (centre (3,), radius) pairs.
    """
    from geometry_msgs.msg import Point
    from visualization_msgs.msg import Marker, MarkerArray

    out = MarkerArray()
    line = Marker()
    line.header.stamp = stamp
    line.header.frame_id = frame_id
    line.ns = ns + '/backbone'
    line.id = 0
    line.type = Marker.LINE_STRIP
    line.action = Marker.ADD
    line.pose.orientation.w = 1.0
    line.scale.x = 2.0 * float(body_radius)
    line.color.r, line.color.g, line.color.b, line.color.a = 0.8, 0.5, 0.3, 1.0
    line.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in backbone]
    out.markers.append(line)
    for m in markers:
        plate = Marker()
        plate.header = line.header
        plate.ns = ns + '/markers'
        plate.id = int(m.id)
        plate.type = Marker.CUBE
        plate.action = Marker.ADD
        plate.pose = pose_from_matrix(frames[m.section] @ m.T_end_marker)
        plate.scale.x = plate.scale.y = float(m.size)
        plate.scale.z = 0.004
        plate.color.r = plate.color.g = plate.color.b = 0.95
        plate.color.a = 1.0
        out.markers.append(plate)
    out.markers += sphere_markers(obstacles, stamp, frame_id, ns + '/obstacles').markers
    return out


def sphere_markers(obstacles: Sequence[Tuple[np.ndarray, float]], stamp: TimeMsg,
                   frame_id: str = BASE_FRAME, ns: str = 'trunk/obstacles',
                   replace: bool = False):
    """
    Make a MarkerArray of SPHERE markers, one per (centre (3,), radius) obstacle.

    With ``replace`` a DELETEALL marker comes first, so that a receiver drops the
    obstacles it had (spheres_from_markers honours it).
    """
    from visualization_msgs.msg import Marker, MarkerArray

    out = MarkerArray()
    if replace:
        clear = Marker()
        clear.header.stamp = stamp
        clear.header.frame_id = frame_id
        clear.ns = ns
        clear.action = Marker.DELETEALL
        out.markers.append(clear)
    for i, (centre, radius) in enumerate(obstacles):
        sphere = Marker()
        sphere.header.stamp = stamp
        sphere.header.frame_id = frame_id
        sphere.ns = ns
        sphere.id = i
        sphere.type = Marker.SPHERE
        sphere.action = Marker.ADD
        sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z = (
            float(v) for v in centre)
        sphere.pose.orientation.w = 1.0
        sphere.scale.x = sphere.scale.y = sphere.scale.z = 2.0 * float(radius)
        sphere.color.r, sphere.color.a = 0.9, 0.6
        out.markers.append(sphere)
    return out


def spheres_from_markers(msg) -> Tuple[List[Tuple[np.ndarray, float]], int]:
    """
    Return obstacle spheres (centre (3,), radius) of a MarkerArray's SPHERE markers.

    Returns the spheres and how many markers were refused (not a SPHERE, a DELETE, not
    finite, or axes of unequal size: the largest is used then and counted as refused
    only when non-positive). A DELETEALL marker clears what came before it.
    """
    from visualization_msgs.msg import Marker

    spheres: List[Tuple[np.ndarray, float]] = []
    refused = 0
    for m in msg.markers:
        if m.action == Marker.DELETEALL:
            spheres = []
            continue
        if m.action != Marker.ADD or m.type != Marker.SPHERE:
            refused += 1
            continue
        centre = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
        radius = 0.5 * max(m.scale.x, m.scale.y, m.scale.z)
        if not (np.all(np.isfinite(centre)) and math.isfinite(radius) and radius > 0.0):
            refused += 1
            continue
        spheres.append((centre, float(radius)))
    return spheres, refused
