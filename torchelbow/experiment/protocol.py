"""The paper's stretch experiment (docs/physics.md §5): robot + reflex closed loop, all trials one batch.

A *trial* is one stretch of one virtual patient (a reflex parameter set) at one velocity. Trials
of different durations share one batch; each trial's own length is kept in
``StretchResult.n_steps`` / ``valid`` and everything after its end is ignored by the analysis (the
extra steps only extend its final hold, they never feed back into other trials).

The same :class:`StretchController` drives the torch plant and the MuJoCo path of ``validate/``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch

from torchelbow.backends.mujoco import MujocoElbow
from torchelbow.sim.plant import ElbowPlant
from torchelbow.control.reflex import (
    DEFAULT_REFLEX_MUSCLES,
    PAPER_NORMALIZERS,
    EquationReflex,
    ReflexConfig,
    ConditionedReflexLaw,
    ReflexLaw,
    ReflexLoop,
    bind_reflex_law,
    ReflexNormalizers,
    ReflexParams,
    derive_normalizers,
    spasticity_preset,
)
from torchelbow.control.robot import PositionController, RobotGains, TorqueProfile
from torchelbow.sim.rollout import Record, check_record_fields, rollout
from torchelbow.sim.state import Observation
from torchelbow.control.trajectory import RampAndHold, Trajectory, TrajectoryError

__all__ = [
    "StretchProtocol",
    "Trial",
    "StretchController",
    "StretchResult",
    "paper_trials",
    "grid_trials",
    "run_stretch",
    "PAPER_VELOCITIES_DEG_S",
]

PAPER_VELOCITIES_DEG_S: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)


@dataclass(frozen=True)
class StretchProtocol:
    """Protocol settings (paper defaults). Angles are clinical elbow angles in degrees."""

    start_deg: float = 80.0
    end_deg: float = 160.0
    hold_before_s: float = 0.8
    hold_after_s: float = 0.5
    gravity: bool = False
    reflex: ReflexConfig = field(default_factory=ReflexConfig)
    normalizers: Literal["derived", "paper"] | ReflexNormalizers = "derived"
    robot: RobotGains = field(default_factory=RobotGains)
    max_velocity_deg_s: float = 180.0  # what the robot is allowed to be asked to track

    def check(self, joint_range_rad: tuple[float, float]) -> None:
        """Raise ``ValueError`` naming the parameter if the protocol cannot run on this joint."""
        lo_deg = 180.0 - math.degrees(joint_range_rad[1])
        hi_deg = 180.0 - math.degrees(joint_range_rad[0])
        for name in ("start_deg", "end_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and lo_deg <= v <= hi_deg):
                raise ValueError(f"{name}={v} must lie in the joint range [{lo_deg:.2f}, {hi_deg:.2f}] deg "
                                 "(clinical angle, 180 = extended)")
        if not self.start_deg < self.end_deg:
            raise ValueError(f"start_deg ({self.start_deg}) must be smaller than end_deg ({self.end_deg}): "
                             "a stretch extends the elbow")
        for name in ("hold_before_s", "hold_after_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be ≥ 0 s, got {v}")

    def check_velocity(self, velocity_deg_s: float) -> None:
        if not (math.isfinite(velocity_deg_s) and 0 < velocity_deg_s <= self.max_velocity_deg_s):
            raise ValueError(f"stretch velocity {velocity_deg_s} deg/s must lie in (0, {self.max_velocity_deg_s}] "
                             "deg/s (what the robot can track)")


@dataclass(frozen=True)
class Trial:
    """One stretch: a reflex parameter set at one velocity (deg/s)."""

    params: ReflexParams
    velocity_deg_s: float
    label: str = ""


def grid_trials(param_sets: Sequence[ReflexParams], velocities_deg_s: Sequence[float]) -> list[Trial]:
    """Every parameter set at every velocity (parameter-major order)."""
    return [Trial(p, float(v), p.model) for p in param_sets for v in velocities_deg_s]


def paper_trials(velocities_deg_s: Sequence[float] = PAPER_VELOCITIES_DEG_S) -> list[Trial]:
    """The paper's Table I sweep: 4 models × G = 1, 2, 3 (λ = 0.1) × velocities, the hybrid
    G = 2 λ = 0.35 case, and reflexes off at every velocity (passive baseline and viscous estimate)."""
    sets = [spasticity_preset(m, g) for m in ("length", "velocity", "force", "hybrid") for g in (1.0, 2.0, 3.0)]
    sets.append(spasticity_preset("hybrid", 2.0, 0.35))
    sets.append(spasticity_preset("none"))
    return grid_trials(sets, velocities_deg_s)


def _stack_params(trials: Sequence[Trial], n_reflex: int, dtype, device) -> ReflexParams:
    """One ReflexParams with (B, R) tensors from the trials' parameter sets."""
    out = {}
    for name in ReflexParams.GAINS + ReflexParams.THRESHOLDS:
        rows = [torch.as_tensor(getattr(t.params, name), dtype=dtype, device=device).expand(n_reflex) for t in trials]
        out[name] = torch.stack(rows)
    return ReflexParams(**out, model="batch")


