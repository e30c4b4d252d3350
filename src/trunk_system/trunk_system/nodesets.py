"""
Node sets for a real setup: the stand-in for launch files.

Usage::

    src/run_nodes real [--one-process] [--params YAML] [--remap FROM:=TO ...] [--out DIR]
    src/run_nodes estimator [...]
    src/run_nodes sim [...]        # the simulator alone, for a controller elsewhere
    src/run_nodes vision-host [--sim] [--lockstep] [--transport udp] [...]   # machine 1
    src/run_nodes control-host [--lockstep] [--transport udp] [...]          # machine 2

- ``real``: the shape estimator and the controller, against a real camera driver's
  ``camera/image_raw`` + ``camera/camera_info`` and a robot that takes
  ``trunk/velocity_command`` (remap them to your drivers' topics with --remap); with
  ``--one-process`` the two as one process (``estimator_controller``, README "Real
  time"), which hands the estimates and commands over in memory;
- ``estimator``: the shape estimator alone (shape sensing only);
- ``sim``: the simulator alone (real-time clock).
- ``vision-host``: the machine by the cameras: the shape estimator, on a camera
  driver's topics, or with ``--sim`` beside the simulator (which plays camera and
  robot, and takes the commands from the control host);
- ``control-host``: the machine of the robot's I/O: the controller, whose
  ``trunk/velocity_command`` goes to the robot's driver (or to the simulator on the
  vision host).

Each host set is started on its own machine with the same parameters file; the two
find each other over the network (README, "Two machines"): they use the UDP-only DDS
profile (``--transport udp``, the default of these two sets) and
ROS_AUTOMATIC_DISCOVERY_RANGE from ``--discovery-range`` (default SUBNET).
``--lockstep`` on both hosts runs the simulator's lockstep across them: the simulator
publishes /clock and every other node uses sim time (use_sim_time), so /clock
crosses the network.

Runs in the foreground until Ctrl-C (or SIGTERM), which stops every node; a node that
dies stops the set and reports its name, exit code and the tail of its log. Every
node gets the same --remap arguments (``--ros-args -r`` applies a remap only where the
node uses that topic).
"""

import argparse
import os
import sys
import time

from typing import List, Mapping, Optional, Sequence

from trunk_kinematics.affinity import available_cpus, cpus_left
from trunk_system.workspace import workspace_root
from trunk_tools.launch import Launcher, NodeSet, Reason

SIMULATOR = ('simulator', 'trunk_sim', 'simulator')
ESTIMATOR = ('shape_estimator', 'trunk_vision', 'shape_estimator')
CONTROLLER = ('controller', 'trunk_controller', 'controller')
ESTIMATOR_CONTROLLER = ('estimator_controller', 'trunk_system', 'estimator_controller')
"""The shape estimator and the controller in one process (trunk_system.composed)."""
SETS = {
    'real': [ESTIMATOR, CONTROLLER],
    'estimator': [ESTIMATOR],
    'sim': [SIMULATOR],
    'vision-host': [ESTIMATOR],       # + SIMULATOR with sim=True
    'control-host': [CONTROLLER],
}
HOST_SETS = ('vision-host', 'control-host')
"""The sets of the two-machine split: UDP transport and SUBNET discovery by default."""
DISCOVERY_RANGES = ('SUBNET', 'LOCALHOST', 'OFF', 'SYSTEM_DEFAULT')


ESTIMATOR_CPUS_HELP = (
    "CPUs for the shape estimator's process (its cpu_affinity parameter): 'auto' (the "
    'default) gives it the last CPU this machine lets it use, and the simulator the '
    'others, when there are two or more (a core reserved for the estimator: README, '
    "\"The closed loop in real time\"); 'none' leaves every process to the system; or a "
    'comma-separated list of CPU numbers.')


def estimator_cpus(choice: str) -> List[int]:
    """
    Return the CPUs of an --estimator-cpus choice (ESTIMATOR_CPUS_HELP); [] for none.

    Raises ValueError for a list that is not of CPU numbers.
    """
    if choice == 'none':
        return []
    if choice == 'auto':
        cpus = available_cpus()
        return cpus[-1:] if len(cpus) >= 2 else []
    try:
        cpus = sorted({int(c) for c in choice.split(',')})
    except ValueError:
        raise ValueError(f"--estimator-cpus: 'auto', 'none' or CPU numbers, not {choice!r}") \
            from None
    if not cpus or min(cpus) < 0:
        raise ValueError(f'--estimator-cpus: CPU numbers are 0 or more, not {choice!r}')
    return cpus


