#!/usr/bin/env python3
"""
Benchmark of trunk_sim: render time per frame, and the frame rate the node holds.

    source .venv/bin/activate; python src/bench_sim.py [--seconds 5] [--frames 400]

Prints:
- TrunkCamera.render() time per frame (median, p99) at 256 x 256 and 640 x 480 with
  pixel noise on, over random configurations of the default workspace (and
  render_frame(), which also works out occlusion, at 256 x 256);
- the frame rate the simulator node holds in real time at 955 Hz, with the single
  camera of one_camera.yaml and with the default four: the node runs in a subprocess
  (python -m trunk_sim.simulator_node), this process counts the images it receives
  on the first camera's image_raw and reads the rate the node reports on
  /diagnostics, and the node's CPU per frame (render plus publish, and the rest);
- the lockstep rate: frames per second when a stand-in controller (in this process)
  answers every frame at once;
- the machine's speed before and after (trunk_system.speed_probe).
No asserts: figures only.
"""

import argparse
import subprocess
import sys
import time

import numpy as np
from trunk_kinematics import (default_config_path, diagnostic_names,
                              one_camera_config_path, RobotConfig)
from trunk_sim import TrunkCamera
from trunk_system.speed_probe import probe_line, probe_us


def _stats(times_s):
    t = np.asarray(times_s) * 1e3
    return float(np.median(t)), float(np.quantile(t, 0.99))


def bench_render(frames: int) -> None:
    """Print render times at 256 x 256 and 640 x 480, noise on (OpenCV on one thread)."""
    import cv2
    cv2.setNumThreads(1)  # as the simulator node does
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    rng = np.random.default_rng(0)
    qs = [model.sample_q(rng, bend=cfg.workspace_bend) for _ in range(frames)]
    cam256 = TrunkCamera.from_config(cfg, noise_sigma=2.0, seed=1)
    s = 480.0 / 256.0
    K = np.array(cfg.K, dtype=float)
    K[:2, :2] *= s
    K[0, 2], K[1, 2] = 319.5, 239.5
    cam640 = TrunkCamera(model, K, 640, 480, cfg.R0, cfg.x0, cfg.marker_size,
                         cfg.marker_offset, body_radius=cfg.body_radius, noise_sigma=2.0,
                         seed=1)
    cases = (('render 256x256, noise 2', cam256.render),
             ('render_frame 256x256, noise 2', cam256.render_frame),
             ('render 640x480, noise 2', cam640.render))
    for name, fn in cases:
        for q in qs[:20]:  # warm up (marker patterns, caches)
            fn(q)
        times = []
        for q in qs:
            t0 = time.perf_counter()
            fn(q)
            times.append(time.perf_counter() - t0)
        med, p99 = _stats(times)
        print(f'{name:32s} median {med:6.3f} ms   p99 {p99:6.3f} ms   ({len(qs)} frames)')
    print(f'(the 955 fps camera period is {1e3 / 955.0:.3f} ms)')