class StretchController:
    """Robot on the motor + reflex loop on the muscles → MuJoCo ``ctrl`` (B, U).

    Works with any plant exposing ``model``, ``timestep``, ``n_muscles``, ``dtype`` and ``device``
    (the torch :class:`ElbowPlant` and :class:`~torchelbow.backends.mujoco.MujocoElbow`).
    """

    def __init__(self, plant, robot: PositionController | TorqueProfile, reflex: ReflexLoop | None = None):
        self.robot = robot
        self.reflex = reflex
        model = plant.model
        self.n_actuators = model.n_actuators
        self.muscle_ids = torch.as_tensor(model.muscles.actuator_ids, device=plant.device)
        self.motor_id = int(model.motors.actuator_ids[0])
        self.motor_scale = float(model.motors.gear[0] * model.motors.gain[0])

    def initial_state(self, batch_size: int, dtype: torch.dtype, device):
        reflex = self.reflex.initial_state(batch_size, dtype, device) if self.reflex is not None else None
        return self.robot.initial_state(batch_size, dtype, device), reflex

    def __call__(self, obs: Observation, state):
        robot_state, reflex_state = state
        torque, robot_state = self.robot(obs, robot_state)
        B = obs.q.shape[0]
        ctrl = torch.zeros(B, self.n_actuators, dtype=obs.q.dtype, device=obs.q.device)
        if self.reflex is not None:
            excitation, reflex_state = self.reflex(obs, reflex_state)
            ctrl = ctrl.index_copy(1, self.muscle_ids, excitation)
        ctrl = ctrl.index_copy(1, torch.tensor([self.motor_id], device=obs.q.device),
                               (torque / self.motor_scale).unsqueeze(1))
        return ctrl, (robot_state, reflex_state)


