"""
The simulated robot: integrates commanded joint velocities within the trunk's limits.

ROS-free. Each ``step(qdot_command, dt)``:

1. clips the command to the per-joint velocity limit (``max_joint_velocity``);
2. passes it through a first-order actuator lag of time constant ``time_constant``
   (exact for a command held constant over the step; 0 = no lag);
3. adds Gaussian velocity noise (``velocity_noise``, per joint, in the joint's
   units per second) from a seeded generator;
4. integrates over ``dt`` and clips each kappa to the model's curvature limit
   (``|kappa_s l_s| <= max_bend_s``); a joint stopped at its limit has its velocity
   set to zero there (no wind-up of the lag).

It returns what was applied and a ``Clip`` flag telling what was clipped.
"""

from dataclasses import dataclass
import enum
from typing import Optional

import numpy as np
from trunk_kinematics import TrunkModel

from . import kernels as _kernels


class Clip(enum.Flag):
    """What a step had to clip (NONE: nothing)."""

    NONE = 0
    VELOCITY = enum.auto()
    """The command exceeded the per-joint velocity limit."""
    CURVATURE = enum.auto()
    """A section reached its curvature limit and was stopped there."""


@dataclass
class StepResult:
    """The outcome of one integration step."""

    q: np.ndarray
    """Joint vector after the step, (2N,)."""
    qdot: np.ndarray
    """Mean joint velocity actually applied over the step, (2N,): (q - q_before) / dt."""
    status: Clip


class TrunkRobot:
    """
    A trunk that integrates joint velocity commands.

    Parameters
    ----------
    model : TrunkModel
    q0 : (2N,), optional
        Initial configuration (default straight, zeros); clipped to the limits.
    max_joint_velocity : float or (2N,)
        Per-joint velocity limit (rad/s for phi, 1/(m s) for kappa); inf for none.
    time_constant : float
        First-order actuator lag (s), 0 for none.
    velocity_noise : float or (2N,)
        Standard deviation of the velocity noise per joint (units/s), 0 for none.
    seed : int, optional
        Seed of the noise generator.

    """

    def __init__(self, model: TrunkModel, q0=None, max_joint_velocity=np.inf,
                 time_constant: float = 0.0, velocity_noise=0.0,
                 seed: Optional[int] = None) -> None:
        self.model = model
        n = model.n_joints
        vmax = np.broadcast_to(np.asarray(max_joint_velocity, dtype=float), (n,)).copy()
        if np.any(np.isnan(vmax)) or np.any(vmax <= 0):
            raise ValueError('max_joint_velocity must be > 0 (inf for no limit)')
        noise = np.broadcast_to(np.asarray(velocity_noise, dtype=float), (n,)).copy()
        if not np.all(np.isfinite(noise)) or np.any(noise < 0):
            raise ValueError('velocity_noise must be finite and >= 0')
        if not (np.isfinite(time_constant) and time_constant >= 0):
            raise ValueError('time_constant must be finite and >= 0')
        self.max_joint_velocity = vmax
        self.velocity_noise = noise
        self.time_constant = float(time_constant)
        self._rng = np.random.default_rng(seed)
        self._no_noise = np.zeros(n)
        self._kappa_max = model.kappa_limits      # clip_to_limits' bounds, for the kernel
        self.q = np.zeros(n)
        self.velocity = np.zeros(n)
        """The actuators' (lagged) velocity, (2N,)."""
        self.reset(np.zeros(n) if q0 is None else q0)

    def reset(self, q) -> None:
        """Put the robot at q (clipped to the limits), at rest."""
        q = self.model.check_q(q)
        if not np.all(np.isfinite(q)):
            raise ValueError('q must be finite')
        self.q = self.model.clip_to_limits(q)
        self.velocity = np.zeros(self.model.n_joints)

    def step(self, qdot_command, dt: float) -> StepResult:
        """
        Integrate a joint velocity command over dt seconds.

        Parameters
        ----------
        qdot_command : (2N,)
            Commanded joint velocity, finite.
        dt : float
            Step (s), > 0.

        Returns
        -------
        StepResult
            The new q, the mean velocity applied, and what was clipped.

        """
        cmd = self.model.check_q(qdot_command)
        if not np.all(np.isfinite(cmd)):
            raise ValueError('qdot_command must be finite')
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError('dt must be finite and > 0')
        if self.time_constant > 0.0:
            # v(t) -> c exponentially: mean over the step and end value, exact
            lag = float(np.exp(-dt / self.time_constant))
            tau_dt = self.time_constant / dt
        else:
            lag = tau_dt = 0.0
        if self.velocity_noise.any():
            dv = self.velocity_noise * self._rng.standard_normal(cmd.size)
        else:
            dv = self._no_noise
        q_new, v_end, applied, clipped_velocity, clipped_kappa = _kernels.robot_step(
            cmd, self.velocity, self.q, self.max_joint_velocity, lag, tau_dt, dv,
            float(dt), self._kappa_max)
        status = Clip.NONE
        if clipped_velocity:
            status |= Clip.VELOCITY
        if clipped_kappa:
            status |= Clip.CURVATURE
        self.q = q_new
        self.velocity = v_end
        return StepResult(q=self.q.copy(), qdot=applied, status=status)
