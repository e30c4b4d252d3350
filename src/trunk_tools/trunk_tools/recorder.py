"""
trunk_recorder: record topics into a rosbag2 bag (what ``ros2 bag record`` does).

Usage::

    src/trunk_record -o BAG [TOPIC ...] [--all] [--exclude REGEX] [--duration S]
                     [--depth N] [--ros-args ...]

The bag is Jazzy's default format: MCAP storage, metadata version 9, each topic's
offered QoS profiles (those of its publishers when it was subscribed) in metadata.yaml
and in the MCAP channel metadata. Messages are taken raw (serialized CDR, never
decoded) and stamped with their receive time (system clock), as rosbag2 does. The executor callback
only queues the bytes; one writer thread writes them, so the subscriptions are drained
at the rate they arrive (keeps up with 256 x 256 mono8 images at 955 Hz).

Topics are subscribed when they appear (polled with get_topic_names_and_types) with
a QoS matching their publishers (reliable / transient local only if all publishers
are) and a deep keep-last history. SIGINT, SIGTERM or the end of ``--duration``
stop it; the bag is closed properly and the per-topic counts (received, written) are
printed.
"""

import argparse
import functools
import json
import queue
import re
import sys
import threading
import time
from typing import Dict, List, Optional, Sequence

import rclpy
from rclpy.node import Node
from rosbags.rosbag2 import StoragePlugin, Writer

from .bagio import (adapt_qos, message_class, MessageDefinitions, qos_to_bag,
                    split_ros_args, start_cli_context, type_hash_string)

BAG_VERSION = 9


def _absolute(topic: str) -> str:
    return topic if topic.startswith('/') else '/' + topic


class _Topic:
    """One recorded topic: its connection in the bag and its counts."""

    __slots__ = ('name', 'type_name', 'connection', 'subscription', 'received', 'written')

    def __init__(self, name: str, type_name: str, connection) -> None:
        self.name = name
        self.type_name = type_name
        self.connection = connection
        self.subscription = None
        self.received = 0
        self.written = 0