def other_cpus(estimator: Sequence[int]) -> List[int]:
    """Return the CPUs this process may use but ``estimator``'s ([] when none is pinned)."""
    if not estimator:
        return []
    return cpus_left(estimator)


def add_estimator_and_controller(nodes: NodeSet, params_file: str,
                                 estimator: Optional[Mapping[str, object]] = None,
                                 controller: Optional[Mapping[str, object]] = None,
                                 one_process: bool = False, **kwargs) -> List[str]:
    """
    Add the shape estimator and the controller to ``nodes``; return the children's names.

    Two children (shape_estimator, controller), or with ``one_process`` one
    (estimator_controller), which gets both parameter maps as ``-p``: each node takes
    the names it declares, and a name both declare goes to both (``controller``'s value
    when the two maps differ). ``kwargs`` go to every ``add_node`` (remaps, env, prefix).
    """
    if one_process:
        child, package, executable = ESTIMATOR_CONTROLLER
        values = dict(estimator or {}, **(controller or {}))
        nodes.add_node(child, package, executable, params_file=params_file,
                       parameters=values or None, **kwargs)
        return [child]
    for (child, package, executable), values in ((ESTIMATOR, estimator),
                                                 (CONTROLLER, controller)):
        nodes.add_node(child, package, executable, params_file=params_file,
                       parameters=values or None, **kwargs)
    return [ESTIMATOR[0], CONTROLLER[0]]


