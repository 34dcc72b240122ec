"""What a rollout returns: the :class:`Record` of its time series (shared by the torch and MuJoCo paths)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch

from torchelbow.sim.state import Observation, PlantState

__all__ = ["Record", "RECORD_FIELDS", "OBS_FIELDS", "STEP_FIELDS", "check_record_fields", "stack_record"]


@dataclass
class Record:
    """Time series of a rollout, every field shaped ``(B, T, ...)``; index ``k`` is the state at
    ``time[:, k]`` and the quantities computed there, from which step ``k`` advances (MuJoCo's
    ``mj_forward`` values before ``mj_step``). Units: s, rad, rad/s, m, m/s, N, N·m.

    Joint torques are positive towards flexion (increasing ``q``); ``motor_torque`` is the torque
    the robot applies to the joint. ``final_state`` is the state after the last step.
    ``left_joint_range`` (B,) marks rollouts whose ``q`` left the joint range at some step (the
    torch plant does not model MuJoCo's soft joint limit; such rollouts are not MuJoCo-exact).
    A rollout asked to record only some fields (``rollout(..., record=...)``) has ``None`` in the
    others.
    """

    time: torch.Tensor | None  # (B, T)
    q: torch.Tensor | None  # (B, T)
    qdot: torch.Tensor | None  # (B, T)
    act: torch.Tensor | None  # (B, T, M)
    muscle_length: torch.Tensor | None  # (B, T, M)
    muscle_velocity: torch.Tensor | None  # (B, T, M)
    muscle_moment: torch.Tensor | None  # (B, T, M)
    muscle_force: torch.Tensor | None  # (B, T, M) MuJoCo actuator_force (negative = pulling)
    muscle_torque: torch.Tensor | None  # (B, T, M)
    ctrl: torch.Tensor | None  # (B, T, U) after the ctrlrange clamp
    actuator_force: torch.Tensor | None  # (B, T, U)
    motor_torque: torch.Tensor | None  # (B, T)
    joint_torque: torch.Tensor | None  # (B, T) everything but damping
    qacc: torch.Tensor | None  # (B, T)
    final_state: PlantState
    left_joint_range: torch.Tensor  # (B,) bool

    def series(self) -> dict[str, torch.Tensor]:
        """The recorded (B, T, ...) fields by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name not in ("final_state", "left_joint_range") and getattr(self, f.name) is not None}

    def detach(self) -> Record:
        out = {f: None for f in RECORD_FIELDS}
        out.update({k: v.detach() for k, v in self.series().items()})
        return Record(**out, final_state=PlantState(*(x.detach() for x in self.final_state)),
                      left_joint_range=self.left_joint_range)


#: fields of :class:`Record` taken from the step's :class:`~torchelbow.sim.state.Observation`
OBS_FIELDS = ("time", "q", "qdot", "act", "muscle_length", "muscle_velocity", "muscle_moment", "muscle_force",
              "muscle_torque")
#: fields of :class:`Record` taken from the step's :class:`~torchelbow.sim.plant.StepResult`
STEP_FIELDS = ("ctrl", "actuator_force", "motor_torque", "joint_torque", "qacc")
#: The time-series fields of a :class:`Record`, the names ``rollout(..., record=...)`` accepts.
RECORD_FIELDS = OBS_FIELDS + STEP_FIELDS


def check_record_fields(record: Sequence[str] | str | None) -> tuple[str, ...] | None:
    """``record=`` of a rollout as a tuple of :data:`RECORD_FIELDS` (``None``: all); unknown names are errors."""
    if record is None:
        return None
    record = (record,) if isinstance(record, str) else tuple(record)
    unknown = [f for f in record if f not in RECORD_FIELDS]
    if unknown:
        raise ValueError(f"record: unknown field(s) {unknown}; choose from {list(RECORD_FIELDS)}")
    return record


def stack_record(obs_list: list[Observation], steps: list[dict[str, torch.Tensor]], final_state: PlantState,
                 q_range: tuple[float, float] | None, record: Sequence[str] | None = None) -> Record:
    """Assemble per-step values into a :class:`Record` (the MuJoCo path's); ``record``: the fields
    to keep (default all)."""
    keep = set(RECORD_FIELDS if record is None else record)
    series: dict[str, torch.Tensor | None] = {name: None for name in RECORD_FIELDS}
    series.update({name: torch.stack([getattr(o, name) for o in obs_list], dim=1) for name in OBS_FIELDS
                   if name in keep})
    series.update({name: torch.stack([s[name] for s in steps], dim=1) for name in STEP_FIELDS if name in keep})
    if q_range is not None:
        lo, hi = q_range
        all_q = torch.stack([o.q.detach() for o in obs_list] + [final_state.q.detach()], dim=1)
        left = ((all_q < lo) | (all_q > hi)).any(dim=1)
    else:
        left = torch.zeros(final_state.q.shape[0], dtype=torch.bool, device=final_state.q.device)
    return Record(**series, final_state=final_state, left_joint_range=left)
