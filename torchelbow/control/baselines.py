"""Hand-written baselines of the stretch controller (robot + reflex), for the MuJoCo reference paths
of the benchmark: the same control laws as :class:`~torchelbow.control.robot.PositionController`,
:class:`~torchelbow.control.reflex.ReflexLoop` and :class:`~torchelbow.control.reflex.EquationReflex`
(docs/physics.md §3–4, E5–E9), written as the published code runs them —

* :class:`PythonController`: one trial in plain Python floats, one call per step (the published
  MyoSuite loop);
* :class:`NumpyController`: all trials vectorised in numpy (for ``mujoco.batch``).

Both take the step index ``k``: the clock is the reference path's, ``t_k = k · h``
(:func:`~torchelbow.conventions.step_time_s`); the reference trajectory is sampled on that grid
once, by the torch trajectory itself, when the :class:`BaselineSetup` is made (outside any timing).
They support every spasticity model, a feedback delay (fractional delays interpolated), a reflex
update period with zero-order hold and the passive-torque feed-forward; ``tests/test_baselines.py``
checks their torque and excitation against the torch controllers on the same observations.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchelbow.control.reflex import ReflexConfig, ReflexNormalizers, ReflexParams
from torchelbow.control.robot import PassiveCompensation, RobotGains
from torchelbow.control.trajectory import Trajectory
from torchelbow.conventions import n_steps as grid_steps
from torchelbow.conventions import step_time_s

__all__ = ["BaselineSetup", "baseline_setup", "PythonController", "NumpyController"]


@dataclass
class BaselineSetup:
    """Everything the baselines need, as plain numbers (derived once, outside the timings).

    ``trials``: what the setup was made from (ReflexParams or anything with ``.params``); ``B`` trials,
    ``R`` reflex muscles, ``M`` muscles, ``T`` steps.
    """

    trials: list[Any]
    h: float  # plant timestep, s
    n_steps: np.ndarray  # (B,) steps of each trial
    T: int  # steps of the batch (the longest trial)
    q0: np.ndarray  # (B,) initial joint angle, rad (the reference at t = 0)
    theta_ref: np.ndarray  # (T, B) reference clinical angle at t_k = k h, deg
    theta_dot_ref: np.ndarray  # (T, B) its velocity, deg/s
    robot: RobotGains
    gains: np.ndarray  # (B, 3, R): length, velocity, force gains
    lam: np.ndarray  # (B, 3, R): thresholds
    l_0: np.ndarray  # (B, R) normalisers
    l_r: np.ndarray
    v_max: np.ndarray
    f_max: np.ndarray
    reflex_ids: np.ndarray  # (R,) muscle indices of the reflex muscles
    muscle_act: np.ndarray  # (M,) actuator ids of the muscles
    motor_id: int
    motor_scale: float
    delay_whole: int  # the delay in steps: whole part
    delay_frac: float  # and fraction (linear interpolation between samples)
    history_len: int
    period_steps: int  # reflex update period in steps (zero-order hold in between)
    compensation: tuple[np.ndarray, np.ndarray] | None  # (angle_deg (N,), torque_nm (N,)) table, sorted
    n_act: int


def baseline_setup(plant, trajectory: Trajectory, trials: Sequence[Any], normalizers: ReflexNormalizers,
                   reflex: ReflexConfig | None = None, robot: RobotGains | None = None,
                   compensation: PassiveCompensation | None = None, steps: int | None = None) -> BaselineSetup:
    """The baselines' numbers for ``trials`` (one ReflexParams, or anything with ``.params``, per
    trial) on ``plant`` (its model and timestep), following ``trajectory`` (batch 1 or B), with
    ``normalizers`` ((R,) or (B, R) values), reflex timing ``reflex`` (a scalar delay), robot
    ``robot`` gains and an optional feed-forward ``compensation``. ``steps``: the batch's length
    (default: the longest trajectory's, ``conventions.n_steps``)."""
    reflex = reflex or ReflexConfig()
    robot = robot or RobotGains()
    model = plant.model
    h = float(plant.timestep)
    B = len(trials)
    if B == 0:
        raise ValueError("baseline_setup needs at least one trial")
    if trajectory.batch_size not in (1, B):
        raise ValueError(f"the trajectory's batch ({trajectory.batch_size}) must be 1 or len(trials)={B}")
    params = [t if isinstance(t, ReflexParams) else t.params for t in trials]
    R = len(reflex.muscles)
    if tuple(normalizers.muscles) != tuple(reflex.muscles):
        raise ValueError(f"normalizers are for {normalizers.muscles}, the reflex muscles are {reflex.muscles}")
    delay = torch.as_tensor(reflex.delay_s, dtype=torch.float64).detach()
    if delay.ndim != 0:
        raise ValueError("the baselines take one delay for all trials (a scalar ReflexConfig.delay_s)")

    duration = trajectory.duration_s(torch.float64, None).expand(B)
    n_steps = grid_steps(duration, h).numpy().astype(np.int64)
    T = int(n_steps.max()) if steps is None else int(steps)
    t = step_time_s(torch.arange(T, dtype=torch.float64), h)  # the reference path's clock
    theta, theta_dot = trajectory.reference(t.unsqueeze(1).expand(T, B).contiguous())
    theta, theta_dot = (x.expand(T, B).numpy().astype(np.float64) for x in (theta, theta_dot))

    def per_trial(names):
        return np.array([[np.broadcast_to(np.asarray(torch.as_tensor(getattr(p, n), dtype=torch.float64).detach()), (R,))
                          for n in names] for p in params])

    def norm(name):
        return np.broadcast_to(np.asarray(torch.as_tensor(getattr(normalizers, name), dtype=torch.float64).detach()),
                               (B, R)).copy()

    d = float(delay) / h
    history_len = int(math.floor(d + 1e-9)) + 2
    whole = min(math.floor(d + 1e-9), history_len - 2)
    if reflex.period_s is None:
        period = 1
    else:
        period = round(reflex.period_s / h)
        if abs(reflex.period_s / h - period) > 1e-9 or period < 1:
            raise ValueError(f"reflex period_s={reflex.period_s} must be a positive multiple of the plant timestep {h} s")
    table = None
    if compensation is not None:
        table = (compensation.angle_deg.numpy().astype(np.float64),
                 compensation.torque_nm.detach().cpu().numpy().astype(np.float64))
    q0 = np.radians(180.0 - theta[0])
    return BaselineSetup(
        trials=list(trials), h=h, n_steps=n_steps, T=T, q0=q0, theta_ref=theta, theta_dot_ref=theta_dot,
        robot=robot, gains=per_trial(ReflexParams.GAINS), lam=per_trial(ReflexParams.THRESHOLDS),
        l_0=norm("l_0"), l_r=norm("l_r"), v_max=norm("v_max"), f_max=norm("f_max"),
        reflex_ids=np.array([model.muscles.index(m) for m in reflex.muscles]),
        muscle_act=np.asarray(model.muscles.actuator_ids), motor_id=int(model.motors.actuator_ids[0]),
        motor_scale=float(model.motors.gear[0] * model.motors.gain[0]),
        delay_whole=int(whole), delay_frac=max(d - whole, 0.0), history_len=history_len, period_steps=period,
        compensation=table, n_act=model.n_actuators)


def _interp(angle: np.ndarray, torque: np.ndarray, x):
    """PassiveCompensation's interpolation (same operations): end values held outside the table."""
    x = np.clip(x, angle[0], angle[-1])
    i = np.clip(np.searchsorted(angle, x, side="right"), 1, len(angle) - 1)
    a0, a1, t0, t1 = angle[i - 1], angle[i], torque[i - 1], torque[i]
    return t0 + (t1 - t0) * (x - a0) / (a1 - a0)


class PythonController:
    """Reflex + robot controller of trial ``b`` in plain Python floats (the published code's loop):
    the same equations, constants and operation order as torchelbow's PositionController,
    ReflexLoop and EquationReflex.

    ``ctl(k, q, qdot, length, velocity, force) -> (torque_nm, excitation)``: step index ``k`` (calls
    in order from 0), joint angle (rad) and velocity, and per muscle (M sequences, model order) the
    actuator length, velocity and MuJoCo ``actuator_force``; returns the robot torque (MuJoCo sign)
    and the R reflex muscles' excitations in [0, 1].
    """

    def __init__(self, s: BaselineSetup, b: int):
        g = s.robot
        self.h = s.h
        self.theta_ref = s.theta_ref[:, b].tolist()
        self.theta_dot_ref = s.theta_dot_ref[:, b].tolist()
        self.g = g
        self.alpha = s.h / (g.derivative_filter_s + s.h)
        self.iq = self.iv = self.eq = self.ev = self.dq = self.dv = 0.0
        self.started = False
        R = len(s.reflex_ids)
        self.R = R
        gl, gv, gf = (s.gains[b, i].tolist() for i in range(3))
        ll, lv, lf = (s.lam[b, i].tolist() for i in range(3))
        self.law = []
        for r in range(R):
            l0, lr, vm, fm = (float(x[b, r]) for x in (s.l_0, s.l_r, s.v_max, s.f_max))
            self.law.append((gl[r], gv[r], gf[r], 3 * lr / (l0 + lr), l0 + ll[r] * lr, lv[r] * vm, lf[r] * fm,
                             l0 + lr, vm, fm))
        self.whole, self.frac = s.delay_whole, s.delay_frac
        self.period = s.period_steps
        self.held = [0.0] * R
        self.table = None if s.compensation is None else tuple(x.tolist() for x in s.compensation)
        self.history: collections.deque = collections.deque(maxlen=s.history_len)
        self.first: tuple[float, ...] = ()
        self.k = 0
        self.reflex_ids = s.reflex_ids.tolist()

    @staticmethod
    def _sign(x: float) -> float:
        return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)

    def _feedforward(self, q: float) -> float:
        angle, torque = self.table
        x = min(max(180.0 - math.degrees(q), angle[0]), angle[-1])
        i = min(max(next((j for j, a in enumerate(angle) if a > x), len(angle)), 1), len(angle) - 1)
        a0, a1, t0, t1 = angle[i - 1], angle[i], torque[i - 1], torque[i]
        return -(t0 + (t1 - t0) * (x - a0) / (a1 - a0))  # MuJoCo sign: it carries the passive resistance

    def __call__(self, k: int, q: float, qdot: float, length, velocity, force) -> tuple[float, list[float]]:
        if k != self.k:
            raise ValueError(f"PythonController: step {k} called after step {self.k - 1}; call steps in order from 0")
        # robot: cascaded PI with velocity feed-forward and anti-windup (torchelbow.control.robot)
        g, h = self.g, self.h
        theta, theta_dot = self.theta_ref[k], self.theta_dot_ref[k]  # sampled at t_k = k h
        q_ref, qdot_ref = math.radians(180.0 - theta), -math.radians(theta_dot)
        e_q = q_ref - q
        d_raw = (e_q - self.eq) / h if self.started else 0.0
        d_q = self.dq + self.alpha * (d_raw - self.dq)
        i_q = self.iq + h * e_q
        v_set = g.outer_kp * e_q + g.outer_ki * i_q + g.outer_kd * d_q
        if g.velocity_feedforward:
            v_set = v_set + qdot_ref
        e_v = v_set - qdot
        d_raw_v = (e_v - self.ev) / h if self.started else 0.0
        d_v = self.dv + self.alpha * (d_raw_v - self.dv)
        i_v_try = self.iv + h * e_v
        raw = g.inner_kp * e_v + g.inner_ki * i_v_try + g.inner_kd * d_v
        lim = g.torque_limit_nm
        winding = abs(raw) > lim and self._sign(e_v) == self._sign(raw)
        i_v = self.iv if winding else i_v_try
        raw = g.inner_kp * e_v + g.inner_ki * i_v + g.inner_kd * d_v
        torque = min(max(raw, -lim), lim)
        if self.table is not None:  # the feed-forward is added after the PID part's clip
            torque = torque + self._feedforward(q)
        self.iq, self.iv, self.eq, self.ev, self.dq, self.dv, self.started = i_q, i_v, e_q, e_v, d_q, d_v, True
        # reflex: delay line (samples before t0 = the plant at t0), equations E5-E9, ZOH, clip
        ids = self.reflex_ids
        sample = (tuple(length[i] for i in ids) + tuple(velocity[i] for i in ids)
                  + tuple(-force[i] for i in ids))
        if k == 0:
            self.first = sample
        self.history.append(sample)  # history[-1] is step k, history[j - k - 1] step j
        ka = k - self.whole
        a = self.history[ka - k - 1] if ka >= 0 else self.first
        b = self.history[ka - k - 2] if ka >= 1 else self.first
        self.k = k + 1
        R, fr = self.R, self.frac
        if k % self.period == 0:  # an update; in between the last one is held
            for r in range(R):
                gl, gv, gf, scale, lt, vt, ft, lsum, vm, fm = self.law[r]
                ln = a[r] * (1 - fr) + b[r] * fr
                vn = a[R + r] * (1 - fr) + b[R + r] * fr
                fn = a[2 * R + r] * (1 - fr) + b[2 * R + r] * fr
                r_l = max(ln - lt, 0.0) / lsum
                r_v = scale * max(vn - vt, 0.0) / vm
                r_f = scale * max(fn - ft, 0.0) / fm
                self.held[r] = gl * r_l + gv * r_v + gf * r_f
        return torque, [min(max(x, 0.0), 1.0) for x in self.held]


