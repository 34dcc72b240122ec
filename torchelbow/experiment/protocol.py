"""The paper's stretch experiment (docs/physics.md §5): robot + reflex closed loop, all trials one batch.

A *trial* is one stretch of one virtual patient (a reflex parameter set) at one velocity. Trials
of different durations share one batch; each trial's own length is kept in
``StretchResult.n_steps`` / ``valid`` and everything after its end is ignored by the analysis (the
extra steps only extend its final hold, they never feed back into other trials).

The same :class:`StretchController` drives every :class:`~torchelbow.backends.simulator.Simulator`
(the torch plant and the MuJoCo backend), on one clock (``torchelbow.conventions.step_time_s``).

Profiles
--------
The paper's text and the code that made its figures differ; both are named protocol profiles
(:func:`protocol_profile`, :meth:`StretchProtocol.published`, :meth:`StretchProtocol.physiological`):

* ``published`` — how the published figures were made (the authors' code): reflex updated every
  20 ms with zero-order hold and no feedback delay, the paper's normalisers, force threshold
  λ_f = 0, the recorded robot trajectory of each velocity where one is shipped (else the smooth
  ramp), the robot's passive-torque feed-forward on, and the reflex torque read as the robot's
  feedback (PID) torque minus the same run with reflexes off.
* ``physiological`` — the paper's text: 30 ms feedback delay, reflex updated every plant step,
  normalisers derived from the model and the protocol, λ_f = 0.1 (Table I), the smooth ramp, no
  feed-forward, the reflex torque by the torque decomposition (docs/physics.md §5).

``StretchProtocol()`` itself is ``custom``: the smooth ramp-and-hold (``ramp="smooth"``: constant
velocity with finite-acceleration blends, blend time ``accel_time_s``, by default close to the
recordings) and the physiological reflex timing. The instantaneous velocity step of the earlier
releases stays available as ``ramp="step"``; its start transient (the robot's acceleration spike)
shows up in a reflexes-off stretch's torque as if it were a reflex, which the smooth ramp avoids.

Work limits
-----------
Everything is validated before any simulation (:func:`validate_stretch`): every option with its
own name and range, and the work: a trial longer than ``WorkLimits.max_steps_per_trial`` steps or
a batch whose record would take more than ``WorkLimits.max_record_bytes`` is refused with the number
and the option that raises it (``StretchProtocol(limits=WorkLimits(...))`` lifts them).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch

from torchelbow.backends.mujoco import MujocoElbow
from torchelbow.backends.simulator import ProgressCallback, Simulator, TorchSimulator
from torchelbow.conventions import (
    check_dtype,
    clinical_deg_to_joint_rad,
    joint_rad_to_clinical_deg,
    n_steps as grid_steps,
    resolve_device,
    step_time_s,
)
from torchelbow.sim.plant import ElbowPlant, gather_ctrl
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
from torchelbow.sim.rollout import RECORD_FIELDS, Record, check_record_fields
from torchelbow.sim.state import Observation
from torchelbow.control.trajectory import PerTrialTrajectory, RampAndHold, Trajectory, TrajectoryError, check_speed_limit

__all__ = [
    "ProfileName",
    "RampKind",
    "ReflexTorqueDefinition",
    "WorkLimits",
    "WorkEstimate",
    "protocol_profile",
    "validate_stretch",
    "protocol_trajectory",
    "calibrate_passive_compensation",
    "FIG5_HYBRID_VARIANTS",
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

ProfileName = Literal["published", "physiological", "custom"]
#: ``recorded``: the shipped robot recording of each trial's velocity where one exists, else the
#: smooth ramp; ``smooth``: constant velocity with finite-acceleration blends; ``step``: the
#: instantaneous velocity step (ideal ramp-and-hold).
RampKind = Literal["recorded", "smooth", "step"]
#: How the reflex torque T_s is read from a stretch (:func:`torchelbow.experiment.analysis.reflex_torque`).
ReflexTorqueDefinition = Literal["decomposition", "reflex-off difference"]

#: The Fig. 5 hybrid variants (G, λ) at 90 °/s; (2, 0.35) is the paper's best match to McPherson 2019.
FIG5_HYBRID_VARIANTS: tuple[tuple[float, float], ...] = ((1.0, 0.2), (1.0, 0.35), (2.0, 0.35))


@dataclass(frozen=True)
class WorkLimits:
    """What one :func:`run_stretch` may be asked to do (checked before any simulation).

    ``max_steps_per_trial``: plant steps of the longest trial (default 500,000 = 1,000 s of simulated
    time at 2 ms; the paper's slowest stretch has 9,151). ``max_record_bytes``: the memory the
    recorded series of the whole batch would take (default 16 GiB; the paper sweep takes 0.26 GB).
    """

    max_steps_per_trial: int = 500_000
    max_record_bytes: int = 16 * 2**30

    def __post_init__(self) -> None:
        for name in ("max_steps_per_trial", "max_record_bytes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"WorkLimits.{name} must be a positive integer, got {v!r}")


@dataclass(frozen=True)
class StretchProtocol:
    """Protocol settings. Angles are clinical elbow angles in degrees (180 = extended).

    Geometry: ``start_deg`` < ``end_deg`` inside the joint range, holds before/after the ramp (s),
    ``gravity``. Reflex: ``reflex`` (delay, update period, muscles), ``normalizers`` (``"derived"``
    from the model and protocol, ``"paper"``'s table, or a :class:`ReflexNormalizers`),
    ``force_threshold`` (λ_f of the force-model presets :func:`paper_trials` builds). Robot:
    ``robot`` gains, ``max_velocity_deg_s`` (what it may be asked to track, recorded trajectories
    included), ``ramp`` (:data:`RampKind`; default ``"smooth"``, ``"step"`` is the instantaneous
    velocity step), ``accel_time_s`` (the smooth ramp's blend time; ``None``:
    the trajectory's default, close to the recordings), ``passive_compensation`` (the robot's
    passive-torque feed-forward: ``None``; ``"model"``, calibrated from the model by
    :func:`calibrate_passive_compensation`; a CSV path ``angle_deg,torque_nm``; or a
    ``PassiveCompensation`` table). Analysis: ``reflex_torque`` (:data:`ReflexTorqueDefinition`).
    ``limits``: :class:`WorkLimits`. ``profile``: the name of the profile these settings came from.
    """

    start_deg: float = 80.0
    end_deg: float = 160.0
    hold_before_s: float = 0.8
    hold_after_s: float = 0.5
    gravity: bool = False
    reflex: ReflexConfig = field(default_factory=ReflexConfig)
    normalizers: Literal["derived", "paper"] | ReflexNormalizers = "derived"
    robot: RobotGains = field(default_factory=RobotGains)
    max_velocity_deg_s: float = 180.0  # what the robot is allowed to be asked to track
    ramp: RampKind = "smooth"
    accel_time_s: float | None = None
    passive_compensation: object = None
    force_threshold: float = 0.1
    reflex_torque: ReflexTorqueDefinition = "decomposition"
    limits: WorkLimits = field(default_factory=WorkLimits)
    profile: ProfileName = "custom"

    # ------------------------------------------------------------------ profiles
    @classmethod
    def published(cls, **overrides) -> StretchProtocol:
        """The settings of the published figures (module docstring); ``overrides`` replace fields
        (the profile name stays; :meth:`profile_deviations` lists what differs from it)."""
        return replace(_profile_settings("published"), **overrides)

    @classmethod
    def physiological(cls, **overrides) -> StretchProtocol:
        """The paper's text (module docstring); ``overrides`` as for :meth:`published`."""
        return replace(_profile_settings("physiological"), **overrides)

    def profile_deviations(self) -> dict[str, tuple[object, object]]:
        """The profile-defining settings that differ from the named profile: ``{name: (profile's, this)}``
        (empty for ``custom`` and for an unchanged profile). A resolved compensation table counts as
        the profile's ``"model"`` calibration."""
        if self.profile == "custom":
            return {}
        ref = _profile_settings(self.profile)
        out: dict[str, tuple[object, object]] = {}
        for name in _PROFILE_FIELDS:
            a, b = _dotted(ref, name), _dotted(self, name)
            if name == "passive_compensation":
                a, b = a is not None, b is not None
            elif name == "reflex.delay_s":
                a, b = float(torch.as_tensor(a).detach().max()), float(torch.as_tensor(b).detach().max())
            if a != b:
                out[name] = (_dotted(ref, name), _dotted(self, name))
        return out

    # ------------------------------------------------------------------ checks
    def check(self, joint_range_rad: tuple[float, float], timestep_s: float | None = None) -> None:
        """Raise ``ValueError``/``TypeError`` naming the option and its allowed range if the protocol
        cannot run on this joint (``timestep_s``: the plant step, for the reflex period)."""
        lo_deg = joint_rad_to_clinical_deg(joint_range_rad[1])
        hi_deg = joint_rad_to_clinical_deg(joint_range_rad[0])
        for name in ("start_deg", "end_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"{name} must be a number (deg), got {type(v).__name__}")
            if not (math.isfinite(v) and lo_deg <= v <= hi_deg):
                raise ValueError(f"{name}={v} must lie in the joint range [{lo_deg:.2f}, {hi_deg:.2f}] deg "
                                 "(clinical angle, 180 = extended)")
        if not self.start_deg < self.end_deg:
            raise ValueError(f"start_deg ({self.start_deg}) must be smaller than end_deg ({self.end_deg}): "
                             "a stretch extends the elbow")
        for name in ("hold_before_s", "hold_after_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number ≥ 0 s, got {v}")
        if not isinstance(self.gravity, bool):
            raise TypeError(f"gravity must be True or False, got {self.gravity!r}")
        if not (isinstance(self.max_velocity_deg_s, (int, float)) and math.isfinite(self.max_velocity_deg_s)
                and self.max_velocity_deg_s > 0):
            raise ValueError(f"max_velocity_deg_s must be > 0 deg/s, got {self.max_velocity_deg_s}")
        _check_choice("ramp", self.ramp, get_args(RampKind))
        _check_choice("reflex_torque", self.reflex_torque, get_args(ReflexTorqueDefinition))
        _check_choice("profile", self.profile, get_args(ProfileName))
        if self.accel_time_s is not None and not (isinstance(self.accel_time_s, (int, float))
                                                  and math.isfinite(self.accel_time_s) and self.accel_time_s > 0):
            raise ValueError(f"accel_time_s must be > 0 s or None (the trajectory's default), got {self.accel_time_s}")
        if not (isinstance(self.force_threshold, (int, float)) and 0.0 <= self.force_threshold <= 1.0):
            raise ValueError(f"force_threshold (λ_f) must lie in [0, 1], got {self.force_threshold}")
        if not (isinstance(self.normalizers, ReflexNormalizers) or self.normalizers in ("derived", "paper")):
            raise ValueError(f"normalizers must be 'derived', 'paper' or ReflexNormalizers, got {self.normalizers!r}")
        if self.normalizers == "paper" and tuple(self.reflex.muscles) != PAPER_NORMALIZERS.muscles:
            raise ValueError(f"the 'paper' normalisers exist for {PAPER_NORMALIZERS.muscles} only; "
                             f"reflex muscles are {self.reflex.muscles}")
        if not isinstance(self.limits, WorkLimits):
            raise TypeError(f"limits must be a WorkLimits, got {type(self.limits).__name__}")
        pc = self.passive_compensation
        if isinstance(pc, str) and pc != "model" and not Path(pc).suffix:
            raise ValueError(f"passive_compensation={pc!r}: use None, 'model' (calibrated from the model), "
                             "a CSV path (angle_deg,torque_nm) or a PassiveCompensation table")
        if isinstance(pc, (str, Path)) and pc != "model" and not Path(pc).is_file():
            raise ValueError(f"passive_compensation: file not found: {pc}")
        if timestep_s is not None and self.reflex.period_s is not None:
            ratio = self.reflex.period_s / timestep_s
            if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                raise ValueError(f"reflex period_s={self.reflex.period_s} s must be a positive multiple of the "
                                 f"plant timestep {timestep_s} s (e.g. {timestep_s:g}, {2 * timestep_s:g}, "
                                 f"{10 * timestep_s:g} s)")

    def check_velocity(self, velocity_deg_s: float) -> None:
        if not (math.isfinite(velocity_deg_s) and 0 < velocity_deg_s <= self.max_velocity_deg_s):
            raise ValueError(f"stretch velocity {velocity_deg_s} deg/s must lie in (0, {self.max_velocity_deg_s}] "
                             "deg/s (what the robot can track)")


_PROFILE_FIELDS = ("reflex.delay_s", "reflex.period_s", "normalizers", "force_threshold", "ramp",
                   "passive_compensation", "reflex_torque")


def _dotted(obj, name: str):
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{name}={value!r} must be one of {list(choices)}")


def _profile_settings(name: str) -> StretchProtocol:
    if name == "published":
        return StretchProtocol(reflex=ReflexConfig(delay_s=0.0, period_s=0.020), normalizers="paper",
                               force_threshold=0.0, ramp="recorded", passive_compensation="model",
                               reflex_torque="reflex-off difference", profile="published")
    if name == "physiological":
        return StretchProtocol(reflex=ReflexConfig(delay_s=0.030, period_s=None), normalizers="derived",
                               force_threshold=0.1, ramp="smooth", passive_compensation=None,
                               reflex_torque="decomposition", profile="physiological")
    raise ValueError(f"profile={name!r} must be one of ['published', 'physiological']")


def protocol_profile(name: Literal["published", "physiological"], **overrides) -> StretchProtocol:
    """The named profile's :class:`StretchProtocol` (module docstring), with ``overrides``."""
    return replace(_profile_settings(name), **overrides)


@dataclass(frozen=True)
class Trial:
    """One stretch: a reflex parameter set at one velocity (deg/s)."""

    params: ReflexParams
    velocity_deg_s: float
    label: str = ""


def grid_trials(param_sets: Sequence[ReflexParams], velocities_deg_s: Sequence[float]) -> list[Trial]:
    """Every parameter set at every velocity (parameter-major order)."""
    return [Trial(p, float(v), p.model) for p in param_sets for v in velocities_deg_s]


def paper_trials(velocities_deg_s: Sequence[float] = PAPER_VELOCITIES_DEG_S,
                 profile: Literal["published", "physiological"] | StretchProtocol = "published") -> list[Trial]:
    """The paper's sweep: 4 models × G = 1, 2, 3 (λ = 0.1; the force model's λ_f is the profile's
    ``force_threshold``: 0 under ``published``, 0.1 under ``physiological``), the Fig. 5 hybrid
    variants (:data:`FIG5_HYBRID_VARIANTS`: G = 1 λ = 0.2, G = 1 λ = 0.35, G = 2 λ = 0.35), and
    reflexes off at every velocity (passive baseline and viscous estimate)."""
    proto = profile if isinstance(profile, StretchProtocol) else protocol_profile(profile)
    sets = []
    for m in ("length", "velocity", "force", "hybrid"):
        for g in (1.0, 2.0, 3.0):
            sets.append(spasticity_preset(m, g, proto.force_threshold if m == "force" else None))
    sets += [spasticity_preset("hybrid", g, lam) for g, lam in FIG5_HYBRID_VARIANTS]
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
        self.n_muscles = model.n_muscles
        self.actuator_rows = torch.as_tensor(model.actuator_rows, device=plant.device)
        self._zero_row = model.has_other_actuators
        self.motor_id = int(model.motors.actuator_ids[0])
        self.motor_scale = float(model.motors.gear[0] * model.motors.gain[0])

    def initial_state(self, batch_size: int, dtype: torch.dtype, device):
        reflex = self.reflex.initial_state(batch_size, dtype, device) if self.reflex is not None else None
        return self.robot.initial_state(batch_size, dtype, device), reflex

    def __call__(self, obs: Observation, state):
        robot_state, reflex_state = state
        torque, robot_state = self.robot(obs, robot_state)
        B = obs.q.shape[0]
        if self.reflex is not None:
            excitation, reflex_state = self.reflex(obs, reflex_state)
        else:
            excitation = torch.zeros(B, self.n_muscles, dtype=obs.q.dtype, device=obs.q.device)
        ctrl = gather_ctrl(excitation, (torque / self.motor_scale).unsqueeze(1), self.actuator_rows, self._zero_row)
        return ctrl, (robot_state, reflex_state)


@dataclass
class StretchResult:
    """A batch of stretches. Series are (B, T); trial ``b`` is valid for ``k < n_steps[b]``.

    ``resistance_torque_nm`` is the torque the robot applies, reported positive when it opposes
    extension (the paper's sign: ``-motor_torque``); with a passive-torque feed-forward it is the
    sum of ``feedforward_torque_nm`` (the compensation table at the measured angle) and
    ``feedback_torque_nm`` (the PID part, clipped at the torque limit). ``ramp_starts_s`` /
    ``ramp_end_s`` (B,) bound each trial's ramp (``on_ramp``); ``ramp_start_s`` is the earliest.
    ``trajectory_source`` per trial: ``"recorded:<file>"``, ``"smooth ramp"``, ``"step ramp"`` or
    ``"user"``. ``profile``: the protocol's profile name. ``backend``: the simulator's name.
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
    ramp_starts_s: torch.Tensor | None = None  # (B,)
    trajectory_source: list[str] = field(default_factory=list)
    compensation: object = None  # the PassiveCompensation table the robot used, or None

    @property
    def profile(self) -> str:
        return self.protocol.profile

    @property
    def time_s(self) -> torch.Tensor:
        return self.record.time

    @property
    def angle_deg(self) -> torch.Tensor:
        return joint_rad_to_clinical_deg(self.record.q)

    @property
    def velocity_deg_s(self) -> torch.Tensor:
        return -torch.rad2deg(self.record.qdot)

    @property
    def resistance_torque_nm(self) -> torch.Tensor:
        return -self.record.motor_torque

    @property
    def feedforward_torque_nm(self) -> torch.Tensor:
        """(B, T) the passive-torque feed-forward (paper sign); zeros without compensation."""
        if self.compensation is None:
            return torch.zeros_like(self.record.motor_torque)
        angle = self.angle_deg
        return self.compensation(angle.reshape(-1)).reshape(angle.shape)

    @property
    def feedback_torque_nm(self) -> torch.Tensor:
        """(B, T) the robot's feedback (PID) torque, paper sign: the total minus the feed-forward
        (the torque the published figures plot)."""
        if self.compensation is None:
            return self.resistance_torque_nm
        return self.resistance_torque_nm - self.feedforward_torque_nm

    @property
    def valid(self) -> torch.Tensor:
        T = self.record.motor_torque.shape[1] if self.record.q is None else self.record.q.shape[1]
        return torch.arange(T, device=self.n_steps.device).unsqueeze(0) < self.n_steps.unsqueeze(1)

    def _starts(self) -> torch.Tensor:
        if self.ramp_starts_s is not None:
            return self.ramp_starts_s
        return torch.full_like(self.ramp_end_s, self.ramp_start_s)

    @property
    def before_ramp(self) -> torch.Tensor:
        """(B, T) samples before each trial's ramp starts."""
        return self.record.time < self._starts().unsqueeze(1)

    @property
    def on_ramp(self) -> torch.Tensor:
        """(B, T) the ramp of each trial: the constant-velocity part of a step ramp; for smooth and
        recorded trajectories the movement from 1 % of the way to within 1 % of its peak angle."""
        t = self.record.time
        # the sample at ramp_end already has reference velocity 0: not part of the ramp
        return (t >= self._starts().unsqueeze(1)) & (t < self.ramp_end_s.unsqueeze(1)) & self.valid

    @property
    def stretch_mask(self) -> torch.Tensor:
        """(B, T) the stretch movement up to its first maximum angle: from the ramp's start to the
        first sample where the measured angle is largest (no backward loops in torque–angle plots)."""
        angle = self.angle_deg.detach()
        valid = self.valid
        masked = torch.where(valid, angle, torch.full_like(angle, -math.inf))
        k_max = torch.argmax(masked, dim=1)  # the first maximum
        k = torch.arange(angle.shape[1], device=angle.device).unsqueeze(0)
        return (self.record.time >= self._starts().unsqueeze(1)) & (k <= k_max.unsqueeze(1)) & valid

    @property
    def excitation(self) -> torch.Tensor:
        """(B, T, M) muscle excitation sent to the plant (after MuJoCo's ctrlrange clamp)."""
        return self.record.ctrl[..., self.muscle_ctrl_index]

    @property
    def saturated(self) -> torch.Tensor:
        """(B,) the robot's feedback torque hit its limit at some step of the trial."""
        hit = self.feedback_torque_nm.abs() >= self.torque_limit_nm * (1 - 1e-9)
        return (hit & self.valid).any(dim=1)


def _build_controller(plant, ref_plant: ElbowPlant, trials: Sequence[Trial], protocol: StretchProtocol,
                      trajectory: Trajectory, law: ReflexLaw | ConditionedReflexLaw | None, drive,
                      compensation=None):
    dtype, device = ref_plant.dtype, ref_plant.device
    robot = PositionController(trajectory, plant.timestep, protocol.robot, compensation=compensation)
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


# ---------------------------------------------------------------------------------------------- trajectories
def protocol_trajectory(protocol: StretchProtocol, velocities_deg_s: Sequence[float]) -> Trajectory:
    """The robot's reference that :func:`run_stretch` uses under ``protocol.ramp`` for trials at
    ``velocities_deg_s`` (batch = len(velocities_deg_s), trial order kept); for code that builds its
    own controller or target from the protocol (so it follows the protocol's ramp)."""
    none = spasticity_preset("none")
    return _protocol_trajectory([Trial(none, float(v)) for v in velocities_deg_s], protocol)[0]


def _protocol_trajectory(trials: Sequence[Trial], protocol: StretchProtocol) -> tuple[Trajectory, list[str]]:
    """The robot's reference for each trial under ``protocol.ramp``, and where each came from."""
    velocities = tuple(float(t.velocity_deg_s) for t in trials)
    for v in velocities:
        protocol.check_velocity(v)
    ramp_args = (protocol.start_deg, protocol.end_deg)
    if protocol.ramp == "step":
        return RampAndHold(*ramp_args, velocities, protocol.hold_before_s, protocol.hold_after_s), \
            ["step ramp"] * len(trials)

    def smooth(vs):
        from torchelbow.control.trajectory import SmoothRampAndHold

        return SmoothRampAndHold(*ramp_args, vs, protocol.hold_before_s, protocol.hold_after_s,
                                 accel_time_s=protocol.accel_time_s)

    if protocol.ramp == "smooth":
        return smooth(velocities), ["smooth ramp"] * len(trials)
    from torchelbow.assets import RECORDED_VELOCITIES_DEG_S, robot_trajectory_path
    from torchelbow.control.trajectory import RecordedTrajectory

    recorded: dict[float, list[int]] = {}
    others: list[int] = []
    for b, v in enumerate(velocities):
        match = [r for r in RECORDED_VELOCITIES_DEG_S if math.isclose(r, v, abs_tol=1e-9)]
        (recorded.setdefault(match[0], []) if match else others).append(b)
    groups: list[tuple[Trajectory, list[int]]] = []
    sources = [""] * len(trials)
    for v, idx in recorded.items():
        path = robot_trajectory_path(v)
        groups.append((RecordedTrajectory.from_csv(path), idx))
        for b in idx:
            sources[b] = f"recorded:{Path(path).name}"
    if others:
        groups.append((smooth(tuple(velocities[b] for b in others)), others))
        for b in others:
            sources[b] = "smooth ramp"
    if len(groups) == 1 and groups[0][1] == list(range(len(trials))) and not recorded:
        return groups[0][0], sources
    return PerTrialTrajectory(groups, len(trials)), sources


def _ramp_bounds(reference: torch.Tensor, times: torch.Tensor, n_steps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) start and end of each trial's movement from its reference angles (T, B): from the first
    sample 1 % of the way from the initial angle to the peak, to the first within 1 % of the peak."""
    ref = reference.detach()
    T = ref.shape[0]
    k = torch.arange(T, device=ref.device).unsqueeze(1)
    valid = k < n_steps.unsqueeze(0)
    initial = ref[0]
    direction = torch.where(ref[-1] >= initial, 1.0, -1.0).to(ref.dtype)
    s = (ref - initial) * direction
    s = torch.where(valid, s, torch.full_like(s, -math.inf))
    peak = s.max(dim=0).values
    start = torch.argmax((s >= 0.01 * peak).to(torch.int8), dim=0)
    end = torch.argmax((s >= 0.99 * peak).to(torch.int8), dim=0)
    return times[start], times[end]


# ---------------------------------------------------------------------------------------------- compensation
def calibrate_passive_compensation(plant: ElbowPlant | None = None, protocol: StretchProtocol | None = None, *,
                                   angles_deg: Sequence[float] | torch.Tensor | None = None,
                                   margin_deg: float = 5.0, step_deg: float = 0.5):
    """The relaxed arm's passive resistance torque vs clinical angle, from the model: the torque a
    reflexes-off stretch needs in its slow limit (no velocity, no acceleration, no activation),
    where the robot balances the passive muscle forces and the joint's own passive torque at every
    angle: ``T_e(θ) = Σ_m moment_m · force_m(θ, v=0, a=0) + passive_torque(θ)`` (E1–E4, paper sign,
    + opposes extension). Computed in one batch at ``angles_deg`` (default every ``step_deg`` from
    ``start_deg − margin_deg`` to ``end_deg + margin_deg``, clipped to the joint range);
    differentiable in the plant's parameters. ``tests/test_protocol.py`` checks it against an
    actual slow stretch. Returns a ``PassiveCompensation`` table."""
    from torchelbow.control.robot import PassiveCompensation

    protocol = protocol or StretchProtocol()
    plant = plant or ElbowPlant(gravity=protocol.gravity)
    lo_deg = joint_rad_to_clinical_deg(plant.q_range[1])
    hi_deg = joint_rad_to_clinical_deg(plant.q_range[0])
    if angles_deg is None:
        if not (math.isfinite(step_deg) and step_deg > 0):
            raise ValueError(f"step_deg must be > 0 deg, got {step_deg}")
        if not (math.isfinite(margin_deg) and margin_deg >= 0):
            raise ValueError(f"margin_deg must be ≥ 0 deg, got {margin_deg}")
        a0 = max(lo_deg, protocol.start_deg - margin_deg)
        a1 = min(hi_deg, protocol.end_deg + margin_deg)
        n = int(math.floor((a1 - a0) / step_deg + 1e-9)) + 1
        angles = a0 + step_deg * torch.arange(n, dtype=plant.dtype, device=plant.device)
    else:
        angles = torch.as_tensor(angles_deg, dtype=plant.dtype, device=plant.device).reshape(-1)
        if angles.numel() < 2 or not bool(torch.isfinite(angles).all()):
            raise ValueError("angles_deg needs ≥ 2 finite angles")
        if bool(((angles < lo_deg) | (angles > hi_deg)).any()):
            raise ValueError(f"angles_deg must lie in the joint range [{lo_deg:.2f}, {hi_deg:.2f}] deg")
    state = plant.initial_state(clinical_deg_to_joint_rad(angles), 0.0, 0.0)
    obs = plant.observe(state)
    torque = obs.muscle_torque.sum(dim=1) + obs.passive_torque  # joint torque the robot must cancel
    return PassiveCompensation(angles, torque, source="model: slow reflexes-off stretch (quasi-static)")


def _resolve_compensation(protocol: StretchProtocol, plant: ElbowPlant):
    pc = protocol.passive_compensation
    if pc is None:
        return None
    if isinstance(pc, str) and pc == "model":
        return calibrate_passive_compensation(plant, protocol)
    from torchelbow.control.robot import PassiveCompensation

    if isinstance(pc, (str, Path)):
        return PassiveCompensation.from_csv(pc)
    if isinstance(pc, PassiveCompensation):
        return pc
    raise TypeError(f"passive_compensation must be None, 'model', a CSV path or a PassiveCompensation, "
                    f"got {type(pc).__name__}")


# ---------------------------------------------------------------------------------------------- validation
#: Bytes per trial and step of a full record, per unit of dtype size: time, q, qdot, motor and joint
#: torque, qacc (6), six per-muscle series (6 M), ctrl and actuator force (2 U).
def _record_values_per_step(n_muscles: int, n_actuators: int, record: Sequence[str] | None) -> int:
    per = {"ctrl": n_actuators, "actuator_force": n_actuators}
    per.update({f: n_muscles for f in ("act", "muscle_length", "muscle_velocity", "muscle_moment", "muscle_force",
                                       "muscle_torque")})
    names = RECORD_FIELDS if record is None else tuple(dict.fromkeys(("time", *record)))
    return sum(per.get(f, 1) for f in names)


@dataclass(frozen=True)
class WorkEstimate:
    """The work a :func:`run_stretch` call asks for: steps of the longest trial, steps × trials, and
    the bytes its record takes (the reference angles included)."""

    n_trials: int
    max_steps_per_trial: int
    total_steps: int
    record_bytes: int


def validate_stretch(trials: Sequence[Trial], protocol: StretchProtocol, plant, *, trajectory=None,
                     record: Sequence[str] | None = None) -> WorkEstimate:
    """Check every option of a stretch batch before any simulation and estimate its work.

    Raises ``ValueError``/``TypeError``/``TrajectoryError`` naming the option and its range: the
    protocol's settings (:meth:`StretchProtocol.check`), each trial's velocity, the trajectory's
    batch, a per-trial ((B,)) or per-muscle ((B, R)) ``reflex.delay_s`` whose B is not
    ``len(trials)``, a trajectory faster than ``max_velocity_deg_s``, a reflex period longer than
    the stretch, a stretch shorter than 3 plant steps, and work above ``protocol.limits``.
    """
    if not trials:
        raise ValueError("trials must not be empty")
    for i, t in enumerate(trials):
        if not isinstance(t, Trial):
            raise TypeError(f"trials[{i}] must be a Trial, got {type(t).__name__}")
    protocol.check(plant.q_range, plant.timestep)
    for name in protocol.reflex.muscles:
        plant.model.muscles.index(name)  # KeyError listing valid names
    B = len(trials)
    delay_batch = protocol.reflex.delay_batch_size()  # None: one delay for the batch
    if delay_batch is not None and delay_batch != B:
        shape = tuple(torch.as_tensor(protocol.reflex.delay_s).shape)
        raise ValueError(f"reflex.delay_s has shape {shape}: one delay per trial ((B,)) or per trial and reflex "
                         f"muscle ((B, R), R = {len(protocol.reflex.muscles)}) needs B = len(trials) = {B}; "
                         "or give one float for every trial")
    h = float(plant.timestep)
    if trajectory is None:
        traj, _ = _protocol_trajectory(trials, protocol)
    else:
        if trajectory.batch_size not in (1, B):
            raise TrajectoryError(f"the trajectory's batch ({trajectory.batch_size}) must be 1 or len(trials)={B}")
        traj = trajectory
    duration = traj.duration_s(torch.float64, "cpu").expand(B)
    steps = grid_steps(duration, h)
    worst = int(torch.argmax(steps))
    est = WorkEstimate(B, int(steps.max()), int(steps.sum()),
                       int(steps.max()) * B * (_record_values_per_step(plant.n_muscles, plant.n_actuators, record) + 1)
                       * torch.finfo(plant.dtype).bits // 8)
    limits = protocol.limits
    if est.max_steps_per_trial > limits.max_steps_per_trial:
        causes = ("the trajectory's length" if trajectory is not None else
                  f"velocity {trials[worst].velocity_deg_s:g} deg/s over {protocol.end_deg - protocol.start_deg:g} deg, "
                  f"hold_before_s={protocol.hold_before_s:g}, hold_after_s={protocol.hold_after_s:g}")
        raise ValueError(f"trial {worst} lasts {float(duration[worst]):.6g} s = {est.max_steps_per_trial:,} steps of "
                         f"{h * 1e3:g} ms, above the limit of {limits.max_steps_per_trial:,} steps per trial "
                         f"(StretchProtocol.limits.max_steps_per_trial); set by {causes}")
    if est.record_bytes > limits.max_record_bytes:
        raise ValueError(f"the record of {B} trials × {est.max_steps_per_trial:,} steps would take "
                         f"{est.record_bytes / 2**30:.3g} GiB, above the limit of {limits.max_record_bytes / 2**30:.3g} GiB "
                         "(StretchProtocol.limits.max_record_bytes); fewer trials, shorter stretches or "
                         "record= fewer fields reduce it")
    # the reference on the grid: velocity cap and the ramp's length in steps
    T = est.max_steps_per_trial
    with torch.no_grad():
        times = step_time_s(torch.arange(T, dtype=torch.float64), h)
        ref = traj.reference(times.unsqueeze(1).expand(T, B).contiguous())[0]
        k = torch.arange(T).unsqueeze(1)
        valid = k < steps.unsqueeze(0)
        speed = ((ref[1:] - ref[:-1]).abs() / h).masked_fill(~valid[1:], 0.0)
    # the one speed check (control layer), before any simulation: recorded, user and protocol ramps
    check_speed_limit(traj, protocol.max_velocity_deg_s, h)
    if trajectory is None:
        moving = (speed > 0).sum(dim=0)  # steps of each trial's movement
        short = int(torch.argmin(moving))
        if int(moving[short]) < 3:
            raise ValueError(f"the stretch of trial {short} from start_deg={protocol.start_deg:g} to end_deg="
                             f"{protocol.end_deg:g} at {trials[short].velocity_deg_s:g} deg/s lasts "
                             f"{(protocol.end_deg - protocol.start_deg) / trials[short].velocity_deg_s * 1e3:.3g} ms, "
                             f"under 3 plant steps of {h * 1e3:g} ms: widen the angle range or stretch slower")
        ramp_s = float(moving[short]) * h
        period = protocol.reflex.period_s
        if period is not None and period > ramp_s + 1e-12:
            raise ValueError(f"reflex period_s={period:g} s is longer than the stretch of trial {short} "
                             f"({ramp_s:g} s): the reflex would be updated at most once during it; "
                             f"choose period_s ≤ {ramp_s:g} s")
    return est


# ---------------------------------------------------------------------------------------------- run
def _resolve_simulator(simulator, plant: ElbowPlant, protocol: StretchProtocol, compile: bool | str,
                       checkpoint_every: int | None):
    if isinstance(simulator, str):
        if simulator == "torch":
            return TorchSimulator(plant, compile=compile, checkpoint_every=checkpoint_every)
        if simulator == "mujoco":
            if plant.dtype != torch.float64 or plant.device.type != "cpu":
                raise ValueError(f"simulator 'mujoco' runs in float64 on the CPU; got dtype {plant.dtype} on "
                                 f"{plant.device}")
            return MujocoElbow(plant.model, gravity=protocol.gravity)
        raise ValueError(f"simulator (backend) must be 'torch', 'mujoco' or a Simulator, got {simulator!r}")
    if not isinstance(simulator, Simulator):
        raise TypeError(f"simulator must be 'torch', 'mujoco' or a Simulator (name, timestep, dtype, device, "
                        f"rollout(...)), got {type(simulator).__name__}")
    if abs(float(simulator.timestep) - float(plant.timestep)) > 1e-15:
        raise ValueError(f"the simulator's timestep ({simulator.timestep} s) differs from the plant's "
                         f"({plant.timestep} s)")
    own = getattr(simulator, "plant", None)  # a TorchSimulator steps its own plant
    if isinstance(own, ElbowPlant) and own.gravity_on != protocol.gravity:
        raise ValueError(f"the simulator's plant has gravity {own.gravity_on}, the protocol {protocol.gravity}")
    return simulator


def run_stretch(trials: Sequence[Trial], protocol: StretchProtocol | None = None, *,
                simulator: Literal["torch", "mujoco"] | Simulator | None = None,
                backend: Literal["torch", "mujoco"] | None = None, plant: ElbowPlant | None = None,
                trajectory: Trajectory | None = None, law: Callable | None = None,
                drive: Callable[[Observation], torch.Tensor] | None = None,
                dtype: torch.dtype = torch.float64, device: torch.device | str | None = None,
                compile: bool | str = False, checkpoint_every: int | None = None,
                record: Sequence[str] | None = None, progress: ProgressCallback | None = None,
                stop_after_ramp: bool = False) -> StretchResult:
    """Run all ``trials`` as one batch and return their records.

    Every option is checked, and the work estimated, before any simulation (:func:`validate_stretch`).

    Args:
        trials: parameter set × velocity per batch element (see :func:`paper_trials`, :func:`grid_trials`).
        protocol: angles, holds, gravity, reflex timing, normalisers, robot gains, ramp,
            compensation, limits (default ``StretchProtocol()``; see :func:`protocol_profile`).
        simulator: ``"torch"`` (default; this package's plant), ``"mujoco"``
            (:class:`~torchelbow.backends.mujoco.MujocoElbow`, float64 CPU) or any
            :class:`~torchelbow.backends.simulator.Simulator`. ``backend`` is the same as a name.
        plant: a torch plant to reuse (its gravity must match the protocol); it also defines the
            model, the timestep and (for the derived normalisers and the calibration) the geometry.
        trajectory: replaces the protocol's ramps (e.g. a ``RecordedTrajectory``); its batch must be
            1 or ``len(trials)``; velocities of the trials are then labels only.
        law: a reflex law replacing the equations (e.g. a neural reflex): a ``ReflexLaw`` or a
            ``ConditionedReflexLaw`` (bound to the trials).
        drive: supraspinal drive ``C``: a Controller ``(obs, state) -> (B, M)`` or ``f(obs) -> (B, M)``
            (default relaxed, 0).
        dtype, device: of the torch plant built here (float32/float64; ``cpu`` or ``cuda``).
        compile, checkpoint_every: passed to :func:`~torchelbow.sim.rollout.rollout` (torch simulator).
        record: the :data:`~torchelbow.sim.rollout.RECORD_FIELDS` to keep (default all; ``time`` is always
            kept). Recording less saves memory (a fit's backward keeps every recorded step) and
            time at large batch; the :class:`StretchResult` properties need ``q``, ``qdot`` and
            ``motor_torque``, the analysis also ``qacc``, the excitation plots ``ctrl``.
        progress: ``progress(steps_done, n_steps)`` called by the simulator as it goes.
        stop_after_ramp: end the batch at the first step after the last trial's ramp (the first
            sample off every ``on_ramp``), the last step a reader of the ramps needs (a fit's loss):
            the hold after it is not simulated, and every step before is the same as in the whole
            stretch (a causal system); ``n_steps`` is cut to match.
    """
    protocol = protocol or StretchProtocol()
    if not isinstance(protocol, StretchProtocol):
        raise TypeError(f"protocol must be a StretchProtocol, got {type(protocol).__name__}")
    if simulator is not None and backend is not None and simulator != backend:
        raise ValueError(f"give simulator= or backend=, not both ({simulator!r} vs {backend!r})")
    simulator = simulator if simulator is not None else (backend or "torch")
    if not trials:
        raise ValueError("trials must not be empty")
    if plant is None:
        plant = ElbowPlant(gravity=protocol.gravity, dtype=check_dtype(dtype), device=resolve_device(device))
    elif plant.gravity_on != protocol.gravity:
        raise ValueError(f"the plant's gravity ({plant.gravity_on}) differs from the protocol's ({protocol.gravity})")
    keep = check_record_fields(record)
    keep = None if keep is None else tuple(dict.fromkeys(("time", *keep)))  # the result's time axis
    validate_stretch(trials, protocol, plant, trajectory=trajectory, record=keep)
    B = len(trials)
    h = plant.timestep
    if trajectory is None:
        trajectory, sources = _protocol_trajectory(trials, protocol)
    else:
        sources = ["user"] * B
    duration = trajectory.duration_s(plant.dtype, plant.device).expand(B)
    n_steps = grid_steps(duration, h)
    T = int(n_steps.max())
    times = step_time_s(torch.arange(T, dtype=plant.dtype, device=plant.device), h)
    with torch.no_grad():
        # trajectories broadcast a (T, B) time grid against their (B,) parameters
        reference = trajectory.reference(times.unsqueeze(1).expand(T, B).contiguous())[0]
    if isinstance(trajectory, RampAndHold):
        ramp_starts = torch.full((B,), protocol.hold_before_s, dtype=plant.dtype, device=plant.device)
        ramp_end = ramp_starts + trajectory.ramp_duration_s(plant.dtype, plant.device)
    elif sources == ["user"] * B:  # a user's trajectory: the whole of it is the ramp
        ramp_starts = torch.zeros(B, dtype=plant.dtype, device=plant.device)
        ramp_end = trajectory.duration_s(plant.dtype, plant.device).expand(B)
    else:
        ramp_starts, ramp_end = _ramp_bounds(reference, times, n_steps.to(reference.device))
    if stop_after_ramp:
        # the first sample at or after the latest ramp end is off every trial's ramp (see on_ramp)
        T = min(T, int((times < ramp_end.max().to(times.device)).sum()) + 1)
        reference, n_steps = reference[:T], n_steps.clamp(max=T)

    theta0, _ = trajectory.reference(torch.zeros(B, dtype=plant.dtype, device=plant.device))
    q0 = clinical_deg_to_joint_rad(theta0)
    sim = _resolve_simulator(simulator, plant, protocol, compile, checkpoint_every)
    compensation = _resolve_compensation(protocol, plant)
    controller = _build_controller(sim, plant, trials, protocol, trajectory, law, drive, compensation)
    state0 = plant.initial_state(q0, 0.0, 0.0)
    extra = {} if progress is None else {"progress": progress}
    record_ = sim.rollout(state0, controller=controller, n_steps=T, record=keep, **extra)
    dev = record_.time.device
    return StretchResult(list(trials), protocol, record_, n_steps.to(dev), float(ramp_starts.min()),
                         ramp_end.to(dev), reference.T.contiguous().to(dev), tuple(protocol.reflex.muscles),
                         plant.muscle_names, protocol.robot.torque_limit_nm, sim.name,
                         torch.as_tensor(plant.model.muscles.actuator_ids, device=dev), ramp_starts.to(dev),
                         sources, compensation)