@dataclass
class StretchResult:
    """A batch of stretches. Series are (B, T); trial ``b`` is valid for ``k < n_steps[b]``.

    ``resistance_torque_nm`` is the torque the robot applies, reported positive when it opposes
    extension (the paper's sign: ``-motor_torque``).
    """

    trials: list[Trial]
    protocol: StretchProtocol
    record: Record
    n_steps: torch.Tensor  # (B,) long
    ramp_start_s: float
    ramp_end_s: torch.Tensor  # (B,)
    reference_deg: torch.Tensor  # (B, T) reference clinical angle
    reflex_muscles: tuple[str, ...]
    muscle_names: tuple[str, ...]
    torque_limit_nm: float
    backend: str
    muscle_ctrl_index: torch.Tensor  # (M,) columns of the muscles in ctrl

    @property
    def time_s(self) -> torch.Tensor:
        return self.record.time

    @property
    def angle_deg(self) -> torch.Tensor:
        return 180.0 - torch.rad2deg(self.record.q)

    @property
    def velocity_deg_s(self) -> torch.Tensor:
        return -torch.rad2deg(self.record.qdot)

    @property
    def resistance_torque_nm(self) -> torch.Tensor:
        return -self.record.motor_torque

    @property
    def valid(self) -> torch.Tensor:
        T = self.record.q.shape[1]
        return torch.arange(T, device=self.n_steps.device).unsqueeze(0) < self.n_steps.unsqueeze(1)

    @property
    def on_ramp(self) -> torch.Tensor:
        """(B, T) the constant-velocity part of each trial's reference."""
        t = self.record.time
        # the sample at ramp_end already has reference velocity 0: not part of the ramp
        return (t >= self.ramp_start_s) & (t < self.ramp_end_s.unsqueeze(1)) & self.valid

    @property
    def excitation(self) -> torch.Tensor:
        """(B, T, M) muscle excitation sent to the plant (after MuJoCo's ctrlrange clamp)."""
        return self.record.ctrl[..., self.muscle_ctrl_index]

    @property
    def saturated(self) -> torch.Tensor:
        """(B,) the robot hit its torque limit at some step of the trial."""
        hit = self.record.motor_torque.abs() >= self.torque_limit_nm * (1 - 1e-9)
        return (hit & self.valid).any(dim=1)


def _build_controller(plant, ref_plant: ElbowPlant, trials: Sequence[Trial], protocol: StretchProtocol,
                      trajectory: Trajectory, law: ReflexLaw | ConditionedReflexLaw | None, drive):
    dtype, device = ref_plant.dtype, ref_plant.device
    robot = PositionController(trajectory, plant.timestep, protocol.robot)
    cfg = protocol.reflex
    if isinstance(protocol.normalizers, ReflexNormalizers):
        norms = protocol.normalizers
    elif protocol.normalizers == "paper":
        if tuple(cfg.muscles) != PAPER_NORMALIZERS.muscles:
            raise ValueError(f"the 'paper' normalisers exist for {PAPER_NORMALIZERS.muscles} only; "
                             f"reflex muscles are {cfg.muscles}")
        norms = PAPER_NORMALIZERS
    elif protocol.normalizers == "derived":
        norms = derive_normalizers(ref_plant, cfg.muscles, protocol.start_deg, protocol.end_deg)
    else:
        raise ValueError(f"normalizers must be 'derived', 'paper' or ReflexNormalizers, got {protocol.normalizers!r}")
    if law is not None:  # a conditioned law (a neural reflex) is bound to these trials, a ReflexLaw used as is
        law = bind_reflex_law(law, [t.params for t in trials])
    else:
        if all(t.params.model == "none" for t in trials) and drive is None:
            return StretchController(plant, robot, None)
        params = _stack_params(trials, len(cfg.muscles), dtype, device)
        law = EquationReflex(params, norms, dtype=dtype, device=device)
    return StretchController(plant, robot, ReflexLoop(plant, law, cfg, drive))


