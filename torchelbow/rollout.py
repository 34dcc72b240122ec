"""Batched rollouts of the plant under a control sequence or a (stateful) controller.

``rollout`` is differentiable end to end: gradients flow to the initial state, the controls,
the plant's buffers made to require grad, and any controller parameters. The MuJoCo path in
``validate/`` returns the same :class:`Record` for the same inputs.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import torch
import torch.utils.checkpoint

from torchelbow.state import Observation, PlantState

__all__ = ["Controller", "Record", "rollout", "as_controller", "LimitWarning"]


class LimitWarning(UserWarning):
    """A rollout left the joint range, where MuJoCo's soft joint limit would act (not modelled)."""


@runtime_checkable
class Controller(Protocol):
    """A controller with its own state (delay lines, integrators, hidden states).

    ``initial_state(batch_size, dtype, device)`` → any pytree of tensors;
    ``__call__(obs, state)`` → ``(ctrl (B, U), next_state)``.
    """

    def initial_state(self, batch_size: int, dtype: torch.dtype, device: torch.device) -> Any: ...

    def __call__(self, obs: Observation, state: Any) -> tuple[torch.Tensor, Any]: ...


class _Stateless:
    def __init__(self, fn: Callable[[Observation], torch.Tensor]):
        self.fn = fn

    def initial_state(self, batch_size: int, dtype: torch.dtype, device: torch.device) -> None:
        return None

    def __call__(self, obs: Observation, state: None) -> tuple[torch.Tensor, None]:
        return self.fn(obs), None


def as_controller(controller: Controller | Callable[[Observation], torch.Tensor]) -> Controller:
    """Accept a :class:`Controller` or a plain ``f(obs) -> ctrl (B, U)`` callable."""
    if isinstance(controller, Controller):
        return controller
    if callable(controller):
        return _Stateless(controller)
    raise TypeError(f"controller must be callable, got {type(controller).__name__}")


