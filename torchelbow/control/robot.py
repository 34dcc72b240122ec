"""The rehabilitation robot ("Exo" motor): cascaded position control or a torque profile (docs/physics.md §4).

Both controllers output the robot's joint torque (B,) in N·m, MuJoCo sign (positive = towards
flexion); :class:`torchelbow.experiment.protocol.StretchController` turns it into the motor's ``ctrl``.
They are batched, pure functions of the observation and their own state, hence differentiable
in their gains.

The position controller may add a passive-torque feed-forward (:class:`PassiveCompensation`), as
the published robot did: a calibration of the relaxed arm's passive resistance versus angle,
interpolated at the current angle; the torque limit clips the PID part only and the feed-forward
is added after it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from torchelbow.control.csvtable import read_numeric_columns
from torchelbow.control.trajectory import Trajectory, q_to_theta, theta_to_q
from torchelbow.sim.state import Observation

__all__ = ["RobotGains", "PassiveCompensation", "PositionController", "PositionControllerState", "TorqueProfile",
           "pulse_train"]


@dataclass(frozen=True)
class RobotGains:
    """Cascaded PI(D) gains and limits (defaults: the published controller, docs/physics.md §4).

    Outer loop (angle error, rad → velocity set-point, rad/s): ``outer_kp`` 1/s, ``outer_ki`` 1/s²,
    ``outer_kd`` (dimensionless). Inner loop (velocity error, rad/s → torque, N·m): ``inner_kp``
    N·m·s/rad, ``inner_ki`` N·m/rad, ``inner_kd`` N·m·s²/rad. Derivatives are low-pass filtered with
    time constant ``derivative_filter_s``; D terms are off (0) by default. ``torque_limit_nm``:
    saturation of the robot torque. ``velocity_feedforward`` adds the reference velocity to the
    outer loop's set-point (on by default: without it the PI cascade lags the ramp start and then
    overshoots the stretch velocity, by 7 % at 90 °/s; off reproduces a pure feedback cascade).
    The inner integrator stops integrating while the torque saturates (anti-windup).
    """

    outer_kp: float = 30.0
    outer_ki: float = 100.0
    outer_kd: float = 0.0
    inner_kp: float = 5.0
    inner_ki: float = 400.0
    inner_kd: float = 0.0
    derivative_filter_s: float = 0.005
    torque_limit_nm: float = 30.0
    velocity_feedforward: bool = True

    def __post_init__(self) -> None:
        for name in ("outer_kp", "outer_ki", "outer_kd", "inner_kp", "inner_ki", "inner_kd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"RobotGains.{name} must be a finite number ≥ 0, got {value}")
        if not (math.isfinite(self.derivative_filter_s) and self.derivative_filter_s > 0):
            raise ValueError(f"RobotGains.derivative_filter_s must be > 0 s, got {self.derivative_filter_s}")
        if not (math.isfinite(self.torque_limit_nm) and self.torque_limit_nm > 0):
            raise ValueError(f"RobotGains.torque_limit_nm must be > 0 N·m, got {self.torque_limit_nm}")


class PassiveCompensation:
    """Calibration table of the relaxed arm's passive resistance torque versus the clinical elbow angle,
    for the robot's feed-forward.

    ``angle_deg`` (N,) clinical angles (180 = extended), any order, no duplicates; ``torque_nm`` (N,)
    the passive resistance torque there in the paper's sign (positive opposes extension), a sequence
    or a tensor (it may require grad: the compensation is differentiable in the table).
    ``compensation(theta_deg)`` (any shape) interpolates linearly between the table's points and
    holds the end values outside them (the table should cover the stretch; :attr:`angle_range_deg`
    says what it covers).
    """

    def __init__(self, angle_deg: Sequence[float] | np.ndarray | torch.Tensor,
                 torque_nm: Sequence[float] | np.ndarray | torch.Tensor, source: str | None = None):
        angle = torch.as_tensor(angle_deg, dtype=torch.float64).detach().cpu()
        torque = torque_nm if isinstance(torque_nm, torch.Tensor) else torch.as_tensor(torque_nm, dtype=torch.float64)
        where = f"{source}: " if source else ""
        if angle.ndim != 1 or torque.ndim != 1 or angle.shape != torque.shape:
            raise ValueError(f"{where}PassiveCompensation needs 1-D angle_deg and torque_nm of equal length, got "
                             f"shapes {tuple(angle.shape)} and {tuple(torque.shape)}")
        if angle.shape[0] < 2:
            raise ValueError(f"{where}PassiveCompensation needs at least 2 (angle_deg, torque_nm) points, got "
                             f"{angle.shape[0]}")
        if not (bool(torch.isfinite(angle).all()) and bool(torch.isfinite(torque.detach()).all())):
            raise ValueError(f"{where}PassiveCompensation angle_deg and torque_nm must be finite (no NaN or inf)")
        order = torch.argsort(angle)
        angle = angle[order]
        same = torch.diff(angle) == 0
        if bool(same.any()):
            raise ValueError(f"{where}PassiveCompensation angle_deg holds {float(angle[1:][same][0]):g} deg more than "
                             "once; give one torque per angle")
        self.angle_deg = angle
        self.torque_nm = torque[order.to(torque.device)]
        self.source = source

    @classmethod
    def from_csv(cls, path: str | Path) -> PassiveCompensation:
        """Read a table with header columns ``angle_deg,torque_nm`` (``#`` comment lines allowed, a UTF-8
        BOM accepted; errors name the file and the line)."""
        cols = read_numeric_columns(path, ("angle_deg", "torque_nm"), ValueError, "passive-compensation table")
        return cls(cols["angle_deg"], cols["torque_nm"], source=str(path))

    @property
    def angle_range_deg(self) -> tuple[float, float]:
        return float(self.angle_deg[0]), float(self.angle_deg[-1])

    def __call__(self, theta_deg: torch.Tensor) -> torch.Tensor:
        """Passive resistance torque (paper sign, N·m) at ``theta_deg``, same shape."""
        angle = self.angle_deg.to(dtype=theta_deg.dtype, device=theta_deg.device)
        torque = self.torque_nm.to(dtype=theta_deg.dtype, device=theta_deg.device)
        x = theta_deg.clamp(angle[0], angle[-1])  # hold the end values outside the table
        idx = torch.searchsorted(angle, x.detach().contiguous(), right=True).clamp(1, angle.shape[0] - 1)
        a0, a1, t0, t1 = angle[idx - 1], angle[idx], torque[idx - 1], torque[idx]
        return t0 + (t1 - t0) * (x - a0) / (a1 - a0)

    def feedforward_nm(self, q: torch.Tensor) -> torch.Tensor:
        """The robot's feed-forward at joint angle ``q`` (rad), MuJoCo sign (positive = towards flexion):
        it supplies the passive resistance, so it is the table value with the opposite sign."""
        return -self(q_to_theta(q))


class PositionControllerState(NamedTuple):
    outer_integral: torch.Tensor  # (B,) rad·s
    inner_integral: torch.Tensor  # (B,) rad
    outer_error: torch.Tensor  # (B,) previous angle error, rad
    inner_error: torch.Tensor  # (B,) previous velocity error, rad/s
    outer_derivative: torch.Tensor  # (B,) filtered, rad/s
    inner_derivative: torch.Tensor  # (B,) filtered, rad/s²
    started: torch.Tensor  # () bool: previous errors valid


def _pid(kp, ki, kd, error: torch.Tensor, integral: torch.Tensor, derivative: torch.Tensor) -> torch.Tensor:
    """``kp e + ki ∫e + kd ė`` (docs/physics.md §4); a D gain of exactly 0 adds nothing, so its
    term is left out (one op less per loop, the same values)."""
    out = kp * error + ki * integral
    if isinstance(kd, (int, float)) and kd == 0:
        return out
    return out + kd * derivative


class PositionController:
    """Cascaded position controller following a :class:`~torchelbow.control.trajectory.Trajectory`.

    ``__call__(obs, state)`` → ``(torque_nm (B,), next_state)``; ``timestep`` is the control period
    (the plant step). Gains may be given as floats or tensors broadcastable to (B,).

    ``compensation``: a :class:`PassiveCompensation` or ``None``. With one, the robot torque is
    ``clip(PID, ±torque_limit_nm) + feedforward(q)`` — the limit clips the PID (feedback) part, the
    feed-forward (:meth:`feedforward_torque_nm`) is added after it, as the published robot did; the
    anti-windup looks at the PID part only.
    """

    def __init__(self, trajectory: Trajectory, timestep: float, gains: RobotGains | None = None,
                 compensation: PassiveCompensation | None = None):
        if compensation is not None and not isinstance(compensation, PassiveCompensation):
            raise TypeError(f"compensation must be a PassiveCompensation or None, got {type(compensation).__name__}")
        self.trajectory = trajectory
        self.timestep = float(timestep)
        self.gains = gains or RobotGains()
        self.compensation = compensation

    def feedforward_torque_nm(self, q: torch.Tensor) -> torch.Tensor:
        """The feed-forward part of the robot torque at joint angle(s) ``q`` (rad), MuJoCo sign, same
        shape (zeros without compensation). ``motor_torque - feedforward_torque_nm(q)`` of a record is
        the PID (feedback) part, the torque the paper plots."""
        return torch.zeros_like(q) if self.compensation is None else self.compensation.feedforward_nm(q)

    def initial_state(self, batch_size: int, dtype: torch.dtype, device: torch.device) -> PositionControllerState:
        z = torch.zeros(batch_size, dtype=dtype, device=device)
        return PositionControllerState(z, z, z, z, z, z, torch.tensor(False, device=device))

    def reference_q(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference joint angle (rad) and velocity (rad/s) at times ``t`` (B,)."""
        theta, theta_dot = self.trajectory.reference(t)
        return theta_to_q(theta), -torch.deg2rad(theta_dot)

    def __call__(self, obs: Observation, state: PositionControllerState) -> tuple[torch.Tensor, PositionControllerState]:
        g, h = self.gains, self.timestep
        dtype = obs.q.dtype
        # the reference is evaluated on the float64 clock, then used in the plant's dtype
        q_ref, qdot_ref = (x if x.dtype == dtype else x.to(dtype) for x in self.reference_q(obs.time))
        alpha = h / (g.derivative_filter_s + h)  # first-order low-pass of the derivative

        e_q = q_ref - obs.q
        d_raw = torch.where(state.started, (e_q - state.outer_error) / h, 0.0)
        d_q = state.outer_derivative + alpha * (d_raw - state.outer_derivative)
        i_q = state.outer_integral + h * e_q
        v_set = _pid(g.outer_kp, g.outer_ki, g.outer_kd, e_q, i_q, d_q)
        if g.velocity_feedforward:
            v_set = v_set + qdot_ref

        e_v = v_set - obs.qdot
        d_raw_v = torch.where(state.started, (e_v - state.inner_error) / h, 0.0)
        d_v = state.inner_derivative + alpha * (d_raw_v - state.inner_derivative)
        i_v_try = state.inner_integral + h * e_v
        raw = _pid(g.inner_kp, g.inner_ki, g.inner_kd, e_v, i_v_try, d_v)
        limit = g.torque_limit_nm
        # anti-windup: keep integrating only while unsaturated or when the error unwinds the integral
        winding = (raw.abs() > limit) & (torch.sign(e_v) == torch.sign(raw))
        i_v = torch.where(winding, state.inner_integral, i_v_try)
        raw = _pid(g.inner_kp, g.inner_ki, g.inner_kd, e_v, i_v, d_v)
        torque = torch.clamp(raw, -limit, limit)
        if self.compensation is not None:  # added after the clip: the limit is the PID part's
            torque = torque + self.compensation.feedforward_nm(obs.q)
        return torque, PositionControllerState(i_q, i_v, e_q, e_v, d_q, d_v, torch.tensor(True, device=e_q.device))


