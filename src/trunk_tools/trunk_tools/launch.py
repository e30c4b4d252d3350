"""
Process supervision for node sets: the stand-in for launch files (no ROS import).

A ``NodeSet`` starts processes (each with a name, a command, environment overrides
and a log file ``<output>/<name>.log`` holding its stdout and stderr), watches them,
and stops them all: the signal is forwarded to every child's process group, then it
waits with a time-out and escalates (SIGINT -> SIGTERM -> SIGKILL). A child that
exits while the set runs is reported as a ``ChildExit`` (name, exit code, the tail of
its log). ``Launcher`` runs a set in the foreground the way ``ros2 launch`` does:
SIGINT / SIGTERM stop the set, a dying child stops the set, and the reason is
returned::

    nodes = NodeSet('runs/demo', domain_id=42)
    nodes.add_node('simulator', 'trunk_sim', 'simulator',
                   params_file=default_config_path(), parameters={'rate': 955.0})
    nodes.add_node('estimator', 'trunk_vision', 'shape_estimator',
                   params_file=default_config_path())
    nodes.add('recorder', [sys.executable, '-m', 'trunk_tools.recorder', '-o', bag, '--all'])
    outcome = Launcher(nodes).run(until=lambda: converged(), timeout=60.0)
    print(outcome.describe())    # 'until: condition met' / 'child estimator exited ...'

Executables of packages are found through the ament index as ``ros2 run`` does
(``trunk_tools.run.find_executable``); the environment of each child is the
workspace's DDS environment (``trunk_tools.dds``) with the set's ROS_DOMAIN_ID and
transport. A child may have a command prefix that runs it elsewhere, e.g.
``prefix=['ip', 'netns', 'exec', 'vision']`` for a network namespace (``ip netns exec``
execs the command, so signals reach the node itself).
"""

import collections
from dataclasses import dataclass, field
from enum import Enum
import os
import signal
import subprocess
import threading
import time
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Union

from .dds import dds_environment, Transport
from .run import find_executable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGKILL)


