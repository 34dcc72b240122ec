"""Fit reflex parameters to measured torque–angle curves by gradient through the stretch rollouts.

Loss (what is fitted)
---------------------
The *reflex torque* ``T_s`` of the simulated stretch at each reference curve's velocity is compared
with the reference torque at the reference angles. ``T_s`` is defined exactly as in
:mod:`torchelbow.experiment.analysis` (one definition for analysis, figures and fitting):
``T_s = T_total - T_i - T_v - T_e(θ)`` — resistance torque (positive opposes extension) minus the
measured inertial torque ``I_eff θ̈``, minus the viscous torque ``b_v (θ̇ - v_0)`` and the passive
elastic baseline ``T_e(θ)`` of a reflexes-off stretch at ``v_0`` = ``baseline_velocity_deg_s``
(default 10 °/s, the paper's lowest velocity; a slower reference curve lowers ``v_0`` to its own
velocity, as the analysis uses the sweep's lowest). ``T_e``, ``b_v`` and ``I_eff`` come from
reflexes-off runs with the same protocol at ``v_0`` and at every reference velocity
(:class:`PassiveTerms`), computed once and not differentiated; the per-step series is
linearly interpolated at each reference angle on the constant-velocity part of the stretch and is
differentiable in the reflex parameters. The loss is the RMSE over all points of all curves (N·m),
``sqrt(Σ_curves Σ_points (T_s,sim(θ_j) - T_s,ref(θ_j))² / N)``, every point weighted equally (a
curve with more points weighs more). The optimisers minimise its square, the MSE (same minimiser,
smooth where the residual vanishes); everything reported is the RMSE.
Reference points outside the stretch's angle range cannot be simulated: they are excluded and
counted (``FitResult.n_points_excluded``, printed by the CLI); fewer than 3 remaining points is an
error.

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

Compiled rollouts (``compile=True``) compile once per batch size and trajectory (start/end angle,
holds and velocities are constants of the compiled step); with a fitted delay, every change of
the delay's whole number of plant steps (2 ms) changes the delay line's length and recompiles.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from torchelbow.sim.plant import ElbowPlant
from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch
from torchelbow.control.reflex import ReflexParams, spasticity_preset

__all__ = [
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
    "fit_reflex",
    "interpolate_on_ramp",
]

_GAIN_FIELDS = ("gain_length", "gain_velocity", "gain_force")
#: what the loss reads from a rollout (T_total, T_i, T_v and the angle); recording only these
#: keeps a fit's backward from storing every muscle's series at every step
LOSS_RECORD_FIELDS = ("time", "q", "qdot", "qacc", "motor_torque")
_THRESHOLD_FIELDS = ("threshold_length", "threshold_velocity", "threshold_force")


class ReferenceCurveError(ValueError):
    """A reference curve that cannot be fitted (empty, non-numeric, too few points, ...)."""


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
    """Read ``angle_deg,torque_nm`` (``#`` comments allowed, points in any order)."""
    path = Path(path)
    if not path.is_file():
        raise ReferenceCurveError(f"reference file not found: {path}")
    if not (math.isfinite(velocity_deg_s) and velocity_deg_s > 0):
        raise ReferenceCurveError(f"reference velocity must be > 0 deg/s, got {velocity_deg_s}")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ReferenceCurveError(f"{path}: the file is empty (no header, no data)")
    reader = csv.DictReader(lines)
    cols = [c.strip() for c in reader.fieldnames or []]
    if not {"angle_deg", "torque_nm"} <= set(cols):
        raise ReferenceCurveError(f"{path}: expected header 'angle_deg,torque_nm', found {cols}")
    angles, torques = [], []
    for i, row in enumerate(reader, start=2):
        row = {(k or "").strip(): v for k, v in row.items()}
        try:
            a, t = float(row["angle_deg"]), float(row["torque_nm"])
        except (TypeError, ValueError):
            raise ReferenceCurveError(f"{path}: data row {i} is not numeric: {row}") from None
        if not (math.isfinite(a) and math.isfinite(t)):
            raise ReferenceCurveError(f"{path}: data row {i} contains NaN or inf: {row}")
        angles.append(a)
        torques.append(t)
    if len(angles) < 3:
        raise ReferenceCurveError(f"{path}: a reference curve needs at least 3 points, got {len(angles)}")
    order = np.argsort(angles, kind="stable")
    return ReferenceCurve(float(velocity_deg_s), np.asarray(angles)[order], np.asarray(torques)[order], str(path))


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
    """Optimiser settings. ``restarts`` ≥ 1 (restart 0 starts at the parameters' initial values,
    the others uniformly at random in each parameter's ``restart_range``, from ``seed``); stop after
    ``iterations`` or when the best loss improved by less than ``tolerance`` (relative) over
    ``patience`` iterations."""

    optimizer: Literal["adam", "lbfgs"] = "adam"
    iterations: int = 60
    learning_rate: float = 0.1
    tolerance: float = 1e-4
    patience: int = 10
    restarts: int = 1
    seed: int = 0
    progress: bool = True
    history_size: int = 10  # L-BFGS curvature pairs per restart
    max_line_search: int = 8  # L-BFGS loss evaluations per iteration at most

    def __post_init__(self) -> None:
        if self.optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {self.optimizer!r}")
        if self.iterations < 0 or self.restarts < 1 or self.patience < 1:
            raise ValueError("iterations must be ≥ 0, restarts ≥ 1, patience ≥ 1")
        if self.history_size < 1 or self.max_line_search < 1:
            raise ValueError("history_size and max_line_search must be ≥ 1")
        if not (self.learning_rate > 0 and self.tolerance >= 0):
            raise ValueError("learning_rate must be > 0 and tolerance ≥ 0")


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

    def to_json(self) -> dict:
        return {"params": self.params, "rmse_nm": self.rmse_nm, "initial_rmse_nm": self.initial_rmse_nm,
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
    differentiated: ``baseline`` = ``T_e(θ)`` (an :class:`~torchelbow.experiment.analysis.PassiveBaseline`),
    the viscous damping ``b_v`` (N·m·s/rad, 0 when it cannot be estimated, e.g. one velocity),
    the effective inertia ``I_eff`` (kg·m²) and the baseline velocity ``v_0`` (°/s).

    Reuse one (``StretchLoss(..., passive=other.passive)``) for new reference curves on the same
    protocol and velocities: it saves the reflexes-off runs (the one at ``v_0`` is the longest)."""

    baseline: object
    viscous_damping: float
    effective_inertia: float
    baseline_velocity_deg_s: float
    velocities_deg_s: tuple[float, ...]


class StretchLoss:
    """Differentiable RMSE of simulated vs reference reflex torque for a batch of parameter sets.

    ``__call__(values)`` with ``values`` (S, P) (S parameter sets, columns = ``parameters``) returns
    the per-set RMSE (S,) in N·m. Builds S × len(curves) trials and runs them as one batch.
    ``compile``/``checkpoint_every`` are passed to the rollout (compile pays off after a few
    iterations; checkpointing trades recomputation for memory in long or large fits).
    ``passive``: reflexes-off terms to reuse (see :class:`PassiveTerms`); by default computed here
    at ``v_0 = min(baseline_velocity_deg_s, lowest reference velocity)`` — the analysis' rule, the
    sweep's lowest velocity — and at every reference velocity.
    """

    def __init__(self, curves: Sequence[ReferenceCurve], parameters: Sequence[FitParameter], base: ReflexParams,
                 protocol: StretchProtocol | None = None, *, baseline_velocity_deg_s: float = 10.0,
                 plant: ElbowPlant | None = None, dtype: torch.dtype = torch.float64, device=None,
                 compile: bool = False, checkpoint_every: int | None = None,
                 passive: PassiveTerms | None = None):
        self.compile = compile
        self.checkpoint_every = checkpoint_every
        if not curves:
            raise ReferenceCurveError("at least one reference curve is needed")
        self.protocol = protocol or StretchProtocol()
        self.plant = plant or ElbowPlant(gravity=self.protocol.gravity, dtype=dtype, device=device)
        self.curves = list(curves)
        self.parameters = list(parameters)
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
                                  f"[{lo}, {hi}] deg; at least 3 are needed (change --start-angle/--end-angle)")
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
        if passive is None:
            passive = self._passive_terms(baseline_velocity_deg_s)
        else:
            missing = {c.velocity_deg_s for c in self.curves} - set(passive.velocities_deg_s)
            if missing:
                raise ValueError(f"the given passive terms lack reflexes-off runs at {sorted(missing)} deg/s")
        self.passive = passive
        self.viscous_damping = passive.viscous_damping
        self.effective_inertia = passive.effective_inertia
        self.baseline_speed_rad_s = math.radians(passive.baseline_velocity_deg_s)
        self._baseline_fn = passive.baseline
        base_te = passive.baseline(ang)
        self.ref_angle = torch.as_tensor(ang, dtype=dt, device=dev)
        self.ref_reflex = torch.as_tensor(tor, dtype=dt, device=dev)
        self.weights = torch.as_tensor(wts, dtype=dt, device=dev)
        self.baseline = torch.as_tensor(base_te, dtype=dt, device=dev)  # T_e at the reference angles

    def _passive_terms(self, velocity: float) -> PassiveTerms:
        """Reflexes-off runs at ``v_0`` and at every reference velocity → :class:`PassiveTerms`
        (``T_e``, ``b_v``, ``I_eff`` exactly as :func:`torchelbow.experiment.analysis.analyze` computes them)."""
        from torchelbow.experiment.analysis import analyze

        self.protocol.check_velocity(velocity)
        velocities = sorted({float(velocity), *(c.velocity_deg_s for c in self.curves)})
        with torch.no_grad():
            off = run_stretch([Trial(spasticity_preset("none"), v) for v in velocities], self.protocol,
                              plant=self.plant)
        passive = analyze(off, plant=self.plant)  # v_0 = the lowest velocity, as in the analysis
        b_v = passive.settings["viscous_damping_nm_s_per_rad"]
        return PassiveTerms(passive.baseline, float(b_v) if math.isfinite(b_v) else 0.0,
                            float(passive.settings["effective_inertia_kg_m2"]),
                            float(passive.settings["baseline_velocity_deg_s"]), tuple(velocities))

    def reflex_params(self, values: torch.Tensor) -> tuple[ReflexParams, torch.Tensor | None]:
        """(S, P) values → batched ReflexParams with (S, R) tensors, and delay (S,) or None."""
        S = values.shape[0]
        dt, dev = values.dtype, values.device
        base = self.base.tensors(dt, dev)
        fields = {k: v.expand(S, self.n_reflex).clone() for k, v in base.items()}
        delay = None
        for j, p in enumerate(self.parameters):
            if p.fields == ("delay_s",):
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

    def simulate(self, values: torch.Tensor, *, compile: bool | None = None):
        """Run the S × C trials; returns the StretchResult (trial index = s * C + c).
        ``compile`` overrides the loss' setting for this call."""
        S, C = values.shape[0], len(self.curves)
        params, delay = self.reflex_params(values)
        rows = {f: getattr(params, f).repeat_interleave(C, dim=0) for f in _GAIN_FIELDS + _THRESHOLD_FIELDS}
        trials = [Trial(ReflexParams(**{f: v[b] for f, v in rows.items()}, model=self.base.model),
                        self.curves[b % C].velocity_deg_s) for b in range(S * C)]
        protocol = self.protocol
        if delay is not None:
            protocol = replace(protocol, reflex=replace(protocol.reflex, delay_s=delay.repeat_interleave(C)))
        return run_stretch(trials, protocol, plant=self.plant,
                           compile=self.compile if compile is None else compile,
                           checkpoint_every=self.checkpoint_every, record=LOSS_RECORD_FIELDS)

    def _series(self, res) -> torch.Tensor:
        """(B, T) ``T_total - T_i - T_v``; ``T_s`` is this minus ``T_e(θ)``."""
        rec = res.record
        inertial = -self.effective_inertia * rec.qacc  # T_i, resistance sign
        viscous = self.viscous_damping * (-rec.qdot - self.baseline_speed_rad_s)  # T_v relative to v_0
        return res.resistance_torque_nm - inertial - viscous

    def reflex_curves(self, values: torch.Tensor) -> list[tuple[np.ndarray, np.ndarray]]:
        """Simulated ``T_s`` vs angle on the ramp, per trial (parameter set-major), for plotting.

        Runs eagerly even with ``compile=True``: a no-grad rollout would need its own compilation
        (tens of seconds), far more than one eager forward run."""
        with torch.no_grad():
            res = self.simulate(values, compile=False)
            series = self._series(res)
        out = []
        for b in range(series.shape[0]):
            m = res.on_ramp[b]
            a = res.angle_deg[b][m].cpu().numpy()
            out.append((a, series[b][m].cpu().numpy() - self._baseline_fn(a)))
        return out

    def predict(self, values: torch.Tensor) -> torch.Tensor:
        """Simulated ``T_s`` at the reference angles, (S, C, J) (padding beyond each curve's points
        repeats its last angle; see ``weights``); differentiable in ``values``."""
        S, C = values.shape[0], len(self.curves)
        res = self.simulate(values)
        sim = interpolate_on_ramp(res, self.ref_angle.repeat(S, 1), self._series(res))  # (S*C, J)
        return (sim - self.baseline.repeat(S, 1)).reshape(S, C, -1)

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        """Per-set RMSE (S,) in N·m over all used reference points of all curves."""
        err = (self.predict(values) - self.ref_reflex) * self.weights
        return torch.sqrt(err.pow(2).sum(dim=(1, 2)) / self.n_used)


def interpolate_on_ramp(result, angles_deg: torch.Tensor, series: torch.Tensor | None = None) -> torch.Tensor:
    """A (B, T) series (default: the resistance torque) at the given angles (B, J), linear in the
    simulated angle on each trial's constant-velocity part; differentiable in the series and the
    simulated angles."""
    theta = result.angle_deg
    torque = result.resistance_torque_nm if series is None else series
    ramp = result.on_ramp
    t = result.time_s
    with torch.no_grad():
        before = t < result.ramp_start_s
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


def fit_reflex(loss: StretchLoss, config: FitConfig | None = None, initial: dict[str, float] | None = None) -> FitResult:
    """Minimise ``loss`` over its parameters with Adam or L-BFGS, several restarts in one batch.

    The optimiser works on the unconstrained ``raw`` values (see the module docstring). Every loss
    evaluation runs all restarts as one batch (a fixed batch size, so a compiled rollout compiles
    once). *Adam* (``torch.optim.Adam``, elementwise, so the restarts are independent) takes one
    evaluation per iteration. *L-BFGS* is a batched L-BFGS: each restart keeps its own curvature
    history (``history_size`` pairs) and its own step length, found by a backtracking Armijo line
    search whose trial points of all restarts are evaluated together (1 evaluation per iteration
    when the full step is accepted, at most ``max_line_search``); a restart whose line search
    fails restarts its history from steepest descent, and the fit stops when it fails for all.
    The best point of every restart over *all* evaluations is kept.

    Raises:
        FitDivergedError: the loss or a gradient became non-finite, or the simulation failed on
            non-finite values, after the first evaluation (with the last good parameters).
    """
    from tqdm.auto import tqdm

    cfg = config or FitConfig()
    params = loss.parameters
    P, S = len(params), cfg.restarts
    dt, dev = loss.plant.dtype, loss.plant.device
    lower = torch.tensor([p.lower for p in params], dtype=dt, device=dev)
    upper = torch.tensor([p.upper for p in params], dtype=dt, device=dev)
    initial = dict(initial or {})
    unknown = set(initial) - {p.name for p in params}
    if unknown:
        raise ValueError(f"initial values given for unknown parameter(s) {sorted(unknown)}; "
                         f"fitted: {[p.name for p in params]}")
    start = [initial.get(p.name, p.initial) for p in params]
    for p, v in zip(params, start):
        if not (math.isfinite(v) and p.lower <= v <= p.upper):
            raise ValueError(f"initial value of {p.name} = {v} must lie in [{p.lower}, {p.upper}]")
    gen = torch.Generator().manual_seed(cfg.seed)
    raw0 = torch.empty(S, P, dtype=dt)
    raw0[0] = torch.tensor([_to_raw(v, p) for v, p in zip(start, params)], dtype=dt)
    if S > 1:  # uniform in each parameter's restart range
        u = torch.rand(S - 1, P, generator=gen, dtype=dt)
        rlo = torch.tensor([p.restart_bounds[0] for p in params], dtype=dt)
        rhi = torch.tensor([p.restart_bounds[1] for p in params], dtype=dt)
        v = rlo + (rhi - rlo) * u
        raw0[1:] = torch.tensor([[_to_raw(float(x), p) for x, p in zip(row, params)] for row in v], dtype=dt)
    raw0 = raw0.to(dev)

    def values_of(r: torch.Tensor) -> torch.Tensor:
        return _from_raw(r, lower, upper)

    def named(v: torch.Tensor) -> dict[str, float]:
        return {p.name: float(x) for p, x in zip(params, v.detach().cpu())}

    t0 = time.perf_counter()
    state = dict(best=torch.full((S,), math.inf, dtype=dt), best_vals=values_of(raw0).detach().cpu(),
                 evals=0, initial=None, it=0)
    state["last_good"] = named(state["best_vals"][0])

    def evaluate(r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Objective (S,) = RMSE² and its gradient (S, P) w.r.t. raw at ``r``; updates the best points."""
        it = state["it"]
        if not bool(torch.isfinite(r).all()):
            raise FitDivergedError(f"the parameters became non-finite at iteration {it}", state["last_good"])
        x = r.detach().clone().requires_grad_(True)
        try:
            per_set = loss(values_of(x))
        except (ValueError, RuntimeError) as exc:
            if state["evals"] == 0:
                raise
            raise FitDivergedError(f"the simulation failed at iteration {it} ({exc})", state["last_good"]) from exc
        if not bool(torch.isfinite(per_set.detach()).all()):
            raise FitDivergedError(f"loss became non-finite at iteration {it}", state["last_good"])
        # the optimisers minimise the mean squared error (RMSE²): the same minimiser per restart, but
        # smooth where the residual vanishes (the RMSE is a cone there), so L-BFGS converges fast on
        # curves the model can fit exactly
        (grad,) = torch.autograd.grad(per_set.pow(2).sum(), x)
        if not bool(torch.isfinite(grad).all()):
            raise FitDivergedError(f"gradient became non-finite at iteration {it}", state["last_good"])
        rmse = per_set.detach()
        state["evals"] += 1
        if state["initial"] is None:
            state["initial"] = float(rmse[0])
        fc, vals = rmse.cpu(), values_of(r.detach()).cpu()
        improved = fc < state["best"]
        state["best"] = torch.where(improved, fc, state["best"])
        state["best_vals"] = torch.where(improved.unsqueeze(1), vals, state["best_vals"])
        state["last_good"] = named(state["best_vals"][int(torch.argmin(state["best"]))])
        return rmse.pow(2), grad.detach()

    history: list[float] = []
    bar = tqdm(total=cfg.iterations, desc=f"fit ({cfg.optimizer}, {S} restart{'s' * (S > 1)})",
               disable=not cfg.progress, leave=False)

    def record() -> bool:
        """Append the best loss; True when the fit should stop (iterations or tolerance)."""
        cur = float(state["best"].min())
        history.append(cur)
        bar.set_postfix(rmse_nm=f"{cur:.4f}", evals=state["evals"])
        converged = (len(history) > cfg.patience
                     and history[-cfg.patience - 1] - cur <= cfg.tolerance * max(cur, 1e-12))
        return state["it"] >= cfg.iterations or converged

    try:
        raw = raw0.clone()
        f, g = evaluate(raw)  # loss and gradient at the starting points
        if cfg.optimizer == "adam":
            leaf = raw.clone().requires_grad_(True)
            opt = torch.optim.Adam([leaf], lr=cfg.learning_rate)
            while not record():
                leaf.grad = g.clone()
                opt.step()
                state["it"] += 1
                bar.update(1)
                f, g = evaluate(leaf.detach())
        else:
            _lbfgs(evaluate, raw, f, g, cfg, state, record, bar)
    finally:
        bar.close()
    best, best_vals = state["best"], state["best_vals"]
    i_best = int(torch.argmin(best))
    final = best_vals[i_best]
    rp, delay = loss.reflex_params(final.unsqueeze(0).to(dtype=dt, device=dev))
    return FitResult(named(final), float(best[i_best]), float(state["initial"]), state["it"],
                     time.perf_counter() - t0, [float(x) for x in best], loss.n_used, loss.n_excluded, history,
                     reflex_params=rp, delay_s=None if delay is None else float(delay[0]),
                     n_evaluations=state["evals"])


_MAX_RAW_STEP = 2.0  # raw units: sigmoid(±2) = 0.12 / 0.88 of a parameter's range


def _lbfgs(evaluate, x: torch.Tensor, f: torch.Tensor, g: torch.Tensor, cfg: FitConfig, state: dict, record,
           bar, c1: float = 1e-4) -> None:
    """Batched L-BFGS with a per-restart backtracking Armijo line search (see :func:`fit_reflex`).

    ``x`` (S, P) raw values with loss ``f`` (S,) and gradient ``g`` (S, P). Curvature pairs of all
    restarts are stored together; a restart without a valid pair at some slot has zeros there (and
    ``rho = 0``), which leaves its two-loop recursion untouched. A restart whose line search fails
    from steepest descent too, or whose predicted decrease is negligible, is *frozen* (it stays in
    the batch, at its point, so the batch size does not change); the fit stops when all are.
    """
    S = x.shape[0]
    pairs: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []  # (s, y, rho), each (S, P)/(S,)
    gamma = torch.zeros(S, dtype=x.dtype, device=x.device)  # initial inverse-Hessian scale, 0 = none yet
    frozen = torch.zeros(S, dtype=torch.bool, device=x.device)
    while not record():
        # two-loop recursion, per restart
        q = g.clone()
        alphas = []
        for s_k, y_k, rho_k in reversed(pairs):
            a = rho_k * (s_k * q).sum(1)
            q = q - a.unsqueeze(1) * y_k
            alphas.append(a)
        fresh = gamma <= 0  # no curvature yet: a scaled steepest-descent step (as torch's L-BFGS)
        scale = torch.where(fresh, 1.0 / g.abs().sum(1).clamp(min=1.0), gamma)
        r = q * scale.unsqueeze(1)
        for (s_k, y_k, rho_k), a in zip(pairs, reversed(alphas)):
            b = rho_k * (y_k * r).sum(1)
            r = r + (a - b).unsqueeze(1) * s_k
        d = -r
        slope = (g * d).sum(1)
        bad = ~(slope < 0)  # not a descent direction: fall back to steepest descent
        if bool(bad.any()):
            d = torch.where(bad.unsqueeze(1), -g * scale.unsqueeze(1), d)
            slope = (g * d).sum(1)
            fresh = fresh | bad
        # nothing to gain: zero gradient or a predicted decrease at round-off level
        frozen = frozen | ~(-slope > 1e-12 * f.abs().clamp(min=1e-12))
        if bool(frozen.all()):
            break
        # backtracking line search, all restarts' trial points in one batch; the first trial step
        # moves no raw value by more than _MAX_RAW_STEP (a quasi-Newton step can otherwise throw a
        # parameter deep into the sigmoid's flat tails, where its gradient vanishes)
        t = (_MAX_RAW_STEP / d.abs().amax(1).clamp(min=1e-300)).clamp(max=1.0)
        done = frozen.clone()
        x_new, f_new, g_new = x.clone(), f.clone(), g.clone()
        for _ in range(cfg.max_line_search):
            trial = torch.where(done.unsqueeze(1), x_new, x + t.unsqueeze(1) * d)
            f_t, g_t = evaluate(trial)
            ok = ~done & (f_t <= f + c1 * t * slope)
            x_new = torch.where(ok.unsqueeze(1), trial, x_new)
            f_new = torch.where(ok, f_t, f_new)
            g_new = torch.where(ok.unsqueeze(1), g_t, g_new)
            done = done | ok
            if bool(done.all()):
                break
            # quadratic interpolation of the step, kept within [0.1, 0.5] of the last one
            denom = 2 * (f_t - f - t * slope)
            t_q = -slope * t * t / torch.where(denom > 0, denom, torch.ones_like(denom))
            t = torch.where(done, t, torch.minimum(torch.maximum(t_q, 0.1 * t), 0.5 * t))
        moved = done & ~frozen
        failed = ~done
        state["it"] += 1
        bar.update(1)
        # a failed line search: start over from steepest descent; failed from there too: freeze
        frozen = frozen | (failed & fresh)
        s_k = torch.where(moved.unsqueeze(1), x_new - x, torch.zeros_like(x))
        y_k = torch.where(moved.unsqueeze(1), g_new - g, torch.zeros_like(g))
        sy = (s_k * y_k).sum(1)
        valid = moved & (sy > 1e-10 * (s_k.norm(dim=1) * y_k.norm(dim=1)).clamp(min=1e-300))
        rho = torch.where(valid, 1.0 / torch.where(valid, sy, torch.ones_like(sy)), torch.zeros_like(sy))
        pairs.append((torch.where(valid.unsqueeze(1), s_k, 0.0), torch.where(valid.unsqueeze(1), y_k, 0.0), rho))
        pairs = pairs[-cfg.history_size:]
        yy = (y_k * y_k).sum(1)
        gamma = torch.where(valid, sy / torch.where(valid, yy, torch.ones_like(yy)), gamma)
        if bool(failed.any()):
            pairs = [(torch.where(failed.unsqueeze(1), 0.0, a), torch.where(failed.unsqueeze(1), 0.0, b),
                      torch.where(failed, 0.0, c)) for a, b, c in pairs]
            gamma = torch.where(failed, torch.zeros_like(gamma), gamma)
        x, f, g = x_new, f_new, g_new