class NumpyController:
    """The same controller vectorised over the B trials in numpy (for ``mujoco.batch``).

    ``ctl(k, q (B,), qdot (B,), length, velocity, force (B, M)) -> (torque (B,), excitation (B, R))``.
    """

    def __init__(self, s: BaselineSetup):
        self.s, self.g, self.h = s, s.robot, s.h
        B = len(s.trials)
        self.alpha = s.h / (s.robot.derivative_filter_s + s.h)
        z = np.zeros(B)
        self.iq, self.iv, self.eq, self.ev, self.dq, self.dv = (z.copy() for _ in range(6))
        self.started = False
        gl, gv, gf = s.gains[:, 0], s.gains[:, 1], s.gains[:, 2]
        ll, lv, lf = s.lam[:, 0], s.lam[:, 1], s.lam[:, 2]
        self.gl, self.gv, self.gf = gl, gv, gf
        self.scale = 3 * s.l_r / (s.l_0 + s.l_r)
        self.lt = s.l_0 + ll * s.l_r
        self.vt = lv * s.v_max
        self.ft = lf * s.f_max
        self.lsum = s.l_0 + s.l_r
        R = len(s.reflex_ids)
        self.H = s.history_len
        self.history = np.zeros((self.H, 3, B, R))
        self.first = np.zeros((3, B, R))
        self.held = np.zeros((B, R))
        self.k = 0

    def __call__(self, k: int, q, qdot, length, velocity, force):
        if k != self.k:
            raise ValueError(f"NumpyController: step {k} called after step {self.k - 1}; call steps in order from 0")
        g, h, s = self.g, self.h, self.s
        theta, theta_dot = s.theta_ref[k], s.theta_dot_ref[k]  # sampled at t_k = k h
        q_ref, qdot_ref = np.radians(180.0 - theta), -np.radians(theta_dot)
        e_q = q_ref - q
        d_raw = (e_q - self.eq) / h if self.started else np.zeros_like(e_q)
        d_q = self.dq + self.alpha * (d_raw - self.dq)
        i_q = self.iq + h * e_q
        v_set = g.outer_kp * e_q + g.outer_ki * i_q + g.outer_kd * d_q
        if g.velocity_feedforward:
            v_set = v_set + qdot_ref
        e_v = v_set - qdot
        d_raw_v = (e_v - self.ev) / h if self.started else np.zeros_like(e_v)
        d_v = self.dv + self.alpha * (d_raw_v - self.dv)
        i_v_try = self.iv + h * e_v
        raw = g.inner_kp * e_v + g.inner_ki * i_v_try + g.inner_kd * d_v
        lim = g.torque_limit_nm
        winding = (np.abs(raw) > lim) & (np.sign(e_v) == np.sign(raw))
        i_v = np.where(winding, self.iv, i_v_try)
        raw = g.inner_kp * e_v + g.inner_ki * i_v + g.inner_kd * d_v
        torque = np.clip(raw, -lim, lim)
        if s.compensation is not None:  # the feed-forward is added after the PID part's clip
            torque = torque - _interp(*s.compensation, 180.0 - np.degrees(q))
        self.iq, self.iv, self.eq, self.ev, self.dq, self.dv, self.started = i_q, i_v, e_q, e_v, d_q, d_v, True
        ids = s.reflex_ids
        H = self.H
        fb = self.history[k % H]
        fb[0], fb[1], fb[2] = length[:, ids], velocity[:, ids], -force[:, ids]
        if k == 0:
            self.first[:] = fb
        ka = k - s.delay_whole
        a = self.history[ka % H] if ka >= 0 else self.first
        b = self.history[(ka - 1) % H] if ka - 1 >= 0 else self.first
        fr = s.delay_frac
        d = a * (1 - fr) + b * fr
        self.k = k + 1
        if k % s.period_steps == 0:  # an update; in between the last one is held
            r_l = np.maximum(d[0] - self.lt, 0.0) / self.lsum
            r_v = self.scale * np.maximum(d[1] - self.vt, 0.0) / s.v_max
            r_f = self.scale * np.maximum(d[2] - self.ft, 0.0) / s.f_max
            self.held = self.gl * r_l + self.gv * r_v + self.gf * r_f
        return torque, np.clip(self.held, 0.0, 1.0)
