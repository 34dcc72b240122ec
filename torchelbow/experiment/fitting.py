"""Fit reflex parameters to measured torque–angle curves by gradient through the stretch rollouts.

Loss (what is fitted)
---------------------
The *reflex torque* ``T_s`` of the simulated stretch at each reference curve's velocity (on the
protocol's ramp, or on the curve's own trajectory, ``StretchLoss(trajectories=)``) is compared with
the reference torque at the reference angles. ``T_s`` is THE reflex torque of the analysis,
:func:`torchelbow.experiment.analysis.reflex_torque`, with the definition the protocol names
(``StretchProtocol.reflex_torque``; docs/physics.md §5):

* ``"decomposition"`` (custom and physiological profiles): ``T_s = T_total - T_i - T_v - T_e(θ)``,
  the resistance torque minus the measured inertial torque ``I_eff θ̈``, the viscous torque
  ``b_v (θ̇ - v_0)`` and the passive elastic baseline ``T_e(θ)`` of a reflexes-off stretch at ``v_0``
  = ``baseline_velocity_deg_s`` (default 10 °/s, the paper's lowest velocity; a slower reference
  lowers it to its own, as the analysis uses the sweep's lowest; with trajectories ``v_0`` is the
  lowest reference velocity);
* ``"reflex-off difference"`` (published profile): the robot's feedback (PID) torque minus that of
  the same stretch with reflexes off, step by step (the passive-torque feed-forward is in neither).

The terms come from reflexes-off runs with the same protocol (:class:`PassiveTerms`, computed
once by :func:`~torchelbow.experiment.analysis.reflex_torque_terms` on first use, not
differentiated); the per-step series is linearly interpolated at each reference angle on the
constant-velocity part of the stretch (``StretchResult.on_ramp``) and is differentiable in the
reflex parameters. The loss is the RMSE over all points of all curves (N·m),
``sqrt(Σ_curves Σ_points (T_s,sim(θ_j) - T_s,ref(θ_j))² / N)``, every point weighted equally (a
curve with more points weighs more). The optimisers minimise its square, the MSE (same minimiser,
smooth where the residual vanishes); everything reported is the RMSE.
Reference points outside the stretch's angle range cannot be simulated: they are excluded and
counted (``FitResult.n_points_excluded``, printed by the CLI); fewer than 3 remaining points is an
error. Beside it, :meth:`StretchLoss.grid_rmse` scores a result on 100 angles evenly spaced over
81–148° (the reference interpolated linearly on its angle-sorted points): ``FitResult.rmse_grid_nm``
and, for the paper's hand-picked G = 2, λ = 0.35 under the same settings,
``hand_picked_rmse_grid_nm``.

Every option (fit parameters' initial values, the optimiser's settings, the protocol, the
trajectories, ``checkpoint_every``) is checked before anything is simulated; the options' names
and ranges are in the messages.

Parameters
----------
Each fitted parameter sets one or more :class:`~torchelbow.control.reflex.ReflexParams` fields (the hybrid
model ties length and velocity: one gain ``G`` and one threshold ``λ``), shared across the reflex
muscles or per muscle, or the reflex delay. Values stay in their ranges by reparameterisation
``value = lo + (hi - lo) * sigmoid(raw)`` (gains in [0, ``gain_max``], thresholds in [0, 1], delay in
[0, ``delay_max_s``]); nothing is clamped. Several random restarts run as one batch: the batch is
restarts × curves, the summed loss has independent gradients per restart, and the optimisers
(Adam, elementwise; a batched L-BFGS with a line search per restart, see :func:`fit_reflex`) keep
the restarts independent. The result is the best point of any restart over all evaluations.

Compiled rollouts (``compile=True``, the ``"step"`` engine of :func:`~torchelbow.sim.rollout.rollout`)
build one step graph per structure and batch size (the batch of a fit never changes), once per
machine: it is stored in the on-disk compile cache and loaded by later processes in seconds.
Python-float settings of the trajectory (e.g. ``hold_before_s``) are constants of a build; with a
fitted delay, every change of the delay's whole number of plant steps (2 ms) changes the delay
line's length and builds again. ``compile="scan"`` builds the whole rollout as one scan instead
(faster per step, built again in every process). ``compile="aot"`` takes the gradient by forward
mode instead of autograd (:meth:`StretchLoss.rmse_and_jacobian`: one tangent per fitted parameter,
the parameter sets run as that many replicas in one batch) through an ahead-of-time build of the
step and its tangent (:mod:`torchelbow.sim.aot_jvp`) whose inputs are the fitted parameters: one
build per machine and fit layout serves every value, and a later process loads it in milliseconds;
no graph is kept and nothing runs backward, so it is the fastest for a few parameters. With it the
reflexes-off runs go through a plain ahead-of-time build (their values are fixed; on a first fit a
child process makes it beside the forward-mode build), and
:meth:`StretchLoss.grid_rmse` and :meth:`StretchLoss.reflex_curves` after an evaluation through the
forward-mode build (tangents dropped). The loss' rollouts (and its reflexes-off runs) end
at the first step after the last ramp (``run_stretch(stop_after_ramp=True)``): the loss reads the
ramps only, and the steps before are the whole stretch's, bit for bit.
"""

from __future__ import annotations

import logging
import math
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from torchelbow.sim.child import ChildProcess
from torchelbow.sim.compiled import compile_mode
from torchelbow.backends.simulator import TorchSimulator
from torchelbow.sim.rollout import AotBuildMissing, AotFallbackWarning, AotUnavailable
from torchelbow.sim.plant import ElbowPlant
from torchelbow.experiment.analysis import ReflexTorqueTerms
from torchelbow.experiment.protocol import (
    StretchProtocol,
    StretchResult,
    Trial,
    calibrate_passive_compensation,
    protocol_profile,
    run_stretch,
    validate_stretch,
)
from torchelbow.control.reflex import ReflexParams, spasticity_preset
from torchelbow.control.trajectory import PerTrialTrajectory, Trajectory
from torchelbow.experiment.lbfgs import batched_lbfgs
from torchelbow.experiment.reference import ReferenceCurveError, read_angle_torque_csv

__all__ = [
    "safe_sqrt",
    "ReferenceCurveError",
    "ReferenceCurve",
    "load_reference_csv",
    "FitParameter",
    "default_fit_parameters",
    "FitConfig",
    "FitResult",
    "FitDivergedError",
    "PassiveTerms",
    "StretchLoss",
    "check_initial",
    "hand_picked_values",
    "RMSE_GRID_DEG",
    "FORWARD_MODE_MAX_PARAMETERS",
    "fit_reflex",
    "interpolate_on_ramp",
]

log = logging.getLogger(__name__)

