"""
The names on /diagnostics that other nodes and tools read, written once.

Each node publishes one DiagnosticStatus named ``<package>: <node>`` with key-value
pairs; the main job's monitor, the benchmarks and the fuzzer read some of them back.
Those are named here and imported on both sides, so that a renamed key fails at
import instead of reading as nothing. (Keys that only their own node writes stay
in the node.)
"""

SIMULATOR = 'trunk_sim: simulator'
ESTIMATOR = 'trunk_vision: shape_estimator'
CONTROLLER = 'trunk_controller: controller'
SHAPE_PUBLISHER = 'trunk_kinematics: shape_publisher'

# the simulator's
SIM_FRAMES = 'frames'
"""Frame sets published since the start."""
SIM_FRAMES_MISSED = 'frames missed (real time behind the set rate)'
"""Periods of the set rate that passed without a frame (real-time clock)."""
SIM_FRAME_RATE = 'frame rate achieved (Hz)'
SIM_LOCKSTEP_TIMEOUTS = 'lockstep timeouts'
"""Frames that waited lockstep_timeout for their command and were advanced without it
(lockstep): each is a frame set published that its estimate or command did not answer
in time, so lockstep drops what real time would on a loaded machine."""

# the shape estimator's
EST_FRAME_SETS = 'frame sets'
"""Frame sets the worker estimated."""
EST_PUBLISHED = 'published'
"""Estimates published."""
EST_COLD_STARTS = 'cold starts'
EST_REACQUISITIONS = 're-acquisitions (no estimate for reacquire_after)'
"""Times the estimator started again from a full-frame detection, lost."""
EST_SETS_INCOMPLETE = 'sets incomplete'
EST_TIME_MEDIAN = 'time per frame set median (ms)'
EST_TIME_P99 = 'time per frame set p99 (ms)'
EST_CPU_BY_STAGE = 'worker CPU per frame set by stage (us)'
"""With ``cpu_by_stage``: the worker thread's CPU time per frame set in each stage,
'stage: us, ...' (``trunk_kinematics.cpu_by_stage.format_means``)."""
EST_CPU_FRAME_SETS = 'worker CPU by stage: frame sets'
"""The frame sets those means are over (since cpu_by_stage was turned on)."""
STATUS = 'status'
"""The estimator's last estimate status, and the controller's status."""


def est_received(camera: str) -> str:
    """Return the key of the images received from ``camera``."""
    return f'{camera} received'


def est_replaced(camera: str) -> str:
    """Return the key of ``camera``'s images replaced in the queue of one before use."""
    return f'{camera} replaced before use'


# the controller's
CTL_ESTIMATES = 'estimates'
"""Estimates received."""
CTL_COMMANDS = 'commands'
"""Commands published (watchdog zeros included)."""
CTL_WATCHDOG_COMMANDS = 'watchdog_commands'
"""Zero commands of the watchdog."""