@dataclass
class Record:
    """Time series of a rollout, every field shaped ``(B, T, ...)``; index ``k`` is the state at
    ``time[:, k]`` and the quantities computed there, from which step ``k`` advances (MuJoCo's
    ``mj_forward`` values before ``mj_step``). Units: s, rad, rad/s, m, m/s, N, N·m.

    Joint torques are positive towards flexion (increasing ``q``); ``motor_torque`` is the torque
    the robot applies to the joint. ``final_state`` is the state after the last step.
    ``left_joint_range`` (B,) marks rollouts whose ``q`` left the joint range at some step (the
    torch plant does not model MuJoCo's soft joint limit; such rollouts are not MuJoCo-exact).
    """

    time: torch.Tensor  # (B, T)
    q: torch.Tensor  # (B, T)
    qdot: torch.Tensor  # (B, T)
    act: torch.Tensor  # (B, T, M)
    muscle_length: torch.Tensor  # (B, T, M)
    muscle_velocity: torch.Tensor  # (B, T, M)
    muscle_moment: torch.Tensor  # (B, T, M)
    muscle_force: torch.Tensor  # (B, T, M) MuJoCo actuator_force (negative = pulling)
    muscle_torque: torch.Tensor  # (B, T, M)
    ctrl: torch.Tensor  # (B, T, U) after the ctrlrange clamp
    actuator_force: torch.Tensor  # (B, T, U)
    motor_torque: torch.Tensor  # (B, T)
    joint_torque: torch.Tensor  # (B, T) everything but damping
    qacc: torch.Tensor  # (B, T)
    final_state: PlantState
    left_joint_range: torch.Tensor  # (B,) bool

    def series(self) -> dict[str, torch.Tensor]:
        """The (B, T, ...) fields by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name not in ("final_state", "left_joint_range")}

    def detach(self) -> Record:
        out = {k: v.detach() for k, v in self.series().items()}
        return Record(**out, final_state=PlantState(*(x.detach() for x in self.final_state)),
                      left_joint_range=self.left_joint_range)


_STEP_FIELDS = ("ctrl", "actuator_force", "motor_torque", "joint_torque", "qacc")
_OBS_FIELDS = ("time", "q", "qdot", "act", "muscle_length", "muscle_velocity", "muscle_moment", "muscle_force",
               "muscle_torque")


def stack_record(obs_list: list[Observation], steps: list[dict[str, torch.Tensor]], final_state: PlantState,
                 q_range: tuple[float, float] | None) -> Record:
    """Assemble per-step values into a :class:`Record` (shared by the torch and MuJoCo paths)."""
    series = {name: torch.stack([getattr(o, name) for o in obs_list], dim=1) for name in _OBS_FIELDS}
    series.update({name: torch.stack([s[name] for s in steps], dim=1) for name in _STEP_FIELDS})
    if q_range is not None:
        lo, hi = q_range
        all_q = torch.cat([series["q"], final_state.q.unsqueeze(1)], dim=1).detach()
        left = ((all_q < lo) | (all_q > hi)).any(dim=1)
    else:
        left = torch.zeros(final_state.q.shape[0], dtype=torch.bool, device=final_state.q.device)
    return Record(**series, final_state=final_state, left_joint_range=left)


def _closed_loop_step(plant, ctl, state: PlantState, ctl_state, time: torch.Tensor):
    """observe → controller → advance; the unit that ``compile=True`` hands to ``torch.compile``."""
    obs = plant.observe(state, time)
    ctrl, ctl_state = ctl(obs, ctl_state)
    res = plant.advance(state, ctrl, obs)
    return res.next_state, ctl_state, obs, {name: getattr(res, name) for name in _STEP_FIELDS}


def _open_loop_step(plant, ctrl: torch.Tensor, state: PlantState, ctl_state, time: torch.Tensor):
    res = plant.step(state, ctrl, time)
    return res.next_state, None, res.observation, {name: getattr(res, name) for name in _STEP_FIELDS}


_COMPILED: dict[str, Callable] = {}


def _compiled(name: str, fn: Callable) -> Callable:
    """One ``torch.compile`` wrapper per step kind, shared by all rollouts: new plants/controllers
    of the same structure and batch size reuse its graphs (tensors are graph inputs, not constants)."""
    if name not in _COMPILED:
        # Inductor's vectorised CPU code for the float64 backward of this step corrupts the heap in
        # torch 2.13 ("free(): invalid next size", tests/test_compiled.py); scalar C++ code is correct.
        _COMPILED[name] = torch.compile(fn, dynamic=False, options={"cpp.vec_isa_ok": False})
    return _COMPILED[name]


def rollout(plant, initial_state: PlantState, controls: torch.Tensor | None = None, *,
            controller: Controller | Callable[[Observation], torch.Tensor] | None = None,
            n_steps: int | None = None, start_time: float = 0.0, compile: bool = False,
            checkpoint_every: int | None = None) -> Record:
    """Run the torch plant for ``T`` steps.

    Args:
        plant: an :class:`~torchelbow.plant.ElbowPlant`.
        initial_state: :class:`PlantState` with batch ``B``.
        controls: (B, T, U) open-loop controls in actuator order, or ``None`` with ``controller``.
        controller: closed loop: a :class:`Controller` or ``f(obs) -> ctrl (B, U)``; needs ``n_steps``.
        start_time: time of the first step, s.
        compile: run each step through ``torch.compile`` (one fused graph per step, forward and
            backward). The first call for a new batch size/dtype/structure compiles (tens of seconds
            on CPU); it pays off for repeated rollouts (fitting, training, sweeps), not for one.
        checkpoint_every: gradient checkpointing: keep only every ``checkpoint_every``-th state for
            backward and recompute the steps in between (memory ∝ T / checkpoint_every instead of T).

    Returns:
        A :class:`Record` with ``T`` entries per series.

    Raises:
        ValueError/TypeError: bad shapes, dtypes, NaN/inf in the state or controls, or a
            controller output that is not finite (named with its step).
    """
    plant.check_state(initial_state)
    B = initial_state.q.shape[0]
    if (controls is None) == (controller is None):
        raise ValueError("give exactly one of controls (B, T, U) or controller")
    if controls is not None:
        plant.check_ctrl(controls, B, "controls")
        if controls.ndim != 3:
            raise ValueError(f"controls must have shape (B, T, U), got {tuple(controls.shape)}")
        if n_steps is not None and n_steps != controls.shape[1]:
            raise ValueError(f"n_steps={n_steps} disagrees with controls.shape[1]={controls.shape[1]}")
        n_steps = controls.shape[1]
    elif n_steps is None or int(n_steps) < 1:
        raise ValueError(f"n_steps must be a positive integer with a controller, got {n_steps}")
    if checkpoint_every is not None and int(checkpoint_every) < 1:
        raise ValueError(f"checkpoint_every must be a positive number of steps or None, got {checkpoint_every}")
    n_steps = int(n_steps)
    ctl = as_controller(controller) if controller is not None else None
    ctl_state = ctl.initial_state(B, plant.dtype, plant.device) if ctl is not None else None
    h = plant.timestep
    times = start_time + h * torch.arange(n_steps, dtype=plant.dtype, device=plant.device)

    if ctl is not None:
        step_fn = _compiled("closed", _closed_loop_step) if compile else _closed_loop_step
        one_step = lambda k, state, cs: step_fn(plant, ctl, state, cs, times[k])  # noqa: E731
    else:
        step_fn = _compiled("open", _open_loop_step) if compile else _open_loop_step
        one_step = lambda k, state, cs: step_fn(plant, controls[:, k], state, cs, times[k])  # noqa: E731

    def run(k0: int, k1: int, state, cs):
        obs_chunk, step_chunk = [], []
        for k in range(k0, k1):
            state, cs, obs, fields_k = one_step(k, state, cs)
            obs_chunk.append(obs)
            step_chunk.append(fields_k)
        return state, cs, obs_chunk, step_chunk

    state = initial_state
    obs_list: list[Observation] = []
    steps: list[dict[str, torch.Tensor]] = []
    chunk = n_steps if checkpoint_every is None else int(checkpoint_every)
    for k0 in range(0, n_steps, chunk):
        k1 = min(n_steps, k0 + chunk)
        if checkpoint_every is None or not torch.is_grad_enabled():
            state, ctl_state, obs_chunk, step_chunk = run(k0, k1, state, ctl_state)
        else:
            state, ctl_state, obs_chunk, step_chunk = torch.utils.checkpoint.checkpoint(
                run, k0, k1, state, ctl_state, use_reentrant=False)
        obs_list += obs_chunk
        steps += step_chunk
    record = stack_record(obs_list, steps, state, plant.q_range if plant.joint_limited else None)
    if ctl is not None:
        bad = ~torch.isfinite(record.ctrl.detach()).all(dim=-1)
        if bool(bad.any()):
            b, k = (int(i) for i in bad.nonzero()[0])
            raise ValueError(f"the controller returned NaN/inf at step {k} (t = {start_time + k * h:.4f} s), batch {b}")
    if bool(record.left_joint_range.any()):
        n = int(record.left_joint_range.sum())
        warnings.warn(f"{n} of {B} rollouts left the joint range {plant.q_range} rad; MuJoCo's soft joint "
                      "limit is not modelled, so those rollouts are not MuJoCo-exact (see Record.left_joint_range)",
                      LimitWarning, stacklevel=2)
    return record
