"""
A Kalman filter on q between the vision fit and the controller; ROS-free.

Model: the trunk's joints follow the commanded joint velocity, ``q(t + dt) = q(t) +
qdot dt``, which is linear in q (the state transition is the identity), so the filter
is a linear Kalman filter and its prediction is exact for piecewise-constant commands.

Prediction (``predict(t)``): the filter keeps a short history of stamped commands
(``add_command``). A command is in force from its stamp until the next command's stamp,
and counts as zero once it is older than ``command_timeout``, as the simulator and a
real drive's watchdog treat it; before the first command the velocity is zero. Over
each interval of constant command ``c`` of length ``dt`` the state moves by ``c dt``
(each kappa then clipped to the model's limit, where the robot stops) and the
covariance grows by ``diag(process_std**2 + (slip * c)**2) * dt``: a white velocity
error of density ``process_std`` (units per sqrt(s)) plus one proportional to the
commanded speed (actuator slip; ``slip`` in sqrt(s): a velocity error of fraction f
correlated over tau seconds is ``slip = f sqrt(tau)``). Both terms add up the same
however an interval is split.

Correction (``correct(t, estimate)``): the vision fit is a measurement of the joints of
its valid sections, with the fit's covariance (the marginal block of those joints);
sections not valid are left out and keep their predicted value (they change only
through their correlation with measured joints), while their uncertainty grows. The
innovations of phi are wrapped to (-pi, pi], and so is the state's phi. A measurement
whose squared Mahalanobis distance exceeds the chi-square quantile ``gate_probability``
is refused (OUTLIER); after ``max_outliers`` refusals in a row the measured joints are
re-initialised from the fit (the robot is not where the filter believes it is).

Time: every state after the last correction is a function of that corrected state (the
anchor) and the command history, so the filter keeps the anchor and predicts from it.
A measurement older than the filter's time but not older than the anchor is applied at
its own time, and the state is predicted forward again to the filter's time (commands
that arrive late are taken into account the same way). A measurement older than the
anchor is refused (TOO_OLD) rather than replayed: the vision fit fuses every camera into
one estimate per image, so fits arrive in stamp order, and only a prediction made ahead
of the images (for control) can be overtaken. The anchor is moved forward so that it is
never more than ``max_lag`` seconds behind the filter's time; that bounds the history.

Output (``FilteredState``): q, its covariance, the position std of each section end in
base (from the covariance through the Jacobians of the end frame origins; the
square root of the trace, as ``ShapeEstimate.section_position_std``), and the tip's 6 x 6
pose covariance in position and rotation (fixed axes of the base frame, the convention of
geometry_msgs/PoseWithCovariance). The state is valid while the position std of every
section end is at most ``max_position_std``; after that it is withheld (UNCERTAIN).
Before the first vision fit with a valid section nothing is valid (UNINITIALISED).
"""

import bisect
from dataclasses import dataclass
import enum
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
# chdtri(m, 1 - p) is chi2.ppf(p, m); scipy.special loads in a fraction of the time
# scipy.stats takes (about 2 s of a node's start), and a restarted node must be quick
from scipy.special import chdtri
from trunk_kinematics import TrunkModel, wrap_angle

from . import kernels as _kernels
from .estimator import ShapeEstimate


class FilterStatus(enum.Enum):
    """Why the filtered state is valid or withheld."""

    OK = 'ok'
    UNINITIALISED = 'no vision fit with a valid section yet'
    UNCERTAIN = 'the position std of a section end exceeds the bound'


class CorrectionStatus(enum.Enum):
    """What one correction did with the vision fit."""

    APPLIED = 'applied'
    INITIALISED = 'the state was initialised from the fit'
    REINITIALISED = 'the measured joints were re-initialised after repeated outliers'
    NOT_MEASURED = 'the fit has no valid section: prediction only'
    NO_COVARIANCE = 'refused: the fit has no finite positive definite covariance'
    OUTLIER = 'refused: the fit disagrees with the prediction beyond the gate'
    TOO_OLD = 'refused: the fit is older than the last correction'


