"""
Shared pieces of the recorder and the player: types, QoS, message definitions.

- ``message_class('sensor_msgs/msg/Image')`` imports the generated Python class (what
  rosidl_runtime_py.utilities.get_message does; that package is not in the wheels).
- ``qos_to_bag`` / ``qos_from_bag`` convert between rclpy's QoSProfile and rosbags'
  ``Qos`` (the entries of a topic's ``offered_qos_profiles`` in metadata.yaml).
- ``MessageDefinitions`` gives the ``ros2msg`` definition text and the RIHS01 hash of
  a type for the bag's schema records: from rosbags' Jazzy type store, and for any
  other type from the ``.msg`` files its package installs (ament index ``share/``).
"""

import importlib
import os
import re
import signal
import threading
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

from rclpy.duration import Duration
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

_TYPE_NAME = re.compile(r'^([A-Za-z_][\w]*)/(msg|srv|action)/([A-Za-z_]\w*)$')
_NS_PER_S = 1_000_000_000
# rosbag2 writes an infinite duration as the largest int64 nanoseconds.
_INFINITE_NS = 2 ** 63 - 1


def start_cli_context(prog: str, ros_args: Sequence[str]):
    """
    Set up a command-line tool's ROS context: a stop event, DDS settings, rclpy init.

    SIGINT and SIGTERM set the returned event (rclpy's own handlers are off, so the
    tool decides how to stop and can close its bag); the workspace's DDS environment
    is applied; ``ros_args`` (the --ros-args part) go to rclpy. Returns
    ``(stop_event, context)``; the caller shuts the context down.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from .dds import dds_environment

    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    os.environ.update(dds_environment(localhost=False))
    context = Context()
    rclpy.init(args=[prog] + list(ros_args), context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    return stop, context


def split_ros_args(argv: Sequence[str]) -> Tuple[List[str], List[str]]:
    """
    Split a command line into (own arguments, ``--ros-args ... [--]`` sections).

    Unlike rclpy's remove_ros_args, 'a:=b' outside --ros-args stays an own argument
    (the player's --remap FROM:=TO).
    """
    own: List[str] = []
    ros: List[str] = []
    inside = False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
            ros.append(arg)
        elif inside and arg == '--':
            inside = False
            ros.append(arg)
        elif inside:
            ros.append(arg)
        else:
            own.append(arg)
    return own, ros


def split_type_name(type_name: str) -> Tuple[str, str, str]:
    """Return (package, kind, name) of 'pkg/msg/Name' (also accepts 'pkg/Name')."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    m = _TYPE_NAME.match('/'.join(parts))
    if m is None:
        raise ValueError(f'not a ROS interface type name: {type_name!r}')
    return m.group(1), m.group(2), m.group(3)


def message_class(type_name: str):
    """Import and return the Python class of a message type ('pkg/msg/Name')."""
    package, kind, name = split_type_name(type_name)
    module = importlib.import_module(f'{package}.{kind}')
    try:
        return getattr(module, name)
    except AttributeError:
        raise ValueError(f'no message type {name} in {package}.{kind}') from None


def _duration_to_time(d: Duration) -> QosTime:
    ns = int(d.nanoseconds)
    if ns >= _INFINITE_NS:
        ns = _INFINITE_NS
    return QosTime(ns // _NS_PER_S, ns % _NS_PER_S)


def _time_to_duration(t: QosTime) -> Duration:
    ns = int(t.sec) * _NS_PER_S + int(t.nsec)
    return Duration(nanoseconds=min(ns, _INFINITE_NS))


def _by_name(enum_to, value, default):
    try:
        return enum_to[value.name]
    except KeyError:
        return default


def qos_to_bag(profile: QoSProfile) -> Qos:
    """Convert an rclpy QoSProfile into a rosbags Qos (a metadata.yaml entry)."""
    return Qos(
        history=_by_name(QosHistory, profile.history, QosHistory.UNKNOWN),
        depth=int(profile.depth),
        reliability=_by_name(QosReliability, profile.reliability, QosReliability.UNKNOWN),
        durability=_by_name(QosDurability, profile.durability, QosDurability.UNKNOWN),
        deadline=_duration_to_time(profile.deadline),
        lifespan=_duration_to_time(profile.lifespan),
        liveliness=_by_name(QosLiveliness, profile.liveliness, QosLiveliness.UNKNOWN),
        liveliness_lease_duration=_duration_to_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def qos_from_bag(qos: Qos, default_depth: int = 10) -> QoSProfile:
    """Convert a rosbags Qos back into an rclpy QoSProfile for a publisher."""
    # Discovery does not carry the history: recorded profiles say 'unknown', depth 0.
    history = _by_name(HistoryPolicy, qos.history, HistoryPolicy.KEEP_LAST)
    depth = int(qos.depth)
    if history in (HistoryPolicy.UNKNOWN, HistoryPolicy.SYSTEM_DEFAULT) or depth <= 0:
        history, depth = HistoryPolicy.KEEP_LAST, max(depth, default_depth)
    reliability = _by_name(ReliabilityPolicy, qos.reliability, ReliabilityPolicy.RELIABLE)
    if reliability == ReliabilityPolicy.UNKNOWN:
        reliability = ReliabilityPolicy.RELIABLE
    durability = _by_name(DurabilityPolicy, qos.durability, DurabilityPolicy.VOLATILE)
    if durability == DurabilityPolicy.UNKNOWN:
        durability = DurabilityPolicy.VOLATILE
    liveliness = _by_name(LivelinessPolicy, qos.liveliness, LivelinessPolicy.AUTOMATIC)
    if liveliness == LivelinessPolicy.UNKNOWN:
        liveliness = LivelinessPolicy.AUTOMATIC
    kwargs = {'history': history, 'depth': depth,
              'reliability': reliability, 'durability': durability,
              'liveliness': liveliness,
              'avoid_ros_namespace_conventions': bool(qos.avoid_ros_namespace_conventions)}
    for field in ('deadline', 'lifespan', 'liveliness_lease_duration'):
        t = getattr(qos, field)
        if (int(t.sec), int(t.nsec)) != (0, 0):
            kwargs[field] = _time_to_duration(t)
    return QoSProfile(**kwargs)


def adapt_qos(offered: Iterable[QoSProfile], depth: int) -> QoSProfile:
    """
    Return the subscription QoS that matches every offered publisher QoS.

    As rosbag2 does: reliable only when every publisher is reliable, transient local
    only when every publisher is; keep-last with ``depth`` (deep, so that a stall of
    the recorder does not lose messages).
    """
    offered = list(offered)
    reliable = bool(offered) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                    else DurabilityPolicy.VOLATILE))


def type_hash_string(type_hash) -> Optional[str]:
    """Return 'RIHS01_<hex>' of an rclpy TypeHash (None when unset)."""
    if type_hash is None or getattr(type_hash, 'version', -1) != 1:
        return None
    return 'RIHS01_' + bytes(type_hash.value).hex()


def _find_interface_file(package: str, kind: str, name: str) -> Optional[str]:
    """Return the path of share/<package>/<kind>/<name>.msg, or None."""
    candidates: List[str] = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(get_package_share_directory(package))
    except Exception:  # noqa: B902 - not in the ament index: try the module's prefix
        pass
    try:
        module = importlib.import_module(package)
        site = os.path.dirname(os.path.dirname(os.path.abspath(module.__file__)))
        # <prefix>/lib/pythonX.Y/site-packages/<package> -> <prefix>/share/<package>
        prefix = os.path.dirname(os.path.dirname(os.path.dirname(site)))
        candidates.append(os.path.join(prefix, 'share', package))
    except Exception:  # noqa: B902 - best effort
        pass
    for share in candidates:
        path = os.path.join(share, kind, name + '.msg')
        if os.path.isfile(path):
            return path
    return None


class MessageDefinitions:
    """The definitions (ros2msg text) and RIHS01 hashes of message types."""

    def __init__(self) -> None:
        """Start from rosbags' ROS 2 Jazzy type store."""
        self.typestore = get_typestore(Stores.ROS2_JAZZY)

    def _ensure(self, type_name: str, seen: Optional[set] = None) -> None:
        if type_name in self.typestore.fielddefs:
            return
        seen = set() if seen is None else seen
        if type_name in seen:
            return
        seen.add(type_name)
        package, kind, name = split_type_name(type_name)
        path = _find_interface_file(package, kind, name)
        if path is None:
            raise ValueError(f'no definition found for {type_name} (share/{package}/'
                             f'{kind}/{name}.msg is not installed)')
        with open(path, encoding='utf-8') as f:
            types: Dict = get_types_from_msg(f.read(), f'{package}/{kind}/{name}')
        # Register the dependencies first (the nested types of the fields).
        for _, fields in types.values():
            for _, field in fields:
                for dep in re.findall(r'[A-Za-z_]\w*/msg/[A-Za-z_]\w*', repr(field)):
                    if dep != type_name:
                        self._ensure(dep, seen)
        self.typestore.register(types)

    def definition(self, type_name: str) -> Tuple[str, str]:
        """Return (msgdef text, 'RIHS01_...') of a message type, for a bag connection."""
        package, kind, name = split_type_name(type_name)
        full = f'{package}/{kind}/{name}'
        self._ensure(full)
        msgdef, _ = self.typestore.generate_msgdef(full, ros_version=2)
        return msgdef, self.typestore.hash_rihs01(full)
