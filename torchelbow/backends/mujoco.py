"""The MuJoCo reference path: the same MJCF stepped by ``mujoco``, same inputs, same Record.

Each batch element has its own ``MjData``. Per step: ``mj_step1`` (positions, velocities) and
``mj_fwdActuation`` give the observation (muscle forces depend on the activation, not on the
new control), the controller (the very same torch code as on the torch path) returns ``ctrl``,
and ``mj_step2`` applies it and integrates. After ``mj_step2`` the data hold the forces of that
step, which are recorded.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np
import torch

from torchelbow.conventions import step_time_s
from torchelbow.model.mjcf import ElbowModel
from torchelbow.sim.load import load_model
from torchelbow.sim.plant import check_state
from torchelbow.sim.rollout import (
    MAX_STEPS,
    Controller,
    Record,
    as_controller,
    check_n_steps,
    check_record_fields,
    stack_record,
)
from torchelbow.sim.state import Observation, PlantState

__all__ = ["MujocoElbow"]


class MujocoElbow:
    """MuJoCo counterpart of :class:`torchelbow.sim.plant.ElbowPlant` (float64, CPU); a
    :class:`~torchelbow.backends.simulator.Simulator`.

    Args:
        model: parsed model, MJCF path, or ``None`` for the project's model.
        gravity: as for the torch plant (``None`` keeps the file's setting).
    """

    name = "mujoco"
    #: steps between two ``progress`` calls
    progress_every = 100

    def __init__(self, model: ElbowModel | str | None = None, *, gravity: bool | None = None):
        if not isinstance(model, ElbowModel):
            model = load_model(model)
        self.model = model
        self.mj_model = mujoco.MjModel.from_xml_path(str(model.path)) if model.path else model.mj_model.__copy__()
        if gravity is not None:
            if gravity:
                self.mj_model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
            else:
                self.mj_model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
        self.timestep = float(self.mj_model.opt.timestep)
        self.muscle_ids = np.asarray(model.muscles.actuator_ids)
        self.motor_ids = np.asarray(model.motors.actuator_ids)
        self.tendon_ids = np.array([mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_TENDON, t.name)
                                    for t in model.tendons])
        self.n_muscles = len(self.muscle_ids)
        self.n_actuators = self.mj_model.nu
        self.dtype = torch.float64
        self.device = torch.device("cpu")
        self.q_range = model.joint.range_rad

    def _datas(self, state: PlantState) -> list[mujoco.MjData]:
        q, qdot, act = (x.detach().cpu().numpy().astype(np.float64) for x in state)
        datas = []
        for b in range(q.shape[0]):
            d = mujoco.MjData(self.mj_model)
            d.qpos[0], d.qvel[0] = q[b], qdot[b]
            d.act[:] = act[b]  # muscles are the only stateful actuators (checked by the parser)
            datas.append(d)
        return datas

    def _observe(self, datas: list[mujoco.MjData]) -> tuple[Observation, np.ndarray]:
        m = self.mj_model
        rows = []
        for d in datas:
            mujoco.mj_step1(m, d)
            mujoco.mj_fwdActuation(m, d)
            rows.append(np.concatenate([[d.time, d.qpos[0], d.qvel[0]], d.act, d.actuator_length[self.muscle_ids],
                                        d.actuator_velocity[self.muscle_ids], d.actuator_moment[self.muscle_ids],
                                        d.actuator_force[self.muscle_ids],
                                        [d.qfrc_passive[0] - d.qfrc_damper[0] - d.qfrc_bias[0]]]))
        a = torch.as_tensor(np.array(rows))
        M = self.n_muscles
        cols = np.cumsum([0, 1, 1, 1, M, M, M, M, M, 1])
        part = [a[:, cols[i]:cols[i + 1]] for i in range(len(cols) - 1)]
        obs = Observation(time=part[0][:, 0], q=part[1][:, 0], qdot=part[2][:, 0], act=part[3], muscle_length=part[4],
                          muscle_velocity=part[5], muscle_moment=part[6], muscle_force=part[7],
                          muscle_torque=part[6] * part[7], passive_torque=part[8][:, 0])
        return obs, a

    def rollout(self, initial_state: PlantState, controls: torch.Tensor | None = None, *,
                controller: Controller | Callable[[Observation], torch.Tensor] | None = None,
                n_steps: int | None = None, start_time: float = 0.0, record: Sequence[str] | None = None,
                progress: Callable[[int, int], None] | None = None) -> Record:
        """Same contract as :func:`torchelbow.sim.rollout.rollout` (``record``: the fields to keep;
        ``progress(steps_done, n_steps)`` after every :attr:`progress_every` steps and at the end)."""
        if (controls is None) == (controller is None):
            raise ValueError("give exactly one of controls (B, T, U) or controller")
        record = check_record_fields(record)
        # the same checks as the torch plant (any float dtype: MuJoCo computes in float64)
        q = getattr(initial_state, "q", None)
        check_state(initial_state, n_muscles=self.n_muscles, dtype=getattr(q, "dtype", torch.float64),
                    device=getattr(q, "device", self.device),
                    q_range=self.q_range if self.model.joint.limited else None)
        B = initial_state.q.shape[0]
        if controls is not None:
            if not isinstance(controls, torch.Tensor):
                raise TypeError(f"controls must be a torch.Tensor, got {type(controls).__name__}")
            if controls.ndim != 3 or controls.shape[0] != B or controls.shape[2] != self.n_actuators:
                raise ValueError(f"controls must have shape (B={B}, T, U={self.n_actuators}), got {tuple(controls.shape)}")
            if not bool(torch.isfinite(controls).all()):
                raise ValueError("controls contains NaN or inf")
            n_steps = controls.shape[1]
            ctrl_np = controls.detach().cpu().numpy().astype(np.float64)
        elif n_steps is None:
            raise ValueError(f"n_steps (an integer in [1, {MAX_STEPS}]) is required with a controller")
        n_steps = check_n_steps(n_steps)  # the torch rollout's check: same errors on both simulators
        ctl = as_controller(controller) if controller is not None else None
        ctl_state = ctl.initial_state(B, self.dtype, self.device) if ctl is not None else None
        datas = self._datas(initial_state)
        m = self.mj_model
        obs_list, steps = [], []
        for k in range(int(n_steps)):
            # the clock is step index × timestep (torchelbow.conventions), never MuJoCo's accumulated
            # ``d.time += h``: that drifts (2.7999999999999132 after 1400 steps of 2 ms) and moves
            # a ramp's end, on the 2 ms grid, one step away from the torch plant's
            t_k = start_time + step_time_s(k, self.timestep)
            for d in datas:
                d.time = t_k
            obs, _ = self._observe(datas)
            if ctl is not None:
                ctrl_t, ctl_state = ctl(obs, ctl_state)
                ctrl_k = ctrl_t.detach().cpu().numpy().astype(np.float64)
                if ctrl_k.shape != (B, self.n_actuators):
                    raise ValueError(f"the controller returned shape {ctrl_k.shape} at step {k}; expected "
                                     f"(B={B}, U={self.n_actuators})")
                if not np.isfinite(ctrl_k).all():
                    b = int(np.flatnonzero(~np.isfinite(ctrl_k).all(axis=1))[0])
                    raise ValueError(f"the controller returned NaN/inf at step {k} "
                                     f"(t = {t_k:.4f} s), batch {b}")
            else:
                ctrl_k = ctrl_np[:, k]
            out = np.empty((B, 2 * self.n_actuators + 3))
            for b, d in enumerate(datas):
                d.ctrl[:] = ctrl_k[b]
                mujoco.mj_step2(m, d)
                # d.ctrl is not clamped in place; MuJoCo clamps inside mj_fwdActuation
                lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
                clamped = np.where(m.actuator_ctrllimited.astype(bool), np.clip(d.ctrl, lo, hi), d.ctrl)
                motor_torque = float(np.sum(d.actuator_moment[self.motor_ids] * d.actuator_force[self.motor_ids]))
                joint_torque = (d.qfrc_actuator[0] + d.qfrc_passive[0] - d.qfrc_damper[0] - d.qfrc_bias[0]
                                + d.qfrc_applied[0] + d.qfrc_constraint[0])
                qacc = (d.qvel[0] - float(obs.qdot[b])) / self.timestep  # the acceleration Euler integrated
                out[b] = np.concatenate([clamped, d.actuator_force, [motor_torque, joint_torque, qacc]])
            t = torch.as_tensor(out)
            U = self.n_actuators
            steps.append({"ctrl": t[:, :U], "actuator_force": t[:, U:2 * U], "motor_torque": t[:, 2 * U],
                          "joint_torque": t[:, 2 * U + 1], "qacc": t[:, 2 * U + 2]})
            obs_list.append(obs)
            if progress is not None and ((k + 1) % self.progress_every == 0 or k + 1 == int(n_steps)):
                progress(k + 1, int(n_steps))
        final = PlantState(torch.tensor([d.qpos[0] for d in datas]), torch.tensor([d.qvel[0] for d in datas]),
                           torch.tensor(np.array([d.act.copy() for d in datas])))
        return stack_record(obs_list, steps, final, self.q_range, record)
