"""
Node sets for a real setup: the stand-in for launch files.

Usage::

    src/run_nodes real [--params YAML] [--remap FROM:=TO ...] [--out DIR]
    src/run_nodes estimator [...]
    src/run_nodes sim [...]        # the simulator alone, for a controller elsewhere

- ``real``: the shape estimator and the controller, against a real camera driver's
  ``camera/image_raw`` + ``camera/camera_info`` and a robot that takes
  ``trunk/velocity_command`` (remap them to your drivers' topics with --remap);
- ``estimator``: the shape estimator alone (shape sensing only);
- ``sim``: the simulator alone (real-time clock).

Runs in the foreground until Ctrl-C (or SIGTERM), which stops every node; a node that
dies stops the set and reports its name, exit code and the tail of its log. Every
node gets the same --remap arguments (``--ros-args -r`` applies a remap only where the
node uses that topic).
"""

import argparse
import os
import sys
import time

from trunk_system.workspace import workspace_root
from trunk_tools.launch import Launcher, NodeSet, Reason

SETS = {
    'real': [('shape_estimator', 'trunk_vision', 'shape_estimator'),
             ('controller', 'trunk_controller', 'controller')],
    'estimator': [('shape_estimator', 'trunk_vision', 'shape_estimator')],
    'sim': [('simulator', 'trunk_sim', 'simulator')],
}


def build(name: str, params: str, remaps: dict, out: str, parameters=None) -> NodeSet:
    """Return the NodeSet ``name`` (not started)."""
    nodes = NodeSet(out)
    for child, package, executable in SETS[name]:
        nodes.add_node(child, package, executable, params_file=params, remaps=remaps,
                       parameters=parameters)
    return nodes


def main(argv=None) -> int:
    """Run a node set in the foreground."""
    from trunk_kinematics import default_config_path

    p = argparse.ArgumentParser(prog='src/run_nodes', description=__doc__.split('\n\n')[0]
                                .strip())
    p.add_argument('set', choices=sorted(SETS), help='which node set')
    p.add_argument('--params', default=None, help='parameters YAML (default: the '
                   'simulated Elephant Trunk; give your robot and camera here)')
    p.add_argument('--remap', action='append', default=[], metavar='FROM:=TO',
                   help='topic remap for every node, repeatable')
    p.add_argument('--param', action='append', default=[], metavar='NAME:=VALUE',
                   help='parameter for every node, repeatable (YAML value syntax)')
    p.add_argument('--out', default=None, help='log folder (default: log/nodes/<set>)')
    args = p.parse_args(argv)
    remaps = {}
    for r in args.remap:
        if ':=' not in r:
            p.error(f'--remap takes FROM:=TO, got {r!r}')
        src, dst = r.split(':=', 1)
        remaps[src] = dst
    parameters = {}
    for item in args.param:
        if ':=' not in item:
            p.error(f'--param takes NAME:=VALUE, got {item!r}')
        import yaml
        key, value = item.split(':=', 1)
        parameters[key] = yaml.safe_load(value)
    params = os.path.abspath(args.params or default_config_path())
    out = args.out or os.path.join(workspace_root(), 'log', 'nodes', args.set)
    nodes = build(args.set, params, remaps, out, parameters or None)
    names = ', '.join(nodes.children)
    print(f'[run_nodes] {args.set}: {names}; logs in {out}; Ctrl-C stops', flush=True)
    start = time.monotonic()
    outcome = Launcher(nodes).run()
    print(f'[run_nodes] {outcome.describe()} ({time.monotonic() - start:.1f} s)', flush=True)
    if outcome.reason == Reason.CHILD_EXITED:
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