def wait_until(condition: Callable[[], bool], timeout: float, period: float = 0.02) -> bool:
    """Poll ``condition()`` until it holds or ``timeout`` s pass; return whether it held."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(period)
    return bool(condition())


def tail(path: str, lines: int = 20) -> str:
    """Return the last ``lines`` lines of a text file ('' if it does not exist)."""
    try:
        with open(path, 'rb') as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 64 * 1024))
            data = f.read().decode('utf-8', errors='replace')
    except OSError:
        return ''
    return '\n'.join(collections.deque(data.splitlines(), maxlen=lines))


def ros_arguments(params_file: Optional[str] = None,
                  parameters: Optional[Mapping[str, object]] = None,
                  remaps: Optional[Mapping[str, str]] = None,
                  node_name: Optional[str] = None,
                  namespace: Optional[str] = None,
                  log_level: Optional[str] = None) -> List[str]:
    """Return ``--ros-args ...`` for a node: params file, -p, -r, name, namespace."""
    out: List[str] = []
    if params_file:
        out += ['--params-file', str(params_file)]
    for name, value in (parameters or {}).items():
        out += ['-p', f'{name}:={_param_text(value)}']
    for a, b in (remaps or {}).items():
        out += ['-r', f'{a}:={b}']
    if node_name:
        out += ['-r', f'__node:={node_name}']
    if namespace:
        out += ['-r', f'__ns:={namespace}']
    if log_level:
        out += ['--log-level', log_level]
    return ['--ros-args'] + out if out else []


def _param_text(value: object) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_param_text(v) for v in value) + ']'
    if isinstance(value, str):
        return value
    return repr(value)


@dataclass
class ChildExit:
    """A child that exited: who, how, and the end of its log."""

    name: str
    returncode: int
    log_path: str
    log_tail: str

    def describe(self) -> str:
        """Return one paragraph: name, exit code (or signal) and the log tail."""
        if self.returncode < 0:
            try:
                how = f'was killed by {signal.Signals(-self.returncode).name}'
            except ValueError:
                how = f'was killed by signal {-self.returncode}'
        else:
            how = f'exited with code {self.returncode}'
        text = f'child {self.name} {how} (log: {self.log_path})'
        if self.log_tail:
            text += '\n--- last lines of its log ---\n' + self.log_tail
        return text


@dataclass
class Child:
    """One process of a set: its command, environment overrides and state."""

    name: str
    command: List[str]
    env: Dict[str, str] = field(default_factory=dict)
    cwd: Optional[str] = None
    required: bool = True
    process: Optional[subprocess.Popen] = None
    log_path: str = ''
    starts: int = 0

    @property
    def pid(self) -> Optional[int]:
        """Return the pid of the running process (None when not started)."""
        return None if self.process is None else self.process.pid

    @property
    def running(self) -> bool:
        """Return whether the process runs."""
        return self.process is not None and self.process.poll() is None

    @property
    def returncode(self) -> Optional[int]:
        """Return the exit code (negative: killed by that signal), None while running."""
        return None if self.process is None else self.process.poll()


class NodeSet:
    """A set of child processes started, watched and stopped together."""

    def __init__(self, output_dir: str, domain_id: Optional[int] = None,
                 env: Optional[Mapping[str, str]] = None, stop_timeout: float = 5.0,
                 localhost: bool = True,
                 transport: Union[Transport, str, None] = None) -> None:
        """
        Prepare an empty set.

        Parameters
        ----------
        output_dir : str
            Folder of the log files (made if missing), one ``<name>.log`` per child.
        domain_id : int, optional
            ROS_DOMAIN_ID of every child (default: the caller's environment's).
        env : mapping, optional
            Base environment of the children (default: os.environ).
        stop_timeout : float
            Seconds to wait after each signal when stopping, before escalating.
        localhost : bool
            Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless the environment has one.
        transport : Transport or 'shm' / 'udp', optional
            Fast DDS profile of the children (default: $TRUNK_DDS_TRANSPORT, else SHM;
            see trunk_tools.dds).

        """
        self.output_dir = os.path.abspath(output_dir)
        os.makedirs(self.output_dir, exist_ok=True)
        self.base_env = dds_environment(env, domain_id, localhost=localhost,
                                        transport=transport)
        self.domain_id = domain_id
        self.stop_timeout = float(stop_timeout)
        self.children: Dict[str, Child] = {}
        self._lock = threading.RLock()
        self._stopping = False

    # --- building the set ------------------------------------------------------------

    def add(self, name: str, command: Sequence[str], env: Optional[Mapping[str, str]] = None,
            cwd: Optional[str] = None, required: bool = True,
            prefix: Sequence[str] = ()) -> Child:
        """
        Add a process: ``command`` (argv list), env overrides (None values unset).

        ``prefix`` goes before the command (e.g. ``['ip', 'netns', 'exec', NAME]``); it
        must exec the command, not fork it, for the stop signals to reach the command.
        """
        if name in self.children:
            raise ValueError(f'a child named {name!r} exists already')
        if not command:
            raise ValueError('empty command')
        child = Child(name, [str(c) for c in list(prefix) + list(command)], dict(env or {}),
                      cwd, required)
        child.log_path = os.path.join(self.output_dir, f'{name}.log')
        self.children[name] = child
        return child

    def add_node(self, name: str, package: str, executable: str,
                 args: Sequence[str] = (), params_file: Optional[str] = None,
                 parameters: Optional[Mapping[str, object]] = None,
                 remaps: Optional[Mapping[str, str]] = None,
                 node_name: Optional[str] = None, namespace: Optional[str] = None,
                 env: Optional[Mapping[str, str]] = None, required: bool = True,
                 prefix: Sequence[str] = ()) -> Child:
        """Add a package's executable (found as ros2 run does) with its --ros-args."""
        path = find_executable(package, executable, self.base_env)
        command = [path] + list(args) + ros_arguments(params_file, parameters, remaps,
                                                      node_name, namespace)
        return self.add(name, command, env=env, required=required, prefix=prefix)

    # --- running ---------------------------------------------------------------------

    def _environment(self, child: Child) -> Dict[str, str]:
        env = dict(self.base_env)
        for k, v in child.env.items():
            if v is None:
                env.pop(k, None)
            else:
                env[k] = str(v)
        env.setdefault('PYTHONUNBUFFERED', '1')
        env.setdefault('RCUTILS_LOGGING_BUFFERED_STREAM', '0')
        return env

    def start(self, names: Optional[Sequence[str]] = None) -> None:
        """Start the children (all, or those named) that are not running."""
        with self._lock:
            self._stopping = False
            for name in (names or list(self.children)):
                child = self.children[name]
                if not child.running:
                    self._spawn(child)

    def _spawn(self, child: Child) -> None:
        mode = 'a' if child.starts else 'w'
        with open(child.log_path, mode) as log:
            if child.starts:
                log.write(f'\n--- restarted ({child.starts}) ---\n')
                log.flush()
            child.process = subprocess.Popen(
                child.command, stdin=subprocess.DEVNULL, stdout=log,
                stderr=subprocess.STDOUT, env=self._environment(child), cwd=child.cwd,
                start_new_session=True)
        child.starts += 1

    def poll(self) -> Optional[ChildExit]:
        """Return the first required child found exited (None if all run)."""
        with self._lock:
            for child in self.children.values():
                if child.required and child.process is not None and not child.running:
                    return ChildExit(child.name, child.returncode, child.log_path,
                                     tail(child.log_path))
        return None

    def wait(self, timeout: Optional[float] = None,
             until: Optional[Callable[[], bool]] = None,
             period: float = 0.05) -> Optional[ChildExit]:
        """
        Wait until a required child exits, ``until()`` holds, or the time-out passes.

        Returns the ChildExit of a child that exited, else None.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            dead = self.poll()
            if dead is not None:
                return dead
            if until is not None and until():
                return None
            if deadline is not None and time.monotonic() >= deadline:
                return None
            time.sleep(period)

    def send_signal(self, name: str, sig: int) -> None:
        """Send a signal to one child's process group."""
        child = self.children[name]
        if child.running:
            try:
                os.killpg(child.process.pid, sig)
            except ProcessLookupError:
                pass

    def stop_child(self, name: str, first_signal: int = signal.SIGINT,
                   timeout: Optional[float] = None) -> Optional[int]:
        """Stop one child (signal, wait, escalate to SIGKILL); return its exit code."""
        self._stop([self.children[name]], first_signal, timeout)
        return self.children[name].returncode

    def _stop(self, children: List[Child], first_signal: int,
              timeout: Optional[float]) -> None:
        timeout = self.stop_timeout if timeout is None else timeout
        ladder = [s for s in STOP_SIGNALS if s == first_signal or
                  STOP_SIGNALS.index(s) > STOP_SIGNALS.index(first_signal)] \
            if first_signal in STOP_SIGNALS else [first_signal, signal.SIGKILL]
        for sig in ladder:
            running = [c for c in children if c.running]
            if not running:
                break
            for c in running:
                self.send_signal(c.name, sig)
            deadline = time.monotonic() + timeout
            for c in running:
                try:
                    c.process.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        for c in children:
            if c.process is not None:
                try:
                    c.process.wait(timeout)
                except subprocess.TimeoutExpired:
                    pass

    def stop(self, first_signal: int = signal.SIGINT,
             timeout: Optional[float] = None) -> Dict[str, Optional[int]]:
        """Stop every child (the signal to all at once, then escalate); return exit codes."""
        with self._lock:
            self._stopping = True
            children = [c for c in self.children.values() if c.process is not None]
            self._stop(list(reversed(children)), first_signal, timeout)
            return {c.name: c.returncode for c in self.children.values()}

    def restart(self, name: str, sig: int = signal.SIGKILL) -> Child:
        """Kill one child (SIGKILL by default, as a crash would) and start it again."""
        with self._lock:
            child = self.children[name]
            if child.running:
                self._stop([child], sig, self.stop_timeout)
            self._spawn(child)
            return child

    def wait_for_log(self, name: str, text: str, timeout: float = 10.0,
                     count: int = 1) -> bool:
        """Wait (bounded) until a child's log holds ``text`` ``count`` times; return whether."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                with open(self.children[name].log_path, errors='replace') as f:
                    if f.read().count(text) >= count:
                        return True
            except OSError:
                pass
            if time.monotonic() >= deadline or (self.children[name].process is not None and
                                                not self.children[name].running):
                return False
            time.sleep(0.02)

    def returncodes(self) -> Dict[str, Optional[int]]:
        """Return {name: exit code or None while running}."""
        return {n: c.returncode for n, c in self.children.items()}

    def log_path(self, name: str) -> str:
        """Return the log file of a child."""
        return self.children[name].log_path

    def log_tail(self, name: str, lines: int = 20) -> str:
        """Return the last lines of a child's log."""
        return tail(self.children[name].log_path, lines)

    def __enter__(self) -> 'NodeSet':
        """Start every child."""
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        """Stop every child."""
        self.stop()