class TorqueProfile:
    """Torque mode: the robot applies a given torque ``torque_nm(t)`` (B,) → (B,), N·m (MuJoCo sign,
    positive = towards flexion), saturated at ``torque_limit_nm``."""

    def __init__(self, torque_nm: Callable[[torch.Tensor], torch.Tensor], torque_limit_nm: float = 30.0):
        if not callable(torque_nm):
            raise TypeError("torque_nm must be a callable t (B,) -> torque (B,)")
        if not (math.isfinite(torque_limit_nm) and torque_limit_nm > 0):
            raise ValueError(f"torque_limit_nm must be > 0 N·m, got {torque_limit_nm}")
        self.torque_nm = torque_nm
        self.torque_limit_nm = torque_limit_nm

    def initial_state(self, batch_size: int, dtype: torch.dtype, device: torch.device) -> None:
        return None

    def __call__(self, obs: Observation, state: None) -> tuple[torch.Tensor, None]:
        torque = self.torque_nm(obs.time).to(obs.q.dtype)  # float64 clock, plant dtype torque
        return torch.clamp(torque, -self.torque_limit_nm, self.torque_limit_nm), None


def pulse_train(start_s: float, period_s: float, width_s: float, amplitude_nm: float | torch.Tensor,
                count: int) -> Callable[[torch.Tensor], torch.Tensor]:
    """Rectangular torque pulses (for impedance identification): ``count`` pulses of
    ``amplitude_nm`` and ``width_s``, every ``period_s`` from ``start_s``. Returns ``t (B,) -> (B,)``."""
    if not (width_s > 0 and period_s >= width_s and count >= 1 and start_s >= 0):
        raise ValueError("pulse_train needs width_s > 0, period_s ≥ width_s, count ≥ 1, start_s ≥ 0; got "
                         f"width_s={width_s}, period_s={period_s}, count={count}, start_s={start_s}")

    def torque(t: torch.Tensor) -> torch.Tensor:
        rel = t - start_s
        k = torch.floor(rel / period_s)
        on = (rel >= 0) & (k < count) & (rel - k * period_s < width_s)
        amp = torch.as_tensor(amplitude_nm, dtype=t.dtype, device=t.device)
        return torch.where(on, amp.expand_as(t), torch.zeros_like(t))

    return torque
