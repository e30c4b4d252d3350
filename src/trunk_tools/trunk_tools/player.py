"""
trunk_player: play a rosbag2 bag back (what ``ros2 bag play`` does).

Usage::

    src/trunk_play BAG [--rate F] [--start-offset S] [--loop] [--topics T ...]
                   [--remap FROM:=TO ...] [--clock [HZ]] [--wait-for-subscribers S]
                   [--delay S] [--ack-timeout S] [--ros-args ...]

The messages are published as the raw bytes stored in the bag (no decoding), in the
order of their bag timestamps and with the recorded spacing divided by ``--rate``.
Each publisher takes the QoS the topic's publishers offered when it was recorded (the
first entry of offered_qos_profiles, keep-last 100 where it gives no history;
reliable depth 100 when the bag gives none).
``--clock`` publishes rosgraph_msgs/Clock on /clock at HZ (default 40) with the bag
time, for nodes run with use_sim_time. SIGINT / SIGTERM stop it.

Before it exits, the player waits (up to ``--ack-timeout`` seconds) until every
subscriber of its reliable publishers has acknowledged every message: a process that
ends right after its last ``publish`` can take messages still in flight with it, which
under load loses the end of the bag.
"""

import argparse
import sys
import threading
import time
from typing import Dict, List, Optional, Sequence

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock

from .bagio import message_class, qos_from_bag, split_ros_args, start_cli_context

DEFAULT_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def _absolute(topic: str) -> str:
    return topic if topic.startswith('/') else '/' + topic


def parse_remaps(remaps: Sequence[str]) -> Dict[str, str]:
    """Return {from: to} (absolute names) of 'from:=to' strings; ValueError if malformed."""
    out = {}
    for r in remaps:
        if ':=' not in r:
            raise ValueError(f'a remap is FROM:=TO, got {r!r}')
        a, b = r.split(':=', 1)
        if not a or not b:
            raise ValueError(f'a remap is FROM:=TO, got {r!r}')
        out[_absolute(a)] = _absolute(b)
    return out