class Reason(Enum):
    """Why a Launcher run ended."""

    UNTIL = 'condition met'
    TIMEOUT = 'time limit'
    SIGNAL = 'signal'
    CHILD_EXITED = 'a child exited'


@dataclass
class Outcome:
    """The end of a Launcher run: why, which child (if one died), the exit codes."""

    reason: Reason
    child_exit: Optional[ChildExit] = None
    signal_number: Optional[int] = None
    returncodes: Dict[str, Optional[int]] = field(default_factory=dict)
    elapsed: float = 0.0

    @property
    def ok(self) -> bool:
        """Return whether the run ended as intended (condition met)."""
        return self.reason == Reason.UNTIL

    def describe(self) -> str:
        """Return a human-readable account of the end of the run."""
        if self.reason == Reason.CHILD_EXITED:
            return 'stopped: ' + self.child_exit.describe()
        if self.reason == Reason.SIGNAL:
            return f'stopped by {signal.Signals(self.signal_number).name}'
        return f'stopped: {self.reason.value} after {self.elapsed:.1f} s'


class Launcher:
    """Run a NodeSet in the foreground; SIGINT/SIGTERM and dying children stop it."""

    def __init__(self, nodes: NodeSet) -> None:
        """Wrap a set (not started yet, or started)."""
        self.nodes = nodes
        self._signal: Optional[int] = None

    def _on_signal(self, signum, _frame) -> None:
        self._signal = signum

    def run(self, until: Optional[Callable[[], bool]] = None,
            timeout: Optional[float] = None,
            progress: Optional[Callable[[float], None]] = None,
            progress_period: float = 1.0, period: float = 0.05) -> Outcome:
        """
        Start the set, supervise it, stop it; return why it stopped.

        Parameters
        ----------
        until : callable, optional
            Stop (success) when it returns True; called every ``period`` s.
        timeout : float, optional
            Stop after this many seconds (Reason.TIMEOUT).
        progress : callable, optional
            Called with the elapsed seconds every ``progress_period`` s.
        progress_period : float
            Seconds between calls of ``progress``.
        period : float
            Seconds between checks of the children and of ``until``.

        Returns
        -------
        Outcome
            The reason, the child that exited (if one did) and every exit code.

        """
        installed = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                installed[sig] = signal.signal(sig, self._on_signal)
        start = time.monotonic()
        next_progress = start + progress_period
        try:
            self.nodes.start()
            while True:
                elapsed = time.monotonic() - start
                if self._signal is not None:
                    outcome = Outcome(Reason.SIGNAL, signal_number=self._signal)
                    first = self._signal
                    break
                dead = self.nodes.poll()
                if dead is not None:
                    outcome = Outcome(Reason.CHILD_EXITED, child_exit=dead)
                    first = signal.SIGINT
                    break
                if until is not None and until():
                    outcome, first = Outcome(Reason.UNTIL), signal.SIGINT
                    break
                if timeout is not None and elapsed >= timeout:
                    outcome, first = Outcome(Reason.TIMEOUT), signal.SIGINT
                    break
                if progress is not None and time.monotonic() >= next_progress:
                    progress(elapsed)
                    next_progress += progress_period
                time.sleep(period)
            outcome.returncodes = self.nodes.stop(first)
            outcome.elapsed = time.monotonic() - start
            return outcome
        except BaseException:
            self.nodes.stop(signal.SIGTERM)
            raise
        finally:
            for sig, handler in installed.items():
                signal.signal(sig, handler)