#: the angle grid of ``rmse_grid_nm`` (issue 12): 100 angles evenly spaced over 81–148°
RMSE_GRID_DEG: np.ndarray = np.linspace(81.0, 148.0, 100)
#: the paper's hand-picked hybrid match to McPherson 2019 (Fig. 5): G = 2, λ = 0.35
HAND_PICKED_GAIN, HAND_PICKED_THRESHOLD = 2.0, 0.35
_GAIN_FIELDS = ("gain_length", "gain_velocity", "gain_force")
#: what the loss reads from a rollout (T_total, T_i, T_v and the angle); recording only these
#: keeps a fit's backward from storing every muscle's series at every step
LOSS_RECORD_FIELDS = ("time", "q", "qdot", "qacc", "motor_torque")
_THRESHOLD_FIELDS = ("threshold_length", "threshold_velocity", "threshold_force")
#: with ``compile="aot"``, the most fitted values whose gradient is taken by forward mode (one pass
#: per value, :meth:`StretchLoss.rmse_and_jacobian`); more go by reverse mode through a build pair
#: with gradients (:mod:`torchelbow.sim.aot_vjp`: one forward and one adjoint pass for any number)
FORWARD_MODE_MAX_PARAMETERS = 4


@dataclass(frozen=True)
class ReferenceCurve:
    """A measured reflex-torque curve at one stretch velocity, sorted by angle.

    angle_deg: (N,) clinical elbow angle (180 = extended); torque_nm: (N,) reflex torque, positive
    opposes extension.
    """

    velocity_deg_s: float
    angle_deg: np.ndarray
    torque_nm: np.ndarray
    source: str = ""


def load_reference_csv(path: str | Path, velocity_deg_s: float) -> ReferenceCurve:
    """A reference curve at ``velocity_deg_s`` from an ``angle_deg,torque_nm`` file (read by
    :func:`~torchelbow.experiment.reference.read_angle_torque_csv`; at least 3 points)."""
    if not (math.isfinite(velocity_deg_s) and velocity_deg_s > 0):
        raise ReferenceCurveError(f"reference velocity must be > 0 deg/s, got {velocity_deg_s}")
    table = read_angle_torque_csv(path, min_points=3)
    return ReferenceCurve(float(velocity_deg_s), table.angle_deg, table.torque_nm, table.source)


@dataclass(frozen=True)
class FitParameter:
    """One fitted scalar: sets ``fields`` (of ReflexParams, or ``"delay_s"``) for ``muscle`` (index
    into the reflex muscles, ``None`` = all), within ``[lower, upper]``.

    ``restart_range`` ``(lo, hi)``, inside the bounds: where random restarts start (uniformly);
    default the bounds. :func:`default_fit_parameters` sets it to the paper's Table I ranges,
    widened (a restart at, say, G = 8 sits in a saturated or unstable region that teaches nothing)."""

    name: str
    fields: tuple[str, ...]
    lower: float
    upper: float
    initial: float
    muscle: int | None = None
    restart_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not (self.lower < self.upper):
            raise ValueError(f"fit parameter {self.name}: lower {self.lower} must be < upper {self.upper}")
        if not (self.lower <= self.initial <= self.upper):
            raise ValueError(f"fit parameter {self.name}: initial value {self.initial} must lie in "
                             f"[{self.lower}, {self.upper}]")
        if self.restart_range is not None:
            lo, hi = self.restart_range
            if not (self.lower <= lo < hi <= self.upper):
                raise ValueError(f"fit parameter {self.name}: restart_range {self.restart_range} must be an "
                                 f"interval inside [{self.lower}, {self.upper}]")

    @property
    def is_delay(self) -> bool:
        """Whether this parameter is the reflex delay (a protocol setting, not a ReflexParams field)."""
        return self.fields == ("delay_s",)

    @property
    def restart_bounds(self) -> tuple[float, float]:
        return self.restart_range if self.restart_range is not None else (self.lower, self.upper)


def default_fit_parameters(model: str, *, per_muscle: bool = False, fit_delay: bool = False,
                           muscles: Sequence[str] = ("BIClong", "BICshort", "BRA"), initial_gain: float = 1.0,
                           initial_threshold: float = 0.2, gain_max: float = 10.0, delay_max_s: float = 0.1,
                           fields: Sequence[str] | None = None) -> list[FitParameter]:
    """The parameters of a spasticity model: ``gain`` and ``threshold`` of its feedback type (the
    hybrid ties length and velocity), or, with ``fields``, any ReflexParams fields each on its own
    (``per_muscle`` → one per reflex muscle, named ``field[muscle]``). ``fit_delay`` adds the delay."""
    if fields is None:
        tied = {"length": ("length",), "velocity": ("velocity",), "force": ("force",),
                "hybrid": ("length", "velocity")}
        if model not in tied:
            raise ValueError(f"model must be one of {sorted(tied)} (or give fields), got {model!r}")
        groups = [("gain", tuple(f"gain_{k}" for k in tied[model])),
                  ("threshold", tuple(f"threshold_{k}" for k in tied[model]))]
    else:
        unknown = set(fields) - set(_GAIN_FIELDS + _THRESHOLD_FIELDS)
        if unknown:
            raise ValueError(f"unknown reflex parameter(s) {sorted(unknown)}; choose from "
                             f"{list(_GAIN_FIELDS + _THRESHOLD_FIELDS)}")
        groups = [(f, (f,)) for f in fields]
    out = []
    for name, fs in groups:
        is_gain = fs[0].startswith("gain")
        lo, hi, init = (0.0, gain_max, initial_gain) if is_gain else (0.0, 1.0, initial_threshold)
        # random restarts: Table I (G 1–3, λ 0.1–0.4), widened
        rr = (0.5, min(3.0, gain_max)) if is_gain else (0.05, 0.5)
        if per_muscle:
            out += [FitParameter(f"{name}[{m}]", fs, lo, hi, init, i, rr) for i, m in enumerate(muscles)]
        else:
            out.append(FitParameter(name, fs, lo, hi, init, None, rr))
    if fit_delay:
        out.append(FitParameter("delay_s", ("delay_s",), 0.0, delay_max_s, 0.03, None,
                                (0.01, min(0.06, delay_max_s))))
    return out


@dataclass(frozen=True)
class FitConfig:
    """Optimiser settings; the defaults are the ``torchelbow fit`` defaults (the CLI reads them
    from here). ``restarts`` ≥ 1 (restart 0 starts at the parameters' initial values, the others
    uniformly at random in each parameter's ``restart_range``, from ``seed``); stop after
    ``iterations`` or when the best loss improved by less than ``tolerance`` (relative) over
    ``patience`` iterations. ``learning_rate`` is Adam's; ``history_size`` and
    ``max_line_search`` are L-BFGS's (:func:`~torchelbow.experiment.lbfgs.batched_lbfgs`).

    L-BFGS with 4 restarts by default: on the McPherson curve it converges in ≈ 20 iterations where
    Adam needs hundreds, and the gain–threshold valley has local minima that one start can miss
    (README "Fitting a virtual patient")."""

    optimizer: Literal["adam", "lbfgs"] = "lbfgs"
    iterations: int = 30
    learning_rate: float = 0.1
    tolerance: float = 1e-4
    patience: int = 10
    restarts: int = 4
    seed: int = 0
    progress: bool = True
    history_size: int = 10  # L-BFGS curvature pairs per restart
    max_line_search: int = 8  # L-BFGS loss evaluations per iteration at most
    #: after the fit, score the result and the hand-picked G = 2, λ = 0.35 on the 81–148° grid
    #: (``FitResult.rmse_grid_nm``, ``hand_picked_rmse_grid_nm``; one eager forward of 2 parameter sets)
    report_grid: bool = True

    def __post_init__(self) -> None:
        if self.optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {self.optimizer!r}")
        for name, low in (("iterations", 0), ("restarts", 1), ("patience", 1), ("history_size", 1),
                          ("max_line_search", 1), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name} must be a whole number ≥ {low}, got {v!r}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not (math.isfinite(self.tolerance) and self.tolerance >= 0):
            raise ValueError(f"tolerance must be ≥ 0 (relative improvement), got {self.tolerance}")


