"""
Benchmark the recorder: 256 x 256 mono8 images at 955 Hz into a bag, nothing lost.

One process (this one) publishes sensor_msgs/Image on /camera/image_raw at --rate Hz
(Image.data filled from bytes) for --seconds; the recorder (trunk_tools.recorder) runs
in another process. At the end it prints: published, received and written by the
recorder, messages in the bag (from its metadata), the achieved publishing rate and
the recorder's CPU (% of one core, from /proc over the publishing window).

    python src/bench_record.py [--seconds 10] [--rate 955] [--qos sensor|reliable]
                               [--repeat N]

Run it after `source src/bootstrap.sh` (trunk_tools installed).
"""

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import Reader
from sensor_msgs.msg import Image
from trunk_system.proc_stats import cpu_seconds
from trunk_tools.dds import apply_dds_environment

TOPIC = '/camera/image_raw'


def run_once(seconds: float, rate: float, qos_name: str, workdir: str) -> dict:
    """Publish for ``seconds`` at ``rate`` with the recorder running; return figures."""
    bag = os.path.join(workdir, f'bench_{time.monotonic_ns()}')
    rec = subprocess.Popen([sys.executable, '-m', 'trunk_tools.recorder', '-o', bag, TOPIC],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    context = Context()
    rclpy.init(context=context)
    node = Node('bench_image_publisher', context=context)
    qos = (qos_profile_sensor_data if qos_name == 'sensor'
           else QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    pub = node.create_publisher(Image, TOPIC, qos)
    try:
        deadline = time.monotonic() + 20.0
        while pub.get_subscription_count() < 1:
            if time.monotonic() > deadline or rec.poll() is not None:
                raise RuntimeError('the recorder did not subscribe:\n' + rec.stdout.read())
            time.sleep(0.01)
        time.sleep(0.5)  # let the recorder's matching settle (not part of the figures)
        rng = np.random.default_rng(0)
        frame = rng.integers(0, 256, (256, 256), dtype=np.uint8)
        msg = Image(height=256, width=256, encoding='mono8', is_bigendian=0, step=256)
        msg.header.frame_id = 'trunk_camera_optical'
        period = 1.0 / rate
        n = int(round(seconds * rate))
        cpu0 = cpu_seconds(rec.pid)
        t0 = time.monotonic()
        for i in range(n):
            due = t0 + i * period
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            frame[0, :4] = np.frombuffer(np.uint32(i).tobytes(), np.uint8)
            now = time.time_ns()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
            msg.data = frame.tobytes()
            pub.publish(msg)
        t1 = time.monotonic()
        time.sleep(0.5)  # the last messages in flight
        cpu1 = cpu_seconds(rec.pid)
        rec.send_signal(signal.SIGINT)
        out, _ = rec.communicate(timeout=60)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        if rec.poll() is None:
            rec.kill()
    counts = None
    for line in out.splitlines():
        if line.startswith('counts: '):
            counts = json.loads(line[len('counts: '):])[TOPIC]
    if counts is None:
        raise RuntimeError('the recorder printed no counts:\n' + out)
    with Reader(bag) as reader:
        in_bag = reader.message_count
        size = sum(os.path.getsize(os.path.join(bag, f)) for f in os.listdir(bag))
    shutil.rmtree(bag, ignore_errors=True)
    return {'published': n, 'received': counts['received'], 'written': counts['written'],
            'in_bag': in_bag, 'rate_hz': n / (t1 - t0),
            'recorder_cpu_percent': 100.0 * (cpu1 - cpu0) / (t1 - t0 + 0.5),
            'bag_mb': size / 1e6}


def main() -> int:
    """Run the benchmark and print the figures (medians over --repeat runs)."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--seconds', type=float, default=10.0)
    p.add_argument('--rate', type=float, default=955.0)
    p.add_argument('--qos', choices=['sensor', 'reliable'], default='sensor',
                   help='publisher QoS: sensor data (best effort) or reliable depth 10')
    p.add_argument('--repeat', type=int, default=1)
    p.add_argument('--workdir', default=None, help='where the bags go (default: a tmp dir)')
    p.add_argument('--default-dds', action='store_true',
                   help="this publisher with Fast DDS's default profile (0.5 MiB "
                   "shared-memory segment) instead of the workspace's")
    args = p.parse_args()
    if args.default_dds:
        os.environ.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    else:
        apply_dds_environment()
    workdir = args.workdir or tempfile.mkdtemp(prefix='bench_record_')
    runs = []
    for k in range(args.repeat):
        r = run_once(args.seconds, args.rate, args.qos, workdir)
        runs.append(r)
        print(f'run {k + 1}: published {r["published"]}, recorder received {r["received"]}, '
              f'written {r["written"]}, in bag {r["in_bag"]}, lost '
              f'{r["published"] - r["in_bag"]}, rate {r["rate_hz"]:.1f} Hz, recorder CPU '
              f'{r["recorder_cpu_percent"]:.0f} % of a core, bag {r["bag_mb"]:.0f} MB',
              flush=True)
    if args.repeat > 1:
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        print(f'median of {args.repeat}: published {med["published"]:.0f}, written '
              f'{med["written"]:.0f}, lost {med["published"] - med["in_bag"]:.0f}, rate '
              f'{med["rate_hz"]:.1f} Hz, recorder CPU {med["recorder_cpu_percent"]:.0f} %')
    if not args.workdir:
        shutil.rmtree(workdir, ignore_errors=True)
    lost = sum(r['published'] - r['in_bag'] for r in runs)
    print(f'qos {args.qos}: {"nothing lost" if lost == 0 else f"{lost} messages lost"}')
    return 0 if lost == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