def build(name: str, params: str, remaps: Mapping[str, str], out: str,
          parameters: Optional[Mapping[str, object]] = None, sim: bool = False,
          lockstep: bool = False, transport: Optional[str] = None,
          discovery_range: Optional[str] = None, prefix: Sequence[str] = (),
          nodes: Optional[NodeSet] = None, domain_id: Optional[int] = None,
          node_parameters: Optional[Mapping[str, Mapping[str, object]]] = None,
          one_process: bool = False) -> NodeSet:
    """
    Return the NodeSet ``name`` (not started), or add its nodes to ``nodes``.

    Parameters
    ----------
    name : str
        A key of SETS.
    params : str
        The parameters file of every node.
    remaps : mapping
        Topic remaps of every node.
    out : str
        Log folder (of a new set).
    parameters : mapping, optional
        Parameters of every node (each must declare them: the nodes refuse names they
        do not know).
    node_parameters : mapping child name -> mapping, optional
        Parameters of one node of the set (e.g. the simulator's frame_rate).
    sim : bool
        vision-host: run the simulator beside the estimator.
    lockstep : bool
        The simulator in lockstep (it publishes /clock), every other node on sim time.
    transport : str, optional
        'shm' or 'udp' (default: udp for the host sets, else $TRUNK_DDS_TRANSPORT).
    discovery_range : str, optional
        ROS_AUTOMATIC_DISCOVERY_RANGE of the children (default: SUBNET for the host
        sets, else the environment's or LOCALHOST).
    prefix : sequence of str
        Command prefix of every node (e.g. ``ip netns exec NAME``).
    nodes : NodeSet, optional
        Add to this set instead of making one (out, transport, domain_id unused).
    domain_id : int, optional
        ROS_DOMAIN_ID of a new set (default: the environment's).
    one_process : bool
        real: the estimator and the controller in one process (estimator_controller;
        ``node_parameters`` of shape_estimator and controller both go to it).

    """
    host = name in HOST_SETS
    if sim and name != 'vision-host':
        raise ValueError(f'sim applies to vision-host only, not {name!r}')
    if discovery_range is None and host:
        discovery_range = 'SUBNET'
    if discovery_range is not None and discovery_range not in DISCOVERY_RANGES:
        raise ValueError(f'discovery range {discovery_range!r}: one of {DISCOVERY_RANGES}')
    if nodes is None:
        nodes = NodeSet(out, domain_id=domain_id, localhost=not host,
                        transport=transport or ('udp' if host else None))
    env = {} if discovery_range is None else {'ROS_AUTOMATIC_DISCOVERY_RANGE': discovery_range}
    if one_process and name != 'real':
        raise ValueError(f'one_process applies to real only, not {name!r}')

    def values_of(child: str) -> dict:
        values = dict(parameters or {})
        values.update((node_parameters or {}).get(child, {}))
        if lockstep and child == 'simulator':
            values['clock_mode'] = 'lockstep'
        elif lockstep:
            values['use_sim_time'] = True
        return values

    members = ([SIMULATOR] if sim else []) + SETS[name]
    if one_process:
        add_estimator_and_controller(nodes, params, values_of(ESTIMATOR[0]),
                                     values_of(CONTROLLER[0]), one_process=True,
                                     remaps=remaps, env=env, prefix=prefix)
        members = [m for m in members if m not in (ESTIMATOR, CONTROLLER)]
    for child, package, executable in members:
        nodes.add_node(child, package, executable, params_file=params, remaps=remaps,
                       parameters=values_of(child) or None, env=env, prefix=prefix)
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
    p.add_argument('--param', action='append', default=[], metavar='[NODE/]NAME:=VALUE',
                   help='a parameter (YAML value syntax), repeatable: of every node of the '
                   'set, or with NODE/ (simulator/, shape_estimator/, controller/) of one')
    p.add_argument('--out', default=None, help='log folder (default: log/nodes/<set>)')
    p.add_argument('--sim', action='store_true',
                   help='vision-host: run the simulator (camera and robot) beside it')
    p.add_argument('--lockstep', action='store_true',
                   help='the simulator in lockstep publishing /clock, the other nodes on '
                   'sim time (give it on both hosts)')
    p.add_argument('--one-process', action='store_true',
                   help='real: the estimator and the controller in one process '
                   '(estimator_controller: the estimates and commands between them handed '
                   'over in memory, still published)')
    p.add_argument('--transport', choices=['shm', 'udp'], default=None,
                   help='Fast DDS profile: shm (one host) or udp (hosts on a network; '
                   'the default of vision-host and control-host)')
    p.add_argument('--discovery-range', choices=DISCOVERY_RANGES, default=None,
                   help='ROS_AUTOMATIC_DISCOVERY_RANGE of the nodes (default: SUBNET for '
                   "vision-host and control-host, else the environment's)")
    args = p.parse_args(argv)
    if args.sim and args.set != 'vision-host':
        p.error('--sim applies to vision-host only')
    if args.one_process and args.set != 'real':
        p.error('--one-process applies to real only')
    remaps = {}
    for r in args.remap:
        if ':=' not in r:
            p.error(f'--remap takes FROM:=TO, got {r!r}')
        src, dst = r.split(':=', 1)
        remaps[src] = dst
    import yaml
    parameters, per_node = {}, {}
    for item in args.param:
        if ':=' not in item:
            p.error(f'--param takes [NODE/]NAME:=VALUE, got {item!r}')
        key, value = item.split(':=', 1)
        child, _, name = key.rpartition('/')
        (per_node.setdefault(child, {}) if child else parameters)[name] = yaml.safe_load(value)
    params = os.path.abspath(args.params or default_config_path())
    out = args.out or os.path.join(workspace_root(), 'log', 'nodes', args.set)
    nodes = build(args.set, params, remaps, out, parameters or None, sim=args.sim,
                  lockstep=args.lockstep, transport=args.transport,
                  discovery_range=args.discovery_range, node_parameters=per_node,
                  one_process=args.one_process)
    unknown = set(per_node) - set(nodes.children) - (
        {ESTIMATOR[0], CONTROLLER[0]} if args.one_process else set())
    if unknown:
        p.error(f'--param for {sorted(unknown)}: not a node of {args.set} '
                f'({", ".join(nodes.children)})')
    names = ', '.join(nodes.children)
    env = nodes.base_env
    print(f'[run_nodes] {args.set}: {names}; ROS_DOMAIN_ID={env.get("ROS_DOMAIN_ID", "0")}, '
          f'transport {env["TRUNK_DDS_TRANSPORT"]}; logs in {out}; Ctrl-C stops', flush=True)
    start = time.monotonic()
    outcome = Launcher(nodes).run()
    print(f'[run_nodes] {outcome.describe()} ({time.monotonic() - start:.1f} s)', flush=True)
    if outcome.reason == Reason.CHILD_EXITED:
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