@dataclass
class FitResult:
    """Outcome of a fit: best restart's parameters and RMSE, and the run's bookkeeping."""

    params: dict[str, float]
    rmse_nm: float
    initial_rmse_nm: float
    iterations: int
    wall_s: float
    restart_rmse_nm: list[float]
    n_points_used: int
    n_points_excluded: int
    history: list[float] = field(default_factory=list)
    reflex_params: ReflexParams | None = None
    delay_s: float | None = None
    n_evaluations: int = 0  # batched loss + gradient evaluations (each runs all restarts)
    #: RMSE on the 81–148° grid (StretchLoss.grid_rmse) of the result and of the hand-picked
    #: G = 2, λ = 0.35 under the same settings (None when not computed or not applicable)
    rmse_grid_nm: float | None = None
    hand_picked_rmse_grid_nm: float | None = None
    profile: str | None = None  # the protocol's profile name

    def to_json(self) -> dict:
        return {"params": self.params, "rmse_nm": self.rmse_nm, "initial_rmse_nm": self.initial_rmse_nm,
                "profile": self.profile, "rmse_grid_nm": self.rmse_grid_nm,
                "hand_picked_rmse_grid_nm": self.hand_picked_rmse_grid_nm,
                "iterations": self.iterations, "evaluations": self.n_evaluations, "wall_s": self.wall_s,
                "restart_rmse_nm": self.restart_rmse_nm,
                "n_points_used": self.n_points_used, "n_points_excluded": self.n_points_excluded,
                "history_rmse_nm": self.history}


class FitDivergedError(RuntimeError):
    """The loss or a gradient became NaN/inf; carries the last finite parameters."""

    def __init__(self, message: str, last_good_params: dict[str, float]):
        super().__init__(f"{message}; last good parameters: {last_good_params}")
        self.last_good_params = last_good_params


@dataclass(frozen=True)
class PassiveTerms:
    """The reflexes-off terms of the loss, computed once per protocol and set of velocities and not
    differentiated: ``terms``, the :class:`~torchelbow.experiment.analysis.ReflexTorqueTerms` that
    :func:`~torchelbow.experiment.analysis.reflex_torque` subtracts (``T_e``, ``b_v``, ``I_eff``,
    ``v_0`` for the decomposition; the reflexes-off feedback torque per velocity for the
    reflex-off difference), and the velocities of the reflexes-off runs.

    Reuse one (``StretchLoss(..., passive=other.passive)``) for new reference curves on the same
    protocol, trajectories and velocities: it saves the reflexes-off runs."""

    terms: ReflexTorqueTerms
    velocities_deg_s: tuple[float, ...]