class Recorder(Node):
    """A node that writes the raw messages of the selected topics into a bag."""

    def __init__(self, bag_path: str, topics: Sequence[str] = (), all_topics: bool = False,
                 exclude: Optional[str] = None, depth: int = 1000,
                 discovery_period: float = 0.1, **kwargs) -> None:
        """Open the bag and start discovering the topics to record."""
        super().__init__('trunk_recorder', **kwargs)
        if not topics and not all_topics:
            raise ValueError('give topics to record, or --all')
        self.wanted = [_absolute(t) for t in topics]
        self.all_topics = all_topics
        self.exclude = re.compile(exclude) if exclude else None
        self.depth = int(depth)
        self.bag_path = bag_path
        self.definitions = MessageDefinitions()
        self.topics: Dict[str, _Topic] = {}
        self._refused: Dict[str, str] = {}
        self._queue: 'queue.SimpleQueue' = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.writer = Writer(bag_path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self._closed = False
        self._thread = threading.Thread(target=self._write_loop, name='bag_writer',
                                        daemon=True)
        self._thread.start()
        self.discover()
        self._timer = self.create_timer(discovery_period, self.discover)
        self.get_logger().info(
            f'recording into {bag_path}: '
            f'{"all topics" if all_topics else ", ".join(self.wanted)}')

    # --- discovery -------------------------------------------------------------------

    def _selected(self, name: str) -> bool:
        if self.all_topics:
            return self.exclude is None or not self.exclude.search(name)
        return name in self.wanted

    def discover(self) -> None:
        """Subscribe to every selected topic that has appeared and has publishers."""
        if self._closed:
            return
        for name, types in self.get_topic_names_and_types():
            if name in self.topics or name in self._refused or not self._selected(name):
                continue
            publishers = self.get_publishers_info_by_topic(name)
            if not publishers:
                continue
            type_name = types[0]
            if len(types) > 1:
                self.get_logger().warning(f'{name} has several types {types}; '
                                          f'recording {type_name}')
            try:
                self._subscribe(name, type_name, publishers)
            except (ImportError, ValueError) as e:
                self._refused[name] = str(e)
                self.get_logger().error(f'cannot record {name} ({type_name}): {e}')

    def _subscribe(self, name: str, type_name: str, publishers) -> None:
        msg_type = message_class(type_name)
        msgdef, rihs01 = self.definitions.definition(type_name)
        offered = [p.qos_profile for p in publishers]
        for p in publishers:
            advertised = type_hash_string(p.topic_type_hash)
            if advertised is not None:
                rihs01 = advertised
                break
        with self._lock:
            connection = self.writer.add_connection(
                name, type_name, msgdef=msgdef, rihs01=rihs01,
                offered_qos_profiles=[qos_to_bag(q) for q in offered])
        topic = _Topic(name, type_name, connection)
        self.topics[name] = topic
        topic.subscription = self.create_subscription(
            msg_type, name, functools.partial(self._on_message, topic),
            adapt_qos(offered, self.depth), raw=True)
        self.get_logger().info(f'subscribed to {name} ({type_name})')

    # --- the hot path ----------------------------------------------------------------

    def _on_message(self, topic: _Topic, data: bytes) -> None:
        # One argument only: rclpy's EventsExecutor (Jazzy) fails on callbacks that take
        # the MessageInfo too, so the receive time is taken here.
        topic.received += 1
        self._queue.put((topic, time.time_ns(), data))

    def _write_loop(self) -> None:
        get = self._queue.get
        while True:
            item = get()
            if item is None:
                return
            topic, stamp, data = item
            with self._lock:
                self.writer.write(topic.connection, stamp, data)
            topic.written += 1

    # --- results and shutdown --------------------------------------------------------

    @property
    def subscribed(self) -> List[str]:
        """Return the names of the topics subscribed so far."""
        return sorted(self.topics)

    def counts(self) -> Dict[str, Dict[str, int]]:
        """Return {topic: {'received': n, 'written': n}}."""
        return {name: {'received': t.received, 'written': t.written}
                for name, t in sorted(self.topics.items())}

    def close(self) -> None:
        """Stop the subscriptions, write what is queued, close the bag (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.destroy_timer(self._timer)
        for topic in self.topics.values():
            if topic.subscription is not None:
                self.destroy_subscription(topic.subscription)
                topic.subscription = None
        self._queue.put(None)
        self._thread.join()
        with self._lock:
            self.writer.close()


def format_counts(counts: Dict[str, Dict[str, int]], types: Dict[str, str]) -> str:
    """Return the closing table of the recorder (one line per topic, then the total)."""
    lines = []
    width = max([len(n) for n in counts] + [5])
    for name, c in counts.items():
        lines.append(f'{name:<{width}}  received {c["received"]:>8}  written '
                     f'{c["written"]:>8}  {types.get(name, "")}')
    rec = sum(c['received'] for c in counts.values())
    wri = sum(c['written'] for c in counts.values())
    lines.append(f'{"total":<{width}}  received {rec:>8}  written {wri:>8}')
    lines.append('counts: ' + json.dumps(counts, sort_keys=True))
    return '\n'.join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='trunk_record', description=__doc__.split('\n\n')[0])
    p.add_argument('topics', nargs='*', help='topics to record')
    p.add_argument('-o', '--output', required=True, help='bag folder to create (must not exist)')
    p.add_argument('-a', '--all', action='store_true', help='record every topic')
    p.add_argument('-e', '--exclude', default=None,
                   help='with --all: regular expression of topics not to record')
    p.add_argument('-d', '--duration', type=float, default=None,
                   help='stop after this many seconds')
    p.add_argument('--depth', type=int, default=1000,
                   help='keep-last depth of the subscriptions (default 1000)')
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Record until SIGINT, SIGTERM or the end of --duration; print the counts."""
    argv = list(sys.argv[1:] if argv is None else argv)
    own, ros_args = split_ros_args(argv)
    args = _parser().parse_args(own)
    stop, context = start_cli_context('trunk_record', ros_args)
    recorder = None
    try:
        try:
            recorder = Recorder(args.output, args.topics, args.all, args.exclude,
                                depth=args.depth, context=context)
        except Exception as e:  # noqa: B902 - a bad start is reported, not a traceback
            print(f'trunk_record: {e}', file=sys.stderr)
            return 2
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor(context=context)
        executor.add_node(recorder)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and context.ok():
            if deadline is not None and time.monotonic() >= deadline:
                break
            executor.spin_once(timeout_sec=0.05)
        # Take what DDS already holds (received, acknowledged, not yet taken).
        drain_deadline = time.monotonic() + 1.0
        last, quiet = -1, 0
        while quiet < 3 and time.monotonic() < drain_deadline and context.ok():
            total = sum(t.received for t in recorder.topics.values())
            quiet = quiet + 1 if total == last else 0
            last = total
            executor.spin_once(timeout_sec=0.01)
        recorder.close()
        types = {n: t.type_name for n, t in recorder.topics.items()}
        print(f'bag {args.output} closed', flush=True)
        print(format_counts(recorder.counts(), types), flush=True)
        executor.remove_node(recorder)
        executor.shutdown()
        return 0
    finally:
        if recorder is not None:
            recorder.close()
            recorder.destroy_node()
        rclpy.try_shutdown(context=context)


if __name__ == '__main__':
    raise SystemExit(main())