def bench_node_realtime(seconds: float, params: str, label: str) -> None:
    """
    Run the node (``params``) in a subprocess at 955 Hz; count the frames it delivers.

    Also the node's CPU per frame it reports (user + system from /proc over the counted
    window, over its frames): rendering, publishing every camera's image and
    camera_info and the true state, and taking the commands.
    """
    from trunk_system.bench_loop import cpu_seconds
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image
    from trunk_kinematics.ros_interface import RELIABLE_QOS, SENSOR_QOS
    from trunk_kinematics.testing import isolate_dds

    domain = isolate_dds()
    cmd = [sys.executable, '-m', 'trunk_sim.simulator_node', '--ros-args',
           '--params-file', params, '-p', 'frame_rate:=955.0',
           '-p', 'pixel_noise:=2.0', '-p', 'diagnostics_period:=1.0']
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    rclpy.init(domain_id=domain)
    node = rclpy.create_node('bench_sim_counter')
    stamps = []
    rates = []
    # the first camera of the description: every camera of a frame set shares its stamp
    first = RobotConfig.from_yaml(params).camera_names[0]
    node.create_subscription(Image, f'{first}/image_raw',
                             lambda m: stamps.append(time.monotonic()), SENSOR_QOS)

    def on_diag(msg):
        for status in msg.status:
            if status.name == diagnostic_names.SIMULATOR:
                for kv in status.values:
                    if kv.key == diagnostic_names.SIM_FRAME_RATE:
                        rates.append(float(kv.value))

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, RELIABLE_QOS)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        deadline = time.monotonic() + 20.0
        while not stamps and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        start = time.monotonic()
        cpu = []                   # (wall, CPU s) of the node after the first second
        while time.monotonic() - start < seconds + 1.0:
            executor.spin_once(timeout_sec=0.01)
            if not cpu and time.monotonic() - start >= 1.0:
                cpu.append((time.monotonic(), cpu_seconds(proc.pid)))
        cpu.append((time.monotonic(), cpu_seconds(proc.pid)))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if len(stamps) < 2:
        print('node real time: no images received')
        return
    t = np.array(stamps)
    t = t[t >= t[0] + 1.0]  # skip the first second
    received = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else float('nan')
    steady = rates[1:] if len(rates) > 2 else rates
    reported = float(np.median(steady)) if steady else float('nan')
    share = (cpu[-1][1] - cpu[0][1]) / max(cpu[-1][0] - cpu[0][0], 1e-9)
    print(f'node real time at 955 Hz, {label}: received {received:7.1f} frames/s over '
          f'{t[-1] - t[0]:.1f} s (best-effort subscriber in another process); node reports '
          f'{reported:7.1f} Hz (median of {len(steady)} diagnostics); its CPU '
          f'{1e3 * share / reported:.3f} ms per frame ({100 * share:.0f} % of a core)')


def bench_lockstep(frames: int) -> None:
    """Run the node in-process in lockstep with an answering stand-in controller."""
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from trunk_kinematics import load_parameters
    from trunk_kinematics.ros_interface import make_joint_state, RELIABLE_QOS
    from trunk_kinematics.testing import RosHarness
    from trunk_sim.simulator_node import TrunkSimulator

    params = dict(load_parameters(), clock_mode='lockstep', lockstep_timeout=0.2)
    with RosHarness() as ros:
        sim = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()]))
        probe = ros.node('bench_controller')
        names = sim.model.joint_names()
        pub = probe.create_publisher(JointState, 'trunk/velocity_command', RELIABLE_QOS)
        qdot = np.full(len(names), 0.01)
        seen = []

        def answer(msg):
            seen.append(time.monotonic())
            pub.publish(make_joint_state(names, msg.header.stamp, velocity=qdot))

        probe.create_subscription(JointState, 'trunk/joint_states_true', answer,
                                  RELIABLE_QOS)
        ros.wait_for_subscribers(pub)
        ros.spin_until(lambda: len(seen) >= frames + 10, timeout=60.0)
        timeouts = sim.counts[diagnostic_names.SIM_LOCKSTEP_TIMEOUTS]
    t = np.array(seen[10:])
    if len(t) > 1:
        rate = (len(t) - 1) / (t[-1] - t[0])
        print(f'node lockstep (in-process stand-in controller): {rate:7.1f} frames/s over '
              f'{len(t)} frames, {timeouts} time-outs')


def main() -> int:
    """Run the benchmarks and print their figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--frames', type=int, default=400, help='frames per render case')
    parser.add_argument('--seconds', type=float, default=5.0, help='real-time run length')
    args = parser.parse_args()
    probe_before = probe_us()
    bench_render(args.frames)
    bench_node_realtime(args.seconds, one_camera_config_path(),
                        'the single camera (one_camera.yaml)')
    bench_node_realtime(args.seconds, default_config_path(), 'the default four cameras')
    bench_lockstep(args.frames)
    print(probe_line(probe_before, probe_us()))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