class Player(Node):
    """A node that publishes a bag's messages with their recorded timing."""

    def __init__(self, bag_path: str, topics: Sequence[str] = (),
                 remaps: Optional[Dict[str, str]] = None, clock_hz: Optional[float] = None,
                 **kwargs) -> None:
        """Open the bag and create one publisher per played topic."""
        super().__init__('trunk_player', **kwargs)
        self.bag_path = bag_path
        self.reader = Reader(bag_path)
        self.reader.open()
        wanted = {_absolute(t) for t in topics}
        remaps = remaps or {}
        self.connections = [c for c in self.reader.connections
                            if not wanted or c.topic in wanted]
        missing = wanted - {c.topic for c in self.reader.connections}
        if missing:
            have = ', '.join(sorted(c.topic for c in self.reader.connections))
            self.reader.close()
            raise ValueError(f'not in the bag: {", ".join(sorted(missing))} (it has {have})')
        self.publishers_by_id = {}
        self.published: Dict[str, int] = {}
        by_topic = {}
        for c in self.connections:
            target = remaps.get(c.topic, c.topic)
            if target not in by_topic:
                offered = c.ext.offered_qos_profiles
                # Recorded profiles have no history (discovery does not carry it): keep
                # the last 100, so that a burst can still be repaired (reliable).
                qos = qos_from_bag(offered[0], default_depth=100) if offered else DEFAULT_QOS
                by_topic[target] = self.create_publisher(message_class(c.msgtype), target,
                                                         qos)
                self.published[target] = 0
            self.publishers_by_id[c.id] = (target, by_topic[target])
        self.clock_period = None if not clock_hz else 1.0 / float(clock_hz)
        self.clock_pub = (self.create_publisher(Clock, '/clock', 10)
                          if self.clock_period else None)
        self.start_ns = self.reader.start_time
        self.end_ns = self.reader.end_time

    @property
    def output_topics(self) -> List[str]:
        """Return the names of the topics published (after remapping)."""
        return sorted(self.published)

    def wait_for_subscribers(self, timeout: float, stop: threading.Event) -> bool:
        """Wait (bounded) until every publisher has a subscription; return whether so."""
        deadline = time.monotonic() + timeout
        pubs = {id(p): p for _, p in self.publishers_by_id.values()}.values()
        while time.monotonic() < deadline and not stop.is_set():
            if all(p.get_subscription_count() > 0 for p in pubs):
                return True
            time.sleep(0.01)
        return all(p.get_subscription_count() > 0 for p in pubs)

    def wait_for_acknowledgements(self, timeout: float) -> List[str]:
        """
        Wait (bounded) until every reliable publisher's messages are acknowledged.

        Returns the topics whose subscribers had not acknowledged everything within
        ``timeout`` seconds in all (empty when nothing is left in flight). Best-effort
        publishers have nothing to wait for (rclpy returns at once for them).
        """
        deadline = time.monotonic() + timeout
        pending = []
        publishers = {id(p): (t, p) for t, p in self.publishers_by_id.values()}
        if self.clock_pub is not None:
            publishers[id(self.clock_pub)] = ('/clock', self.clock_pub)
        for topic, pub in sorted(publishers.values(), key=lambda tp: tp[0]):
            left = max(0.0, deadline - time.monotonic())
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                pending.append(topic)
        return pending

    def _publish_clock(self, bag_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
        self.clock_pub.publish(msg)

    def play_once(self, rate: float = 1.0, start_offset: float = 0.0,
                  stop: Optional[threading.Event] = None) -> int:
        """Publish the bag once; return the number of messages published."""
        stop = stop or threading.Event()
        first_ns = self.start_ns + int(start_offset * 1e9)
        wall0 = time.monotonic()
        next_clock = wall0
        count = 0

        def bag_now() -> int:
            return first_ns + int((time.monotonic() - wall0) * rate * 1e9)

        messages = self.reader.messages(connections=self.connections, start=first_ns)
        for connection, stamp, data in messages:
            due = wall0 + (stamp - first_ns) / 1e9 / rate
            while True:
                now = time.monotonic()
                if stop.is_set():
                    return count
                if self.clock_pub is not None and now >= next_clock:
                    self._publish_clock(min(bag_now(), stamp))
                    next_clock += self.clock_period
                    continue
                wait = due - now
                if wait <= 0:
                    break
                if self.clock_pub is not None:
                    wait = min(wait, max(next_clock - now, 0.0))
                time.sleep(min(wait, 0.1))
            target, pub = self.publishers_by_id[connection.id]
            pub.publish(bytes(data))
            self.published[target] += 1
            count += 1
        if self.clock_pub is not None:
            self._publish_clock(max(bag_now(), first_ns) if count == 0 else self.end_ns)
        return count

    def close(self) -> None:
        """Close the bag."""
        self.reader.close()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='trunk_play', description=__doc__.split('\n\n')[0])
    p.add_argument('bag', help='bag folder')
    p.add_argument('-r', '--rate', type=float, default=1.0, help='speed factor (default 1)')
    p.add_argument('--start-offset', type=float, default=0.0,
                   help='skip the first S seconds of the bag')
    p.add_argument('-l', '--loop', action='store_true', help='play again and again')
    p.add_argument('--topics', nargs='+', default=[], help='play only these topics')
    p.add_argument('--remap', '-m', nargs='+', default=[], metavar='FROM:=TO',
                   help='publish topic FROM on TO')
    p.add_argument('--clock', nargs='?', type=float, const=40.0, default=None, metavar='HZ',
                   help='publish /clock at HZ (default 40) with the bag time')
    p.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                   help='first wait up to S seconds until every topic has a subscriber')
    p.add_argument('--delay', type=float, default=0.0,
                   help='wait S seconds before playing (after discovery)')
    p.add_argument('--ack-timeout', type=float, default=10.0, metavar='S',
                   help='at the end, wait up to S seconds until the subscribers of the '
                        'reliable topics have acknowledged every message (default 10)')
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Play the bag; print what was published per topic."""
    argv = list(sys.argv[1:] if argv is None else argv)
    own, ros_args = split_ros_args(argv)
    args = _parser().parse_args(own)
    if args.rate <= 0:
        print('trunk_play: --rate must be > 0', file=sys.stderr)
        return 2
    try:
        remaps = parse_remaps(args.remap)
    except ValueError as e:
        print(f'trunk_play: {e}', file=sys.stderr)
        return 2
    stop, context = start_cli_context('trunk_play', ros_args)
    player = None
    try:
        try:
            player = Player(args.bag, args.topics, remaps, args.clock, context=context)
        except Exception as e:  # noqa: B902 - a bad start is reported, not a traceback
            print(f'trunk_play: {e}', file=sys.stderr)
            return 2
        if args.wait_for_subscribers > 0:
            if not player.wait_for_subscribers(args.wait_for_subscribers, stop):
                print('trunk_play: not every topic has a subscriber; playing anyway',
                      file=sys.stderr, flush=True)
        if args.delay > 0:
            stop.wait(args.delay)
        total = 0
        while not stop.is_set():
            total += player.play_once(args.rate, args.start_offset, stop)
            if not args.loop:
                break
        # Nothing may be left in flight when the process (and its DDS writers) ends.
        pending = player.wait_for_acknowledgements(max(0.0, args.ack_timeout))
        if pending:
            print(f'trunk_play: not acknowledged within {args.ack_timeout:g} s: '
                  f'{", ".join(pending)}', file=sys.stderr, flush=True)
        for topic, n in sorted(player.published.items()):
            print(f'{topic}  published {n}', flush=True)
        print(f'total  published {total}', flush=True)
        return 0
    finally:
        if player is not None:
            player.close()
            player.destroy_node()
        rclpy.try_shutdown(context=context)


if __name__ == '__main__':
    raise SystemExit(main())
