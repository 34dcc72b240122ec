"""The rehabilitation robot ("Exo" motor): cascaded position control or a torque profile (docs/physics.md §4).

Both controllers output the robot's joint torque (B,) in N·m, MuJoCo sign (positive = towards
flexion); :class:`torchelbow.experiment.protocol.StretchController` turns it into the motor's ``ctrl``.
They are batched, pure functions of the observation and their own state, hence differentiable
in their gains.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch

from torchelbow.sim.state import Observation
from torchelbow.control.trajectory import Trajectory

__all__ = ["RobotGains", "PositionController", "PositionControllerState", "TorqueProfile", "pulse_train"]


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


class PositionControllerState(NamedTuple):
    outer_integral: torch.Tensor  # (B,) rad·s
    inner_integral: torch.Tensor  # (B,) rad
    outer_error: torch.Tensor  # (B,) previous angle error, rad
    inner_error: torch.Tensor  # (B,) previous velocity error, rad/s
    outer_derivative: torch.Tensor  # (B,) filtered, rad/s
    inner_derivative: torch.Tensor  # (B,) filtered, rad/s²
    started: torch.Tensor  # () bool: previous errors valid


class PositionController:
    """Cascaded position controller following a :class:`~torchelbow.control.trajectory.Trajectory`.

    ``__call__(obs, state)`` → ``(torque_nm (B,), next_state)``; ``timestep`` is the control period
    (the plant step). Gains may be given as floats or tensors broadcastable to (B,).
    """

    def __init__(self, trajectory: Trajectory, timestep: float, gains: RobotGains | None = None):
        self.trajectory = trajectory
        self.timestep = float(timestep)
        self.gains = gains or RobotGains()

    def initial_state(self, batch_size: int, dtype: torch.dtype, device: torch.device) -> PositionControllerState:
        z = torch.zeros(batch_size, dtype=dtype, device=device)
        return PositionControllerState(z, z, z, z, z, z, torch.tensor(False, device=device))

    def reference_q(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference joint angle (rad) and velocity (rad/s) at times ``t`` (B,)."""
        theta, theta_dot = self.trajectory.reference(t)
        return torch.deg2rad(180.0 - theta), -torch.deg2rad(theta_dot)

    def __call__(self, obs: Observation, state: PositionControllerState) -> tuple[torch.Tensor, PositionControllerState]:
        g, h = self.gains, self.timestep
        q_ref, qdot_ref = self.reference_q(obs.time)
        alpha = h / (g.derivative_filter_s + h)  # first-order low-pass of the derivative

        e_q = q_ref - obs.q
        d_raw = torch.where(state.started, (e_q - state.outer_error) / h, torch.zeros_like(e_q))
        d_q = state.outer_derivative + alpha * (d_raw - state.outer_derivative)
        i_q = state.outer_integral + h * e_q
        v_set = g.outer_kp * e_q + g.outer_ki * i_q + g.outer_kd * d_q
        if g.velocity_feedforward:
            v_set = v_set + qdot_ref

        e_v = v_set - obs.qdot
        d_raw_v = torch.where(state.started, (e_v - state.inner_error) / h, torch.zeros_like(e_v))
        d_v = state.inner_derivative + alpha * (d_raw_v - state.inner_derivative)
        i_v_try = state.inner_integral + h * e_v
        raw = g.inner_kp * e_v + g.inner_ki * i_v_try + g.inner_kd * d_v
        limit = g.torque_limit_nm
        # anti-windup: keep integrating only while unsaturated or when the error unwinds the integral
        winding = (raw.abs() > limit) & (torch.sign(e_v) == torch.sign(raw))
        i_v = torch.where(winding, state.inner_integral, i_v_try)
        raw = g.inner_kp * e_v + g.inner_ki * i_v + g.inner_kd * d_v
        torque = torch.clamp(raw, -limit, limit)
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
        torque = self.torque_nm(obs.time)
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