@dataclass
class FilteredState:
    """The filter's estimate at one time."""

    stamp: float
    """Time of the state (s)."""
    status: FilterStatus
    valid: bool
    """The state may be used: initialised and every section end's std within the bound."""
    q: Optional[np.ndarray]
    """Joint vector (2N,), phi wrapped to (-pi, pi]; None before initialisation."""
    covariance: Optional[np.ndarray]
    """Covariance of q (2N, 2N); None before initialisation."""
    section_position_std: np.ndarray
    """Position std of each section end in base (N,) (m): sqrt of the trace of its
    3 x 3 covariance; inf before initialisation."""
    T_base_tip: Optional[np.ndarray]
    """Tip frame in base (4, 4); None before initialisation."""
    tip_covariance: Optional[np.ndarray]
    """Covariance (6, 6) of the tip pose: position (m), then rotation about the base
    frame's x, y, z axes (rad), the order of geometry_msgs/PoseWithCovariance."""


@dataclass
class CorrectionResult:
    """Outcome of one correction."""

    status: CorrectionStatus
    mahalanobis2: float = float('nan')
    """Squared Mahalanobis distance of the innovation (nan when not computed)."""
    dof: int = 0
    """Number of measured joints."""
    measured_sections: Tuple[int, ...] = ()
    """Sections (1..N) whose joints were measured."""


def _per_joint(value, n_sections: int, name: str) -> np.ndarray:
    """Broadcast a scalar, a (phi, kappa) pair or a (2N,) vector to (2N,), checked >= 0."""
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.size == 1:
        v = np.full(2 * n_sections, v[0])
    elif v.size == 2:
        v = np.tile(v, n_sections)
    elif v.size != 2 * n_sections:
        raise ValueError(f'{name} must be a scalar, a (phi, kappa) pair or {2 * n_sections} '
                         f'values, got {v.size}')
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f'{name} must be finite and >= 0, got {v}')
    return v