def run_stretch(trials: Sequence[Trial], protocol: StretchProtocol | None = None, *,
                backend: Literal["torch", "mujoco"] = "torch", plant: ElbowPlant | None = None,
                trajectory: Trajectory | None = None, law: Callable | None = None,
                drive: Callable[[Observation], torch.Tensor] | None = None,
                dtype: torch.dtype = torch.float64, device: torch.device | str | None = None,
                compile: bool = False, checkpoint_every: int | None = None,
                record: Sequence[str] | None = None) -> StretchResult:
    """Run all ``trials`` as one batch and return their records.

    Args:
        trials: parameter set × velocity per batch element (see :func:`paper_trials`, :func:`grid_trials`).
        protocol: angles, holds, gravity, reflex timing, normalisers, robot gains.
        backend: ``"torch"`` (this package) or ``"mujoco"`` (:class:`~torchelbow.backends.mujoco.MujocoElbow`, float64 CPU).
        plant: a torch plant to reuse (its gravity must match the protocol).
        trajectory: replaces the ramp-and-hold (e.g. a ``RecordedTrajectory``); its batch must be
            1 or ``len(trials)``; velocities of the trials are then labels only.
        law: a reflex law replacing the equations (e.g. a neural reflex), same signature as
            :class:`~torchelbow.control.reflex.EquationReflex`.
        drive: supraspinal drive ``C``: ``f(obs) -> (B, M)`` (default relaxed, 0).
        compile, checkpoint_every: passed to :func:`~torchelbow.sim.rollout.rollout` (torch backend).
        record: the :data:`~torchelbow.sim.rollout.RECORD_FIELDS` to keep (default all; ``time`` is always
            kept). Recording less saves memory (a fit's backward keeps every recorded step) and
            time at large batch; the :class:`StretchResult` properties need ``q``, ``qdot`` and
            ``motor_torque``, the analysis also ``qacc``, the excitation plots ``ctrl``.
    """
    protocol = protocol or StretchProtocol()
    if not trials:
        raise ValueError("trials must not be empty")
    if plant is None:
        plant = ElbowPlant(gravity=protocol.gravity, dtype=dtype, device=device)
    elif plant.gravity_on != protocol.gravity:
        raise ValueError(f"the plant's gravity ({plant.gravity_on}) differs from the protocol's ({protocol.gravity})")
    protocol.check(plant.q_range)
    for name in protocol.reflex.muscles:
        plant.model.muscles.index(name)  # KeyError listing valid names
    B = len(trials)
    if trajectory is None:
        for t in trials:
            protocol.check_velocity(t.velocity_deg_s)
        trajectory = RampAndHold(protocol.start_deg, protocol.end_deg, tuple(t.velocity_deg_s for t in trials),
                                 protocol.hold_before_s, protocol.hold_after_s)
        ramp_start = protocol.hold_before_s
        ramp_end = ramp_start + trajectory.ramp_duration_s(plant.dtype, plant.device)
    else:
        if trajectory.batch_size not in (1, B):
            raise TrajectoryError(f"the trajectory's batch ({trajectory.batch_size}) must be 1 or len(trials)={B}")
        ramp_start = 0.0
        ramp_end = trajectory.duration_s(plant.dtype, plant.device).expand(B)
    h = plant.timestep
    duration = trajectory.duration_s(plant.dtype, plant.device).expand(B)
    n_steps = torch.ceil(duration / h - 1e-9).long() + 1
    T = int(n_steps.max())

    theta0, _ = trajectory.reference(torch.zeros(B, dtype=plant.dtype, device=plant.device))
    q0 = torch.deg2rad(180.0 - theta0)
    if backend == "torch":
        sim = plant
    elif backend == "mujoco":
        if plant.dtype != torch.float64 or plant.device.type != "cpu":
            raise ValueError(f"backend 'mujoco' runs in float64 on the CPU; got dtype {plant.dtype} on {plant.device}")

        sim = MujocoElbow(plant.model, gravity=protocol.gravity)
    else:
        raise ValueError(f"backend must be 'torch' or 'mujoco', got {backend!r}")
    controller = _build_controller(sim, plant, trials, protocol, trajectory, law, drive)
    state0 = plant.initial_state(q0, 0.0, 0.0)
    keep = check_record_fields(record)
    keep = None if keep is None else tuple(dict.fromkeys(("time", *keep)))  # the result's time axis
    if backend == "torch":
        record = rollout(plant, state0, controller=controller, n_steps=T, compile=compile,
                         checkpoint_every=checkpoint_every, record=keep)
    else:
        record = sim.rollout(state0, controller=controller, n_steps=T, record=keep)
    # trajectories broadcast a (T, B) time grid against their (B,) parameters
    reference = trajectory.reference(record.time.detach().T.contiguous())[0].T
    return StretchResult(list(trials), protocol, record, n_steps.to(record.q.device), ramp_start,
                         ramp_end.to(record.q.device), reference, tuple(protocol.reflex.muscles),
                         plant.muscle_names, protocol.robot.torque_limit_nm, backend,
                         torch.as_tensor(plant.model.muscles.actuator_ids, device=record.q.device))