class StretchLoss:
    """Differentiable RMSE of simulated vs reference reflex torque for a batch of parameter sets.

    ``__call__(values)`` with ``values`` (S, P) (S parameter sets, columns = ``parameters``) returns
    the per-set RMSE (S,) in N·m. Builds S × len(curves) trials and runs them as one batch.
    ``compile``/``checkpoint_every`` are passed to the rollout (compile pays off after a few
    iterations; checkpointing trades recomputation for memory in long or large fits); with
    ``compile="aot"`` the gradient is taken through ahead-of-time builds: by forward mode
    (:meth:`rmse_and_jacobian`) for up to :data:`FORWARD_MODE_MAX_PARAMETERS` parameters, else by
    reverse mode (:mod:`torchelbow.sim.aot_vjp`).
    ``passive``: reflexes-off terms to reuse (see :class:`PassiveTerms`); by default computed here
    at ``v_0 = min(baseline_velocity_deg_s, lowest reference velocity)`` — the analysis' rule, the
    sweep's lowest velocity — and at every reference velocity.
    """

    def __init__(self, curves: Sequence[ReferenceCurve], parameters: Sequence[FitParameter], base: ReflexParams,
                 protocol: StretchProtocol | str | None = None, *, baseline_velocity_deg_s: float = 10.0,
                 plant: ElbowPlant | None = None, dtype: torch.dtype = torch.float64, device=None,
                 compile: bool | str = False, checkpoint_every: int | None = None,
                 passive: PassiveTerms | None = None, trajectories: Sequence[Trajectory] | None = None):
        if checkpoint_every is not None and (isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int)
                                             or checkpoint_every < 1):
            raise ValueError(f"checkpoint_every must be a whole number of plant steps ≥ 1 (or None: no "
                             f"checkpointing), got {checkpoint_every!r}")
        if not (math.isfinite(baseline_velocity_deg_s) and baseline_velocity_deg_s > 0):
            raise ValueError(f"baseline_velocity_deg_s must be > 0 deg/s, got {baseline_velocity_deg_s}")
        compile_mode(compile)  # a bad value fails here, naming the allowed ones
        if compile == "aot" and checkpoint_every is not None:
            raise ValueError("checkpoint_every applies to gradients by autograd graphs (compile=False, 'step' or "
                             "'scan'); compile='aot' computes them by forward mode or through a build pair, which "
                             "keep no graph to checkpoint")
        self.compile = compile
        self.checkpoint_every = checkpoint_every
        if not curves:
            raise ReferenceCurveError("at least one reference curve is needed")
        if isinstance(protocol, str):
            protocol = protocol_profile(protocol)
        self.protocol = protocol or StretchProtocol()
        self.plant = plant or ElbowPlant(gravity=self.protocol.gravity, dtype=dtype, device=device)
        # every protocol option is checked here, before anything is simulated
        self.protocol.check(self.plant.q_range, self.plant.timestep)
        self.protocol.check_velocity(baseline_velocity_deg_s)
        delay_shape = tuple(torch.as_tensor(self.protocol.reflex.delay_s).shape)
        if delay_shape != ():  # the loss builds its own batch (S sets × C curves, and reflexes-off runs)
            raise ValueError(f"protocol.reflex.delay_s must be one delay (a float) for a fit, got shape {delay_shape} "
                             "(a per-trial or per-muscle delay); fit a shared delay with the 'delay_s' "
                             "FitParameter (--fit-delay)")
        self.curves = list(curves)
        self.parameters = list(parameters)
        if trajectories is not None:
            trajectories = list(trajectories)
            if len(trajectories) != len(self.curves):
                raise ValueError(f"trajectories: give one per reference curve ({len(self.curves)}), got "
                                 f"{len(trajectories)}")
            for i, tr in enumerate(trajectories):
                if tr is None or tr.batch_size != 1:
                    raise ValueError(f"trajectories[{i}] must be one trajectory (batch 1), got {tr!r}")
        self.trajectories = trajectories
        self.base = base
        self.n_reflex = len(self.protocol.reflex.muscles)
        for c in self.curves:
            self.protocol.check_velocity(c.velocity_deg_s)
        # which reference points lie inside the stretch
        lo, hi = self.protocol.start_deg, self.protocol.end_deg
        self.masks = [(c.angle_deg >= lo) & (c.angle_deg <= hi) for c in self.curves]
        self.n_used = int(sum(m.sum() for m in self.masks))
        self.n_excluded = int(sum((~m).sum() for m in self.masks))
        if self.n_used < 3:
            raise ReferenceCurveError(f"only {self.n_used} reference point(s) lie inside the stretch range "
                                  f"[{lo}, {hi}] deg; at least 3 are needed (change the protocol's start_deg / end_deg)")
        J = max(int(m.sum()) for m in self.masks)
        dt, dev = self.plant.dtype, self.plant.device
        # padded reference points per curve: (C, J) angles, torques, weights
        ang = np.zeros((len(curves), J))
        tor = np.zeros((len(curves), J))
        wts = np.zeros((len(curves), J))
        for i, (c, m) in enumerate(zip(self.curves, self.masks)):
            n = int(m.sum())
            ang[i, :n], tor[i, :n], wts[i, :n] = c.angle_deg[m], c.torque_nm[m], 1.0
            ang[i, n:] = c.angle_deg[m][-1]
        if passive is not None:
            missing = {c.velocity_deg_s for c in self.curves} - set(passive.velocities_deg_s)
            if missing:
                raise ValueError(f"the given passive terms lack reflexes-off runs at {sorted(missing)} deg/s")
        self._passive = passive
        self._baseline_velocity_deg_s = float(baseline_velocity_deg_s)
        self.ref_angle = torch.as_tensor(ang, dtype=dt, device=dev)
        self.ref_reflex = torch.as_tensor(tor, dtype=dt, device=dev)
        self.weights = torch.as_tensor(wts, dtype=dt, device=dev)
        # every stretch option checked with the loss' trials (batch of one parameter set), no simulation
        one = torch.tensor([[p.initial for p in self.parameters]], dtype=dt, device=dev)
        validate_stretch(self._trials(one), self._protocol_for(one), self.plant, trajectory=self._trajectory(1),
                         record=LOSS_RECORD_FIELDS)
        self._resolved_protocol: StretchProtocol | None = None
        #: parameter sets of the forward-mode build this loss has run (compile="aot"), else None
        self._forward_mode_sets: int | None = None
        #: parameter sets of the build pair with gradients this loss has run (compile="aot"), else None
        self._reverse_mode_sets: int | None = None
        #: compile="aot" could not build or load its gradient's build: gradients by eager autograd
        self._aot_gradient_unavailable = False
        #: the child process building the reflexes-off runs' step (see _start_passive_build), if any
        self._passive_build: ChildProcess | None = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_passive_build"] = None  # a process handle; the child is this process' helper
        return state

    @property
    def passive(self) -> PassiveTerms:
        """The reflexes-off terms (computed on first use: constructing a loss simulates nothing)."""
        if self._passive is None:
            if self._passive_build is not None:  # its build is being made beside this process: wait
                self._passive_build.wait()  # (a child that failed leaves the build to these runs)
                self._passive_build = None
            self._passive = self._passive_terms(self._baseline_velocity_deg_s)
        return self._passive

    def _start_passive_build(self) -> None:
        """With ``compile="aot"``, before the first evaluation through a build: where the reflexes-off
        runs have no stored build, start making it in a child process
        (:class:`~torchelbow.sim.child.ChildProcess`) while this one builds its gradient's step
        (forward mode's, or the pair with gradients); :attr:`passive` waits for it and then loads it.
        Each build is mostly one thread (Inductor's lowering, then g++), so on two cores a first
        fit takes about the longer build instead of both. Where the build is stored, the terms are
        computed here at once (≈ 0.2 s: a child would cost seconds of imports); where it was
        refused, or with one core, nothing is started and :attr:`passive` proceeds as without."""
        if self._passive is not None or self._passive_build is not None or self.compile != "aot":
            return
        try:
            self._passive = self._passive_terms(self._baseline_velocity_deg_s, aot_build=False)
        except AotBuildMissing:
            if (os.cpu_count() or 1) > 1:
                self._passive_build = ChildProcess.start(_passive_child, self, "the reflexes-off runs' step")
                if self._passive_build is not None:
                    log.info("building the reflexes-off runs' ahead-of-time step in a second process (pid %d), "
                             "beside this one's", self._passive_build.pid)
        except AotUnavailable:  # refused before: the terms run eagerly when needed, saying why
            pass

    @property
    def run_protocol(self) -> StretchProtocol:
        """The protocol the rollouts run: ``protocol`` with a ``"model"`` passive compensation
        calibrated once (not at every loss evaluation)."""
        if self._resolved_protocol is None:
            p = self.protocol
            if isinstance(p.passive_compensation, str) and p.passive_compensation == "model":
                p = replace(p, passive_compensation=calibrate_passive_compensation(self.plant, p))
            self._resolved_protocol = p
        return self._resolved_protocol

    def _passive_terms(self, velocity: float, *, aot_build: bool = True) -> PassiveTerms:
        """Reflexes-off runs → :class:`PassiveTerms`, exactly as the analysis computes them
        (:func:`~torchelbow.experiment.analysis.reflex_torque_terms`): at every reference velocity
        (on each curve's trajectory when given) and, for the decomposition on the protocol's ramp,
        at ``v_0`` (the lowest velocity of the runs is the baseline's, the analysis' rule).
        ``aot_build=False`` (with ``compile="aot"``): only a stored build is used; without one
        :class:`~torchelbow.sim.aot.AotUnavailable` is raised (:class:`~torchelbow.sim.aot.AotBuildMissing`
        where none is stored)."""
        from torchelbow.experiment.analysis import reflex_torque_terms

        refs = [c.velocity_deg_s for c in self.curves]
        if self.trajectories is None and self.protocol.reflex_torque == "decomposition":
            velocities = sorted({float(velocity), *refs})
        else:  # one run per curve: on its trajectory, or the protocol's ramp at its velocity
            velocities = refs
        trajectory = None if self.trajectories is None else self._trajectory(1)
        # with compile="aot" the runs go through a plain ahead-of-time build too: their values are
        # fixed, so one build serves every fit of this protocol and these velocities (the 10 °/s
        # baseline, ≈ 4400 steps, is the loss' longest run: ≈ 9 s eagerly, ≈ 0.2 s built)
        sim = TorchSimulator(self.plant, compile="aot" if self.compile == "aot" else False,
                             aot_fallback=aot_build, aot_build=aot_build)
        with torch.no_grad():
            # the terms read the ramps only (and the loss' rollouts end after them, see simulate)
            off = run_stretch([Trial(spasticity_preset("none"), v, "reflex-off") for v in velocities],
                              self.run_protocol, plant=self.plant, trajectory=trajectory, stop_after_ramp=True,
                              simulator=sim)
            terms, _, _ = reflex_torque_terms(off, plant=self.plant, trajectory=trajectory)
        return PassiveTerms(terms, tuple(sorted(set(velocities))))

    def _trajectory(self, S: int) -> Trajectory | None:
        """The robot's reference of S × C trials (trial s * C + c follows curve c's trajectory), or
        None: the protocol's ramp."""
        if self.trajectories is None:
            return None
        if len(self.trajectories) == 1:
            return self.trajectories[0]
        C = len(self.trajectories)  # trial s * C + c follows trajectories[c]
        return PerTrialTrajectory([(tr, [s * C + c for s in range(S)]) for c, tr in enumerate(self.trajectories)], S * C)

    def reflex_params(self, values: torch.Tensor) -> tuple[ReflexParams, torch.Tensor | None]:
        """(S, P) values → batched ReflexParams with (S, R) tensors, and delay (S,) or None."""
        S = values.shape[0]
        dt, dev = values.dtype, values.device
        base = self.base.tensors(dt, dev)
        fields = {k: v.expand(S, self.n_reflex).clone() for k, v in base.items()}
        delay = None
        for j, p in enumerate(self.parameters):
            if p.is_delay:
                delay = values[:, j]
                continue
            for f in p.fields:
                if p.muscle is None:
                    fields[f] = values[:, j : j + 1].expand(S, self.n_reflex)
                else:
                    col = torch.zeros(self.n_reflex, dtype=torch.bool, device=dev)
                    col[p.muscle] = True
                    fields[f] = torch.where(col, values[:, j : j + 1], fields[f])
        return ReflexParams(**fields, model=self.base.model), delay

    def _trials(self, values: torch.Tensor) -> list[Trial]:
        """The S × C trials of ``values`` (S, P): trial ``s * C + c`` = set ``s`` at curve ``c``'s velocity."""
        S, C = values.shape[0], len(self.curves)
        params, _ = self.reflex_params(values)
        rows = {f: getattr(params, f).repeat_interleave(C, dim=0) for f in _GAIN_FIELDS + _THRESHOLD_FIELDS}
        return [Trial(ReflexParams(**{f: v[b] for f, v in rows.items()}, model=self.base.model),
                      self.curves[b % C].velocity_deg_s) for b in range(S * C)]

    def _protocol_for(self, values: torch.Tensor, protocol: StretchProtocol | None = None) -> StretchProtocol:
        """``protocol`` (default the loss') with a fitted delay (S × C,) when ``values`` carry one."""
        protocol = protocol or self.protocol
        _, delay = self.reflex_params(values)
        if delay is None:
            return protocol
        return replace(protocol, reflex=replace(protocol.reflex, delay_s=delay.repeat_interleave(len(self.curves))))

    def simulate(self, values: torch.Tensor, *, compile: bool | str | None = None, whole: bool = False,
                 aot_fallback: bool = True):
        """Run the S × C trials; returns the StretchResult (trial index = s * C + c).
        ``compile`` overrides the loss' setting for this call; ``aot_fallback=False`` raises
        :class:`~torchelbow.sim.aot.AotUnavailable` where an ``"aot"`` build cannot be made or
        loaded, instead of running eagerly. The rollouts end at the first step
        after the ramps (``run_stretch(stop_after_ramp=True)``): the loss reads nothing later, and
        the steps before are those of the whole stretch (``whole=True`` runs the hold after too)."""
        S = values.shape[0]
        sim = TorchSimulator(self.plant, compile=self.compile if compile is None else compile,
                             checkpoint_every=self.checkpoint_every, aot_fallback=aot_fallback)
        return run_stretch(self._trials(values), self._protocol_for(values, self.run_protocol), plant=self.plant,
                           trajectory=self._trajectory(S), simulator=sim, record=LOSS_RECORD_FIELDS,
                           stop_after_ramp=not whole)

    def reflex_torque(self, result) -> torch.Tensor:
        """``T_s`` (B, T) of a :meth:`simulate` result: THE reflex torque of the analysis
        (:func:`~torchelbow.experiment.analysis.reflex_torque`) with this loss' reflexes-off terms."""
        from torchelbow.experiment.analysis import reflex_torque

        return reflex_torque(result, self.passive.terms)

    def _runs_without_gradient(self, values: torch.Tensor) -> list[tuple[StretchResult, int]]:
        """The S × C trials of ``values`` (S, P) run without gradient, as ``(result, n)`` pairs, in
        order: the first ``n × C`` trials of each result are the next ``n`` sets.

        Through the loss' own forward-mode build when it has one (``compile="aot"`` after an
        evaluation, no fitted delay): the sets in groups of that build's number of sets (the last
        group padded with its last set), run as in :meth:`rmse_and_jacobian` and their tangents
        dropped — ≈ 0.1 s a group instead of seconds eagerly, equal to eager to round-off (the
        build's verification); or through its build pair with gradients (reverse mode), its forward
        step with the values as its inputs, nothing run backward. A fitted delay's whole steps are a
        build's constant, so another delay could need a new build: such losses, and every other, run
        once eagerly, as a no-grad rollout would otherwise need its own compilation (tens of seconds)."""
        from torch.autograd import forward_ad

        values = values.detach()
        S = self._forward_mode_sets or self._reverse_mode_sets
        if S is None or any(p.is_delay for p in self.parameters):
            return self._eager_runs_without_gradient(values)
        runs = []
        try:
            for group in values.split(S):
                n = group.shape[0]
                padded = torch.cat([group, group[-1:].expand(S - n, -1)])
                if self._forward_mode_sets is not None:
                    with torch.no_grad(), forward_ad.dual_level():
                        res = self._simulate_replicas(padded, aot_fallback=False)
                else:  # the build pair's forward step (its inputs are values that require grad); no backward
                    with torch.enable_grad():
                        res = self.simulate(padded.requires_grad_(True), aot_fallback=False)
                    res = replace(res, record=res.record.detach())
                runs.append((res, n))  # out of the dual level: its tensors are plain again
        except AotUnavailable as exc:
            # (the build gone since the fit, e.g. its cache cleared): eager forward mode or an eager
            # rollout with gradients would cost many times one plain eager run of every set
            warnings.warn(f"compile='aot': {exc}; the rollouts without gradient run eagerly instead",
                          AotFallbackWarning, stacklevel=3)
            return self._eager_runs_without_gradient(values)
        return runs

    def _eager_runs_without_gradient(self, values: torch.Tensor) -> list[tuple[StretchResult, int]]:
        """All S sets of ``values`` (S, P) in one eager no-grad rollout (:meth:`_runs_without_gradient`)."""
        with torch.no_grad():
            return [(self.simulate(values, compile=False), values.shape[0])]

    def reflex_curves(self, values: torch.Tensor) -> list[tuple[np.ndarray, np.ndarray]]:
        """Simulated ``T_s`` vs angle on the ramp, per trial (parameter set-major), for plotting
        (rollouts without gradient: see :meth:`_runs_without_gradient`)."""
        out = []
        C = len(self.curves)
        for res, n in self._runs_without_gradient(values):
            with torch.no_grad():
                series = self.reflex_torque(res)
            for b in range(n * C):
                m = res.on_ramp[b]
                out.append((res.angle_deg[b][m].cpu().numpy(), series[b][m].cpu().numpy()))
        return out

    def predict(self, values: torch.Tensor) -> torch.Tensor:
        """Simulated ``T_s`` at the reference angles, (S, C, J) (padding beyond each curve's points
        repeats its last angle; see ``weights``); differentiable in ``values``."""
        return self.predict_from(self.simulate(values))

    def predict_from(self, result) -> torch.Tensor:
        """:meth:`predict` of the S × C trials of a :meth:`simulate` result: (S, C, J)."""
        return self._at_angles(result, self.ref_angle)

    def _at_angles(self, result, angles: torch.Tensor) -> torch.Tensor:
        """``T_s`` of the S × C trials at ``angles`` (C, J) on the ramp: (S, C, J)."""
        C = len(self.curves)
        S = len(result.trials) // C
        return interpolate_on_ramp(result, angles.repeat(S, 1), self.reflex_torque(result)).reshape(S, C, -1)

    def grid_rmse(self, values: torch.Tensor, grid_deg: Sequence[float] | np.ndarray | None = None) -> torch.Tensor:
        """RMSE (S,) in N·m on an angle grid, no gradient: the simulated ``T_s`` against each
        reference linearly interpolated on its (angle-sorted) points, at the grid angles that lie
        inside both the reference's angle range and the stretch (default grid :data:`RMSE_GRID_DEG`:
        100 angles evenly spaced over 81–148°, the McPherson curve's range). A score that does not
        depend on where a reference happens to have its points. Rollouts without gradient (see
        :meth:`_runs_without_gradient`)."""
        grid = np.asarray(RMSE_GRID_DEG if grid_deg is None else grid_deg, dtype=np.float64)
        lo, hi = self.protocol.start_deg, self.protocol.end_deg
        inside = [(grid >= max(c.angle_deg[0], lo)) & (grid <= min(c.angle_deg[-1], hi)) for c in self.curves]
        n = sum(int(m.sum()) for m in inside)
        if n == 0:
            raise ValueError(f"no grid angle lies inside both the references' angle ranges and the stretch [{lo}, {hi}] deg")
        ang = np.broadcast_to(grid, (len(self.curves), grid.size)).copy()
        ref = np.stack([np.interp(grid, c.angle_deg, c.torque_nm) for c in self.curves])
        w = np.stack(inside).astype(np.float64)
        dt, dev = self.plant.dtype, self.plant.device
        angles = torch.as_tensor(ang, dtype=dt, device=dev)
        with torch.no_grad():
            sim = torch.cat([self._at_angles(res, angles)[:k] for res, k in self._runs_without_gradient(values)])
            err = (sim - torch.as_tensor(ref, dtype=dt, device=dev)) * torch.as_tensor(w, dtype=dt, device=dev)
            return torch.sqrt(err.pow(2).sum(dim=(1, 2)) / n)

    def rmse_from(self, result) -> torch.Tensor:
        """Per-set RMSE (S,) in N·m of a :meth:`simulate` result (what :meth:`__call__` returns)."""
        err = (self.predict_from(result) - self.ref_reflex) * self.weights
        return safe_sqrt(err.pow(2).sum(dim=(1, 2)) / self.n_used)

    def rmse_and_jacobian(self, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-set RMSE (S,) and its Jacobian (S, P) in the values, by forward mode: the S sets run
        as P replicas, replica ``p`` carrying the tangent of value ``p`` (``torch.autograd.forward_ad``),
        in one batch of P × S × C trials; with ``compile="aot"`` through a forward-mode build
        (:mod:`torchelbow.sim.aot_jvp`), else eagerly. No graph is kept, nothing runs backward."""
        if self.compile == "aot":
            try:
                return self._forward_mode(values, compile="aot")
            except AotUnavailable as exc:
                warnings.warn(f"compile='aot': {exc}; running eagerly", AotFallbackWarning, stacklevel=2)
        return self._forward_mode(values, compile=False)

    def _forward_mode(self, values: torch.Tensor, compile: bool | str) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`rmse_and_jacobian` through the ``compile`` engine; with ``"aot"``, raises
        :class:`~torchelbow.sim.aot.AotUnavailable` where its build cannot be made or loaded."""
        from torch.autograd import forward_ad

        S, P = values.shape
        with torch.no_grad(), forward_ad.dual_level():
            result = self._simulate_replicas(values.detach(), compile=compile, aot_fallback=False)
            primal, tangent = forward_ad.unpack_dual(self.rmse_from(result))
        if compile == "aot":
            self._forward_mode_sets = S  # the build exists: rollouts without gradient reuse it
        return primal[:S].clone(), tangent.reshape(P, S).T.contiguous()

    def _reverse_mode(self, values: torch.Tensor) -> torch.Tensor:
        """:meth:`__call__` through the build pair with gradients (``compile="aot"``, reverse mode):
        the values' rollouts are one autograd node each way. Runs the pair even where no gradient
        is asked for (``torch.no_grad()``, values that do not require grad), the result then
        detached: a plain build would be keyed by the values, one build per evaluation. Raises
        :class:`~torchelbow.sim.aot.AotUnavailable` where the pair cannot be built or loaded."""
        wanted = torch.is_grad_enabled() and values.requires_grad
        with torch.enable_grad():
            rmse = self.rmse_from(self.simulate(values if wanted else values.detach().requires_grad_(True),
                                                aot_fallback=False))
        self._reverse_mode_sets = values.shape[0]  # the pair exists: rollouts without gradient reuse it
        return rmse if wanted else rmse.detach()

    def _simulate_replicas(self, values: torch.Tensor, **options):
        """:meth:`simulate` of ``values`` (S, P) as P replicas, replica ``p`` carrying the tangent of
        value ``p``: P × S × C trials (index ``(p * S + s) * C + c``). Inside a forward-AD dual level."""
        from torch.autograd import forward_ad

        S, P = values.shape
        eye = torch.eye(P, dtype=values.dtype, device=values.device)
        return self.simulate(forward_ad.make_dual(values.repeat(P, 1), eye.repeat_interleave(S, dim=0)), **options)

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        """Per-set RMSE (S,) in N·m over all used reference points of all curves (differentiable in
        ``values``: by autograd through the rollouts, or with ``compile="aot"`` by forward mode,
        :meth:`rmse_and_jacobian`)."""
        if self.compile == "aot" and not self._aot_gradient_unavailable:
            self._start_passive_build()
            reverse = len(self.parameters) > FORWARD_MODE_MAX_PARAMETERS
            try:
                if reverse:
                    return self._reverse_mode(values)
                # (outside the autograd node: a custom Function's forward turns forward mode off)
                rmse, jacobian = self._forward_mode(values, compile="aot")
            except AotUnavailable as exc:
                # forward mode without its build runs eagerly at ≈ 20× the cost of an eager autograd
                # evaluation (55 s vs 2.7 s for the McPherson fit): autograd instead, from now on
                self._aot_gradient_unavailable = True
                why = "" if reverse else " (eager forward mode costs ≈ 20× more per evaluation)"
                warnings.warn(f"compile='aot': {exc}; the loss takes its gradients by autograd through eager "
                              f"rollouts instead{why}", AotFallbackWarning, stacklevel=2)
            else:
                return _ForwardModeRMSE.apply(values, rmse, jacobian)
        return self.rmse_from(self.simulate(values, compile=False if self._aot_gradient_unavailable else None))


class _ForwardModeRMSE(torch.autograd.Function):
    """An RMSE (S,) and its Jacobian (S, P) from :meth:`StretchLoss.rmse_and_jacobian` as an
    autograd node of the values: the RMSE forward, ``grad · J`` backward."""

    @staticmethod
    def forward(ctx, values: torch.Tensor, rmse: torch.Tensor, jacobian: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(jacobian)
        return rmse.clone()

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (jacobian,) = ctx.saved_tensors
        return grad.unsqueeze(1) * jacobian, None, None


def _passive_child(loss: StretchLoss) -> None:
    """A child process' work (:class:`~torchelbow.sim.child.ChildProcess`): the pickled loss'
    reflexes-off runs, so that their ahead-of-time build is stored for the parent to load."""
    loss._passive_terms(loss._baseline_velocity_deg_s)


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(x)`` (x ≥ 0) whose gradient at ``x = 0`` is 0 instead of inf: an RMSE of exactly zero
    (a fit that reproduces a synthetic curve bit for bit) is the loss' minimum, and the optimiser,
    which minimises RMSE², would otherwise get ``0 · inf = NaN`` there. Equal to ``torch.sqrt``
    (value and gradient) wherever ``x > 0``."""
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def interpolate_on_ramp(result, angles_deg: torch.Tensor, series: torch.Tensor | None = None) -> torch.Tensor:
    """A (B, T) series (default: the resistance torque) at the given angles (B, J), linear in the
    simulated angle on each trial's constant-velocity part; differentiable in the series and the
    simulated angles."""
    theta = result.angle_deg
    torque = result.resistance_torque_nm if series is None else series
    ramp = result.on_ramp
    t = result.time_s
    with torch.no_grad():
        before = result.before_ramp
        key = torch.where(ramp, theta, torch.where(before, torch.full_like(theta, -math.inf),
                                                   torch.full_like(theta, math.inf)))
        key = torch.cummax(key, dim=1).values  # sortable even if a reflex makes θ wobble
        idx = torch.searchsorted(key.contiguous(), angles_deg.detach().contiguous()).clamp(1, theta.shape[1] - 1)
    k0, k1 = idx - 1, idx
    th0, th1 = theta.gather(1, k0), theta.gather(1, k1)
    tq0, tq1 = torque.gather(1, k0), torque.gather(1, k1)
    span = th1 - th0
    w = (angles_deg - th0) / torch.where(span.abs() > 1e-12, span, torch.ones_like(span))
    return tq0 + w * (tq1 - tq0)


def _to_raw(value: float, p: FitParameter) -> float:
    frac = (value - p.lower) / (p.upper - p.lower)
    frac = min(max(frac, 1e-4), 1 - 1e-4)  # a start exactly on a bound sits just inside it
    return math.log(frac / (1 - frac))


def _from_raw(raw: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    return lower + (upper - lower) * torch.sigmoid(raw)


def check_initial(parameters: Sequence[FitParameter], initial: dict[str, float] | None) -> list[float]:
    """Starting values of ``parameters`` (``initial`` by name, else each parameter's ``initial``);
    raises ``ValueError`` naming an unknown parameter or a value outside its range."""
    initial = dict(initial or {})
    unknown = set(initial) - {p.name for p in parameters}
    if unknown:
        raise ValueError(f"initial values given for unknown parameter(s) {sorted(unknown)}; "
                         f"fitted: {[p.name for p in parameters]}")
    start = [initial.get(p.name, p.initial) for p in parameters]
    for p, v in zip(parameters, start):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and p.lower <= v <= p.upper):
            raise ValueError(f"initial value of {p.name} = {v} must lie in [{p.lower:g}, {p.upper:g}]")
    return [float(v) for v in start]


def _start_points(parameters: Sequence[FitParameter], start: list[float], cfg: FitConfig) -> torch.Tensor:
    """Raw starting points (S, P), float64 CPU: restart 0 at ``start``, the others uniform in each
    parameter's restart range (from ``cfg.seed``)."""
    values = torch.tensor([start], dtype=torch.float64)
    if cfg.restarts > 1:
        gen = torch.Generator().manual_seed(cfg.seed)
        u = torch.rand(cfg.restarts - 1, len(parameters), generator=gen, dtype=torch.float64)
        rlo, rhi = (torch.tensor([p.restart_bounds[i] for p in parameters], dtype=torch.float64) for i in (0, 1))
        values = torch.cat([values, rlo + (rhi - rlo) * u])
    return torch.tensor([[_to_raw(float(x), p) for x, p in zip(row, parameters)] for row in values],
                        dtype=torch.float64)


class _Objective:
    """The optimisers' objective: raw values (S, P) → (RMSE² (S,), its gradient (S, P)).

    Keeps every restart's best point over all evaluations (``best_rmse`` (S,), ``best_values``
    (S, P), on the CPU), counts evaluations and turns non-finite losses, gradients or a failed
    simulation after the first evaluation into :class:`FitDivergedError` with the last good
    parameters."""

    def __init__(self, loss, raw0: torch.Tensor):
        self.loss = loss
        params = loss.parameters
        dt, dev = loss.plant.dtype, loss.plant.device
        self.lower = torch.tensor([p.lower for p in params], dtype=dt, device=dev)
        self.upper = torch.tensor([p.upper for p in params], dtype=dt, device=dev)
        self.best_rmse = torch.full((raw0.shape[0],), math.inf, dtype=torch.float64)
        self.best_values = self.values(raw0).detach().cpu().double()
        self.evaluations = 0
        self.initial_rmse = math.nan
        self.iteration = 0  # for messages; set by the optimiser loop

    def values(self, raw: torch.Tensor) -> torch.Tensor:
        return _from_raw(raw, self.lower, self.upper)

    def named(self, values: torch.Tensor) -> dict[str, float]:
        return {p.name: float(x) for p, x in zip(self.loss.parameters, values.detach().cpu())}

    @property
    def i_best(self) -> int:
        return int(torch.argmin(self.best_rmse))

    @property
    def last_good(self) -> dict[str, float]:
        return self.named(self.best_values[self.i_best])

    def __call__(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        it = self.iteration
        if not bool(torch.isfinite(raw).all()):
            raise FitDivergedError(f"the parameters became non-finite at iteration {it}", self.last_good)
        x = raw.detach().clone().requires_grad_(True)
        try:
            rmse = self.loss(self.values(x))
        except (ValueError, RuntimeError) as exc:
            if self.evaluations == 0:
                raise
            raise FitDivergedError(f"the simulation failed at iteration {it} ({exc})", self.last_good) from exc
        if not bool(torch.isfinite(rmse.detach()).all()):
            raise FitDivergedError(f"loss became non-finite at iteration {it}", self.last_good)
        # minimise the MSE (RMSE²): the same minimiser per restart, but smooth where the residual
        # vanishes (the RMSE is a cone there), so L-BFGS converges fast on exactly fittable curves
        (grad,) = torch.autograd.grad(rmse.pow(2).sum(), x)
        if not bool(torch.isfinite(grad).all()):
            raise FitDivergedError(f"gradient became non-finite at iteration {it}", self.last_good)
        rmse = rmse.detach()
        self.evaluations += 1
        if self.evaluations == 1:
            self.initial_rmse = float(rmse[0])
        fc = rmse.cpu().double()
        improved = fc < self.best_rmse
        self.best_rmse = torch.where(improved, fc, self.best_rmse)
        self.best_values = torch.where(improved.unsqueeze(1), self.values(raw.detach()).cpu().double(),
                                       self.best_values)
        return rmse.pow(2), grad.detach()


def _adam(objective: _Objective, raw: torch.Tensor, grad: torch.Tensor, cfg: FitConfig, after_iteration) -> None:
    """``torch.optim.Adam`` on the raw values (elementwise, so the restarts stay independent)."""
    leaf = raw.clone().requires_grad_(True)
    opt = torch.optim.Adam([leaf], lr=cfg.learning_rate)
    for it in range(1, cfg.iterations + 1):
        leaf.grad = grad.clone()
        opt.step()
        objective.iteration = it
        _, grad = objective(leaf.detach())
        if after_iteration(it):
            return


def fit_reflex(loss: StretchLoss, config: FitConfig | None = None, initial: dict[str, float] | None = None) -> FitResult:
    """Minimise ``loss`` over its parameters with L-BFGS or Adam, several restarts in one batch.

    ``initial`` (by parameter name) is checked before anything is simulated. The optimiser works on
    the unconstrained raw values (see the module docstring); every loss evaluation runs all
    restarts as one batch (a fixed batch size, so a compiled rollout compiles once). *L-BFGS* is
    :func:`~torchelbow.experiment.lbfgs.batched_lbfgs` (a curvature history and a Wolfe line search
    per restart, no trial step moving a raw value by more than 2, i.e. 0.12 → 0.88 of a
    parameter's range: a quasi-Newton step can otherwise throw a parameter deep into the sigmoid's
    flat tails); *Adam* takes one evaluation per iteration. The result is the best point of any
    restart over all evaluations.

    Raises:
        ValueError: an unknown parameter or an initial value outside its range (before any simulation).
        FitDivergedError: the loss or a gradient became non-finite, or the simulation failed on
            non-finite values, after the first evaluation (with the last good parameters).
    """
    from tqdm.auto import tqdm

    cfg = config or FitConfig()
    start = check_initial(loss.parameters, initial)
    dt, dev = loss.plant.dtype, loss.plant.device
    raw0 = _start_points(loss.parameters, start, cfg).to(dtype=dt, device=dev)
    objective = _Objective(loss, raw0)
    history: list[float] = []
    t0 = time.perf_counter()
    S = cfg.restarts
    with tqdm(total=cfg.iterations, desc=f"fit ({cfg.optimizer}, {S} restart{'s' * (S > 1)})",
              disable=not cfg.progress, leave=False) as bar:

        def after_iteration(it: int, *_) -> bool:
            """Record the best loss; True when it improved by less than the tolerance over ``patience``."""
            cur = float(objective.best_rmse.min())
            history.append(cur)
            bar.update(1)
            bar.set_postfix(rmse_nm=f"{cur:.4f}", evals=objective.evaluations)
            objective.iteration = it
            return (len(history) > cfg.patience
                    and history[-cfg.patience - 1] - cur <= cfg.tolerance * max(cur, 1e-12))

        # the bar says what its first (longest) evaluation is doing instead of sitting silently at 0 %
        first = "first loss + gradient evaluation"
        if getattr(loss, "compile", False):
            first += ": building the compiled rollouts, or loading them from the cache (tens of seconds the first time)"
        bar.set_postfix_str(first, refresh=True)
        f, g = objective(raw0)
        history.append(float(objective.best_rmse.min()))
        bar.set_postfix(rmse_nm=f"{history[-1]:.4f}", evals=objective.evaluations)
        if cfg.optimizer == "adam":
            _adam(objective, raw0, g, cfg, after_iteration)
        else:
            batched_lbfgs(objective, raw0, f0=f, g0=g, max_iterations=cfg.iterations, history_size=cfg.history_size,
                          max_line_search=cfg.max_line_search, max_step=_MAX_RAW_STEP, callback=after_iteration)
    i = objective.i_best
    final = objective.best_values[i].unsqueeze(0).to(dtype=dt, device=dev)
    rp, delay = loss.reflex_params(final)
    result = FitResult(objective.named(final[0]), float(objective.best_rmse[i]), objective.initial_rmse,
                       len(history) - 1, time.perf_counter() - t0, objective.best_rmse.tolist(), loss.n_used,
                       loss.n_excluded, history, reflex_params=rp, delay_s=None if delay is None else float(delay[0]),
                       n_evaluations=objective.evaluations)
    if isinstance(loss, StretchLoss):
        result.profile = getattr(loss.protocol, "profile", "custom")
        if cfg.report_grid:
            hand = hand_picked_values(loss.parameters, loss.protocol)
            sets = final if hand is None else torch.cat([final, hand.to(dtype=dt, device=dev)])
            grid = loss.grid_rmse(sets).tolist()
            result.rmse_grid_nm = grid[0]
            result.hand_picked_rmse_grid_nm = None if hand is None else grid[1]
        result.wall_s = time.perf_counter() - t0
    return result


def hand_picked_values(parameters: Sequence[FitParameter], protocol: StretchProtocol | None = None,
                       gain: float = HAND_PICKED_GAIN, threshold: float = HAND_PICKED_THRESHOLD) -> torch.Tensor | None:
    """The paper's hand-picked setting as values (1, P) of ``parameters``: every gain ``gain``,
    every threshold ``threshold``, a fitted delay at the protocol's delay; None when a parameter
    is none of these or the value lies outside its bounds."""
    out = []
    for p in parameters:
        if p.is_delay:
            v = float(torch.as_tensor((protocol or StretchProtocol()).reflex.delay_s).detach().reshape(-1)[0])
        elif all(f in _GAIN_FIELDS for f in p.fields):
            v = gain
        elif all(f in _THRESHOLD_FIELDS for f in p.fields):
            v = threshold
        else:
            return None
        if not p.lower <= v <= p.upper:
            return None
        out.append(v)
    return torch.tensor([out], dtype=torch.float64)


#: raw units: sigmoid(±2) = 0.12 / 0.88 of a parameter's range
_MAX_RAW_STEP = 2.0