class StateFilter:
    """
    Kalman filter on q: predicts with the stamped velocity commands, corrects with fits.

    Parameters
    ----------
    model : TrunkModel
    process_std : float, (phi, kappa) pair or (2N,)
        Density of the white velocity error per joint (rad/sqrt(s) for phi,
        1/(m sqrt(s)) for kappa).
    slip : float, pair or (2N,)
        Velocity error density per unit commanded speed (sqrt(s)), actuator slip.
    command_timeout : float
        A command older than this (s) counts as zero, > 0.
    max_position_std : float
        Bound on every section end's position std (m) for the state to be valid, > 0.
    gate_probability : float
        Chi-square quantile of the outlier gate, in (0, 1).
    max_outliers : int
        After this many refused fits in a row the measured joints are re-initialised
        from the next fit, >= 0 (0: every outlier re-initialises).
    max_lag : float
        How far behind the filter's time (s) a fit may still be applied at its own time.
    unmeasured_std : float, pair or (2N,), optional
        Prior std of the joints of sections the initialising fit does not measure
        (default: pi for phi, the curvature limit for kappa).

    """

    def __init__(self, model: TrunkModel, process_std=(0.02, 0.05), slip=0.0,
                 command_timeout: float = 0.1, max_position_std: float = 0.005,
                 gate_probability: float = 0.9999, max_outliers: int = 5,
                 max_lag: float = 1.0, unmeasured_std=None) -> None:
        self.model = model
        n = model.n_sections
        self.process_var = _per_joint(process_std, n, 'process_std') ** 2
        self.slip2 = _per_joint(slip, n, 'slip') ** 2
        for name, value in (('command_timeout', command_timeout),
                            ('max_position_std', max_position_std), ('max_lag', max_lag)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be finite and > 0, got {value}')
        if not 0.0 < gate_probability < 1.0:
            raise ValueError(f'gate_probability must lie in (0, 1), got {gate_probability}')
        if int(max_outliers) != max_outliers or max_outliers < 0:
            raise ValueError(f'max_outliers must be an integer >= 0, got {max_outliers}')
        self.command_timeout = float(command_timeout)
        self.max_position_std = float(max_position_std)
        self.gate_probability = float(gate_probability)
        self.max_outliers = int(max_outliers)
        self.max_lag = float(max_lag)
        # the gate per number of measured joints (two per valid section)
        self._gate = {m: float(chdtri(m, 1.0 - self.gate_probability))
                      for m in range(2, 2 * n + 1, 2)}
        if unmeasured_std is None:
            unmeasured = np.empty(2 * n)
            unmeasured[0::2] = np.pi
            unmeasured[1::2] = model.kappa_limits
        else:
            unmeasured = _per_joint(unmeasured_std, n, 'unmeasured_std')
        self.unmeasured_var = unmeasured ** 2
        self._kappa_max = model.kappa_limits     # the prediction clips to the limits
        # points of the published uncertainty: every end frame's origin, then the tip
        # frame's unit axes (their derivatives give the tip's angular Jacobian)
        self._sections = np.concatenate([np.arange(1, n + 1), np.full(3, n)])
        self._local = np.vstack([np.zeros((n, 3)), np.eye(3)])
        self._patterns: Dict[bytes, Tuple[Tuple[int, ...], np.ndarray, np.ndarray]] = {}
        """_measured's index arrays per pattern of valid sections."""
        self._commands: List[Tuple[float, np.ndarray]] = []
        self._stamps: List[float] = []        # the commands' stamps, for bisect
        self.reset()

    # ------------------------------------------------------------ state
    def reset(self, keep_commands: bool = False) -> None:
        """
        Forget the state (nothing is valid until the next fit) and the commands.

        ``keep_commands``: keep the command history (a restart from a cold start's
        fit of an older frame set predicts from it to now with the commands since).
        """
        if not keep_commands:
            self._commands.clear()
            self._stamps.clear()
        self._anchor: Optional[Tuple[float, np.ndarray, np.ndarray]] = None
        self._time: Optional[float] = None
        self._q: Optional[np.ndarray] = None
        self._P: Optional[np.ndarray] = None
        self._predicted: Optional[Tuple[float, float]] = None
        """(anchor time, time) of the prediction in _q, _P while no command came since."""
        self._outliers = 0

    @property
    def initialised(self) -> bool:
        """Tell whether a fit has initialised the state."""
        return self._anchor is not None

    @property
    def corrected_at(self) -> Optional[float]:
        """
        Return the time of the filter's anchor (s), None before initialisation.

        The last correction's, or ``max_lag`` behind the filter's time once no fit has
        corrected it for longer (the anchor is moved up to bound the history).
        """
        return None if self._anchor is None else self._anchor[0]

    @property
    def time(self) -> Optional[float]:
        """Return the time of the latest prediction in seconds, None before initialisation."""
        return self._time

    @property
    def commands(self) -> List[Tuple[float, np.ndarray]]:
        """Return the kept (stamp, qdot) history, in stamp order (a copy)."""
        return [(t, c.copy()) for t, c in self._commands]

    # ------------------------------------------------------------ commands
    def add_command(self, stamp: float, qdot: Sequence[float]) -> None:
        """
        Record a velocity command, in force from its stamp (s).

        Parameters
        ----------
        stamp : float
            The command's stamp (s).
        qdot : (2N,)
            Commanded joint velocity, finite. A command with the stamp of a kept one
            replaces it.

        """
        qdot = self.model.check_q(qdot).copy()
        if not np.isfinite(qdot).all() or not math.isfinite(stamp):
            raise ValueError('a command needs a finite stamp and velocity')
        self._predicted = None
        stamp = float(stamp)
        stamps = self._stamps
        i = bisect.bisect_left(stamps, stamp)
        if i < len(stamps) and stamps[i] == stamp:
            self._commands[i] = (stamp, qdot)
        else:
            self._commands.insert(i, (stamp, qdot))
            stamps.insert(i, stamp)
        if self._anchor is not None:
            self._prune(self._anchor[0])

    def command_at(self, t: float) -> np.ndarray:
        """Return the command in force at t (2N,): the latest not after t, zero if stale."""
        stamps = self._stamps
        i = bisect.bisect_right(stamps, t) - 1
        if i < 0 or t - stamps[i] > self.command_timeout:
            return np.zeros(self.model.n_joints)
        return self._commands[i][1]

    def _prune(self, t: float) -> None:
        """Drop the commands before t except the one in force at t."""
        i = bisect.bisect_right(self._stamps, t) - 1
        if i > 0:
            del self._commands[:i]
            del self._stamps[:i]

    def _propagate(self, q: np.ndarray, P: np.ndarray, t0: float, t1: float
                   ) -> Tuple[np.ndarray, np.ndarray]:
        """Predict (q, P) from t0 to t1 >= t0 over the intervals of constant command."""
        if t1 <= t0:
            return q.copy(), P.copy()
        cuts = {t0, t1}
        # the commands that can change the velocity inside (t0, t1): stamped in
        # (t0, t1), or timing out in it (stamped in (t0 - command_timeout, t1 -
        # command_timeout), with a stamp of slack either side for the rounding)
        stamps = self._stamps
        timeout = self.command_timeout
        starting = stamps[bisect.bisect_right(stamps, t0):bisect.bisect_left(stamps, t1)]
        lo = max(0, bisect.bisect_left(stamps, t0 - timeout) - 1)
        ending = stamps[lo:bisect.bisect_right(stamps, t1 - timeout) + 1]
        cuts.update(starting)
        cuts.update(b for b in (s + timeout for s in ending) if t0 < b < t1)
        cuts = sorted(cuts)
        # the command in force over each interval (constant over it), then the steps of
        # every interval in one compiled call (numpy's calls per interval cost more:
        # 15 us against 11 for one interval, alone)
        commands = np.array([self.command_at(0.5 * (a + b))
                             for a, b in zip(cuts[:-1], cuts[1:])])
        dts = np.diff(cuts)
        return _kernels.propagate(q, P, commands, dts, self._kappa_max, self.process_var,
                                  self.slip2)

    # ------------------------------------------------------------ public API
    def predict(self, t: float) -> FilteredState:
        """
        Predict the state at t (s) and make t the filter's time.

        t may lie before the filter's time, but not before the last correction
        (ValueError). Before initialisation the state is UNINITIALISED.
        """
        t = float(t)
        if self._anchor is not None:
            self._advance(t)
        return self._output(t)

    def predict_q(self, t: float) -> Optional[np.ndarray]:
        """
        Predict q at t (s) and make t the filter's time, as ``predict`` does.

        Only q (2N,): none of the published uncertainty is computed (the prior of the
        tracking, once per frame set). None before initialisation.
        """
        if self._anchor is None:
            return None
        self._advance(float(t))
        return self._q.copy()

    def _advance(self, t: float) -> None:
        """Predict the state from the anchor to t and make t the filter's time."""
        t_anchor, q_a, P_a = self._anchor
        if t < t_anchor:
            raise ValueError(f'cannot predict to {t} s, before the last correction at '
                             f'{t_anchor} s')
        if t - t_anchor > self.max_lag:
            # move the anchor up so that the history stays bounded
            t_new = t - self.max_lag
            q_a, P_a = self._propagate(q_a, P_a, t_anchor, t_new)
            self._anchor = (t_new, q_a, P_a)
            self._predicted = None
            t_anchor = t_new
            self._prune(t_anchor)
        if self._predicted != (t_anchor, t):
            self._q, self._P = self._propagate(q_a, P_a, t_anchor, t)
            self._predicted = (t_anchor, t)
        self._time = t

    def current(self) -> FilteredState:
        """Return the state at the filter's time (UNINITIALISED before the first fit)."""
        return self._output(np.nan if self._time is None else self._time)

    def correct(self, t: float, estimate: ShapeEstimate) -> CorrectionResult:
        """
        Correct with a vision fit stamped t (s).

        Parameters
        ----------
        t : float
            The image's stamp.
        estimate : ShapeEstimate
            Its ``q``, ``valid`` and ``covariance`` are used.

        Returns
        -------
        CorrectionResult
            Afterwards ``current()`` holds the state at the later of t and the
            filter's previous time.

        """
        t = float(t)
        n = self.model.n_sections
        valid = np.asarray(estimate.valid, dtype=bool).reshape(-1)
        if valid.size != n:
            raise ValueError(f'the fit has {valid.size} sections, the model {n}')
        sections, idx, phi_rows = self._measured(valid)
        if self._anchor is not None and t < self._anchor[0]:
            return CorrectionResult(CorrectionStatus.TOO_OLD, dof=idx.size,
                                    measured_sections=sections)
        if idx.size == 0:
            if self._anchor is not None:
                self._advance(max(t, self._time))
            return CorrectionResult(CorrectionStatus.NOT_MEASURED)
        z = self.model.check_q(estimate.q)[idx]
        R = None
        if estimate.covariance is not None:
            R = np.asarray(estimate.covariance, dtype=float)
            R = R if idx.size == R.shape[0] else R[np.ix_(idx, idx)]
        if R is None or not np.isfinite(R).all() or not np.isfinite(z).all():
            return CorrectionResult(CorrectionStatus.NO_COVARIANCE, dof=idx.size,
                                    measured_sections=sections)
        R = 0.5 * (R + R.T)
        z[phi_rows] = wrap_angle(z[phi_rows])
        if self._anchor is None:
            q0 = self.model.check_q(estimate.q).copy()
            q0[~np.isfinite(q0)] = 0.0
            q0[0::2] = wrap_angle(q0[0::2])
            return self._initialise(t, q0, np.diag(self.unmeasured_var), idx, z, R,
                                    sections, CorrectionStatus.INITIALISED, t)
        t_later = max(t, self._time)
        if self._predicted == (self._anchor[0], t):
            q_p, P_p = self._q, self._P      # predicted for this frame set's prior
        else:
            q_p, P_p = self._propagate(self._anchor[1], self._anchor[2], self._anchor[0], t)
        # the gain through the Cholesky factor of the innovation covariance; Joseph
        # form keeps P symmetric positive semi-definite (one compiled kernel)
        q_c, P_c, d2, ok = _kernels.kalman_update(q_p, P_p, idx, z, R, phi_rows)
        if not ok:
            return CorrectionResult(CorrectionStatus.NO_COVARIANCE, dof=idx.size,
                                    measured_sections=sections)
        d2 = float(d2)
        if d2 > self._gate[idx.size]:
            self._outliers += 1
            if self._outliers > self.max_outliers:
                result = self._initialise(t, q_p, P_p, idx, z, R, sections,
                                          CorrectionStatus.REINITIALISED, t_later)
                result.mahalanobis2 = d2
                return result
            self._advance(t_later)
            return CorrectionResult(CorrectionStatus.OUTLIER, d2, idx.size, sections)
        self._set_anchor(t, q_c, P_c, t_later)
        return CorrectionResult(CorrectionStatus.APPLIED, d2, idx.size, sections)

    # ------------------------------------------------------------ helpers
    def _measured(self, valid: np.ndarray) -> Tuple[Tuple[int, ...], np.ndarray, np.ndarray]:
        """
        Return the valid sections (1-based), their joints (int64) and which are phi.

        Kept per pattern of valid sections (at most 2^N; a frame set's fit has one of a
        few): the index arrays cost a correction more than its update.
        """
        key = valid.tobytes()
        found = self._patterns.get(key)
        if found is None:
            sections = tuple(int(s) + 1 for s in np.flatnonzero(valid))
            idx = np.flatnonzero(np.repeat(valid, 2)).astype(np.int64)
            found = (sections, idx, idx % 2 == 0)
            self._patterns[key] = found
        return found

    def _initialise(self, t, q, P, idx, z, R, sections, status, t_later) -> CorrectionResult:
        """Take the measured joints from the fit (value and covariance), keep the rest."""
        q = q.copy()
        P = P.copy()
        q[idx] = z
        P[idx, :] = 0.0
        P[:, idx] = 0.0
        P[np.ix_(idx, idx)] = R
        self._set_anchor(t, q, P, t_later)
        return CorrectionResult(status, dof=idx.size, measured_sections=sections)

    def _set_anchor(self, t: float, q: np.ndarray, P: np.ndarray, t_later: float) -> None:
        """Make (t, q, P) the corrected state and predict it to t_later."""
        self._anchor = (t, q, P)
        self._predicted = None
        self._outliers = 0
        self._prune(t)
        self._advance(t_later)

    def _output(self, t: float) -> FilteredState:
        """Build the published state from the filter's current q and covariance."""
        n = self.model.n_sections
        if self._anchor is None:
            return FilteredState(t, FilterStatus.UNINITIALISED, False, None, None,
                                 np.full(n, np.inf), None, None)
        q, P = self._q, self._P
        # the tip's axes r_i = R e_i move by J_axis_i dq = omega x r_i; the rotation rate
        # is omega = 1/2 sum_i r_i x (d r_i / dq), exact for any infinitesimal rotation
        T_tip, pos_std, tip_cov = _kernels.filter_output(q, self.model.section_lengths,
                                                         self._sections, self._local, P, n)
        valid = bool((pos_std <= self.max_position_std).all())
        status = FilterStatus.OK if valid else FilterStatus.UNCERTAIN
        return FilteredState(t, status, valid, q.copy(), P.copy(), pos_std, T_tip, tip_cov)
