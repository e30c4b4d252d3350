"""
Refresh the README's figures by running the benchmarks and evaluations.

Usage (in the workspace environment: `source src/bootstrap.sh` first)::

    python src/refresh_figures.py            # every benchmark (takes several minutes)
    python src/refresh_figures.py kinematics controller_timing   # some of them
    python src/refresh_figures.py --list

The README is the workspace's (``$TRUNK_WS``, see trunk_system.workspace); the
benchmarks run from there, as the commands shown in the README do.

Each benchmark's printed figures replace the README block between
``<!-- figures:NAME -->`` and ``<!-- /figures:NAME -->``, headed by the command that
made them, the date and the machine, so the README never carries a figure typed by
hand. A benchmark that fails leaves its block as it was and makes the exit status 1.
"""

import argparse
import datetime
import os
import platform
import re
import subprocess
import sys

from trunk_system.bench_loop import ONE_CAMERA_GOAL_Q
from trunk_system.workspace import workspace_root

# name -> (python's arguments, run from the workspace root; what it measures)
BENCHMARKS = {
    'kinematics': (['src/bench_kinematics.py', '--repeat', '2000'],
                   'task pose + Jacobian per call'),
    'sim': (['src/bench_sim.py'], 'render time and the real-time frame rate of the node'),
    'vision_accuracy': (['src/eval_vision.py'], 'shape accuracy on rendered images'),
    'vision_timing': (['src/bench_vision.py'], 'detection + estimate per frame'),
    'controller_eval': (['src/eval_controller.py'], 'convergence on the model alone'),
    'controller_timing': (['src/bench_controller.py'], 'velocity() per call'),
    'record': (['src/bench_record.py'], 'recorder at 955 Hz'),
    'loop': (['src/bench_loop.py', '--duration', '10'], 'the closed loop in real time'),
    'publish': (['src/bench_publish.py'], "publish() of the loop's messages per reader"),
    'fuzz': (['src/fuzz_nodes.py', '--per-topic', '10000'],
             'malformed messages on every subscription of the running nodes'),
    'eval_loop': (['src/eval_loop.py'],
                  'the lockstep closed loop from images, in-process, 50 random goals'),
    'link': (['src/bench_link.py', '--duration', '10'],
             'the closed loop in real time, one host and two hosts over a veth link'),
    'demo': (['-m', 'trunk_system.demo', '--quiet', '--no-images-in-bag'],
             'the main job, lockstep, default scenario'),
    # the default set at the highest rate bench_loop found it fused and commanded at
    # >= 99 % (2026-12-18)
    'demo_realtime': (['-m', 'trunk_system.demo', '--quiet', '--no-images-in-bag',
                       '--mode', 'realtime', '--rate', '200'],
                      'the main job in real time at 200 Hz, default scenario'),
    # the first design's single camera at the paper's 955 Hz, to the goal its flags
    # stay uncovered on the way to
    'demo_one_camera': (['-m', 'trunk_system.demo', '--quiet', '--no-images-in-bag',
                         '--mode', 'realtime', '--rate', '955',
                         '--params', 'trunk_kinematics/config/one_camera.yaml',
                         '--no-obstacles', '--goal-q', *map(str, ONE_CAMERA_GOAL_Q)],
                        'the main job in real time, the single camera at 955 Hz'),
}


def readme_path() -> str:
    """Return the path of the workspace's README.md."""
    return os.path.join(workspace_root(), 'README.md')


def replace_block(text: str, name: str, body: str) -> str:
    """Return ``text`` with the block of ``name`` replaced by ``body``."""
    pattern = re.compile(r'(<!-- figures:%s -->\n).*?(<!-- /figures:%s -->)'
                         % (re.escape(name), re.escape(name)), re.S)
    if not pattern.search(text):
        raise KeyError(f'README has no block <!-- figures:{name} -->')
    return pattern.sub(lambda m: m.group(1) + body.rstrip('\n') + '\n' + m.group(2), text)


def machine() -> str:
    """Describe this machine in a few words."""
    return f'{os.cpu_count()} cores, {platform.machine()}, Python {platform.python_version()}'


def main() -> int:
    """Run the chosen benchmarks and write their output into README.md."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    parser.add_argument('names', nargs='*', help='benchmarks to run (default: all)')
    parser.add_argument('--list', action='store_true', help='list the benchmarks')
    args = parser.parse_args()
    if args.list:
        for name, (cmd, what) in BENCHMARKS.items():
            print(f'{name:20s} {" ".join(cmd):45s} {what}')
        return 0
    names = args.names or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f'unknown benchmark(s): {unknown}; see --list', file=sys.stderr)
        return 2
    root = workspace_root()
    readme = readme_path()
    status = 0
    for name in names:
        cmd, what = BENCHMARKS[name]
        shown = 'python ' + ' '.join(cmd)
        print(f'[refresh_figures] {name}: {shown}', flush=True)
        proc = subprocess.run([sys.executable] + cmd, cwd=root, capture_output=True,
                              text=True)
        if proc.returncode != 0:
            print(proc.stdout[-2000:], proc.stderr[-4000:], sep='\n', file=sys.stderr)
            print(f'[refresh_figures] {name} failed ({proc.returncode}); block kept',
                  file=sys.stderr)
            status = 1
            continue
        print(proc.stdout, flush=True)
        stamp = datetime.date.today().isoformat()
        body = (f'`{shown}` ({what}; {stamp}, {machine()}):\n\n'
                + proc.stdout.strip() + '\n')
        with open(readme, 'r', encoding='utf-8') as f:
            text = f.read()
        try:
            text = replace_block(text, name, body)
        except KeyError as err:
            print(f'[refresh_figures] {err}', file=sys.stderr)
            status = 1
            continue
        with open(readme, 'w', encoding='utf-8') as f:
            f.write(text)
    return status


if __name__ == '__main__':
    sys.exit(main())
