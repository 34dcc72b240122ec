"""Fit reflex parameters to measured torque–angle curves by gradient through the stretch rollouts.

Loss (what is fitted)
---------------------
The *reflex torque* ``T_s`` of the simulated stretch at each reference curve's velocity is compared
with the reference torque at the reference angles. ``T_s`` is defined exactly as in
:mod:`torchelbow.analysis` (one definition for analysis, figures and fitting):
``T_s = T_total - T_i - T_v - T_e(θ)`` — resistance torque (positive opposes extension) minus the
measured inertial torque ``I_eff θ̈``, minus the viscous torque ``b_v (θ̇ - v_0)`` and the passive
elastic baseline ``T_e(θ)`` of a reflexes-off stretch at ``baseline_velocity_deg_s`` ``v_0``
(default 10 °/s, the paper's lowest velocity). ``T_e``, ``b_v`` and ``I_eff`` come from reflexes-off
runs with the same protocol, computed once and not differentiated; the per-step series is
linearly interpolated at each reference angle on the constant-velocity part of the stretch and is
differentiable in the reflex parameters. The loss is the RMSE over all points of all curves (N·m).
Reference points outside the stretch's angle range cannot be simulated: they are excluded and
counted (``FitResult.n_points_excluded``, printed by the CLI); fewer than 3 remaining points is an
error.

Parameters
----------
Each fitted parameter sets one or more :class:`~torchelbow.reflex.ReflexParams` fields (the hybrid
model ties length and velocity: one gain ``G`` and one threshold ``λ``), shared across the reflex
muscles or per muscle, or the reflex delay. Values stay in their ranges by reparameterisation
``value = lo + (hi - lo) * sigmoid(raw)`` (gains in [0, ``gain_max``], thresholds in [0, 1], delay in
[0, ``delay_max_s``]); nothing is clamped. Several random restarts run as one batch: the batch is
restarts × curves, and the summed loss has independent gradients per restart.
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

from torchelbow.plant import ElbowPlant
from torchelbow.protocol import StretchProtocol, Trial, run_stretch
from torchelbow.reflex import ReflexParams, spasticity_preset

__all__ = [
    "ReferenceError_",
    "ReferenceCurve",
    "load_reference_csv",
    "FitParameter",
    "default_fit_parameters",
    "FitConfig",
    "FitResult",
    "FitDivergedError",
    "StretchLoss",
    "fit_reflex",
]

_GAIN_FIELDS = ("gain_length", "gain_velocity", "gain_force")
_THRESHOLD_FIELDS = ("threshold_length", "threshold_velocity", "threshold_force")


class ReferenceError_(ValueError):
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
        raise ReferenceError_(f"reference file not found: {path}")
    if not (math.isfinite(velocity_deg_s) and velocity_deg_s > 0):
        raise ReferenceError_(f"reference velocity must be > 0 deg/s, got {velocity_deg_s}")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ReferenceError_(f"{path}: the file is empty (no header, no data)")
    reader = csv.DictReader(lines)
    cols = [c.strip() for c in reader.fieldnames or []]
    if not {"angle_deg", "torque_nm"} <= set(cols):
        raise ReferenceError_(f"{path}: expected header 'angle_deg,torque_nm', found {cols}")
    angles, torques = [], []
    for i, row in enumerate(reader, start=2):
        row = {(k or "").strip(): v for k, v in row.items()}
        try:
            a, t = float(row["angle_deg"]), float(row["torque_nm"])
        except (TypeError, ValueError):
            raise ReferenceError_(f"{path}: data row {i} is not numeric: {row}") from None
        if not (math.isfinite(a) and math.isfinite(t)):
            raise ReferenceError_(f"{path}: data row {i} contains NaN or inf: {row}")
        angles.append(a)
        torques.append(t)
    if len(angles) < 3:
        raise ReferenceError_(f"{path}: a reference curve needs at least 3 points, got {len(angles)}")
    order = np.argsort(angles, kind="stable")
    return ReferenceCurve(float(velocity_deg_s), np.asarray(angles)[order], np.asarray(torques)[order], str(path))


@dataclass(frozen=True)
class FitParameter:
    """One fitted scalar: sets ``fields`` (of ReflexParams, or ``"delay_s"``) for ``muscle`` (index
    into the reflex muscles, ``None`` = all), within ``[lower, upper]``."""

    name: str
    fields: tuple[str, ...]
    lower: float
    upper: float
    initial: float
    muscle: int | None = None

    def __post_init__(self) -> None:
        if not (self.lower < self.upper):
            raise ValueError(f"fit parameter {self.name}: lower {self.lower} must be < upper {self.upper}")
        if not (self.lower <= self.initial <= self.upper):
            raise ValueError(f"fit parameter {self.name}: initial value {self.initial} must lie in "
                             f"[{self.lower}, {self.upper}]")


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
        if per_muscle:
            out += [FitParameter(f"{name}[{m}]", fs, lo, hi, init, i) for i, m in enumerate(muscles)]
        else:
            out.append(FitParameter(name, fs, lo, hi, init))
    if fit_delay:
        out.append(FitParameter("delay_s", ("delay_s",), 0.0, delay_max_s, 0.03))
    return out


@dataclass(frozen=True)
class FitConfig:
    """Optimiser settings. ``restarts`` ≥ 1 (restart 0 starts at the parameters' initial values, the
    others uniformly at random inside the bounds, from ``seed``); stop after ``iterations`` or when
    the best loss improved by less than ``tolerance`` (relative) over ``patience`` iterations."""

    optimizer: Literal["adam", "lbfgs"] = "adam"
    iterations: int = 60
    learning_rate: float = 0.1
    tolerance: float = 1e-4
    patience: int = 10
    restarts: int = 1
    seed: int = 0
    baseline_velocity_deg_s: float = 10.0
    progress: bool = True

    def __post_init__(self) -> None:
        if self.optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {self.optimizer!r}")
        if self.iterations < 0 or self.restarts < 1 or self.patience < 1:
            raise ValueError("iterations must be ≥ 0, restarts ≥ 1, patience ≥ 1")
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

    def to_json(self) -> dict:
        return {"params": self.params, "rmse_nm": self.rmse_nm, "initial_rmse_nm": self.initial_rmse_nm,
                "iterations": self.iterations, "wall_s": self.wall_s, "restart_rmse_nm": self.restart_rmse_nm,
                "n_points_used": self.n_points_used, "n_points_excluded": self.n_points_excluded,
                "history_rmse_nm": self.history}


class FitDivergedError(RuntimeError):
    """The loss or a gradient became NaN/inf; carries the last finite parameters."""

    def __init__(self, message: str, last_good_params: dict[str, float]):
        super().__init__(f"{message}; last good parameters: {last_good_params}")
        self.last_good_params = last_good_params


class StretchLoss:
    """Differentiable RMSE of simulated vs reference reflex torque for a batch of parameter sets.

    ``__call__(values)`` with ``values`` (S, P) (S parameter sets, columns = ``parameters``) returns
    the per-set RMSE (S,) in N·m. Builds S × len(curves) trials and runs them as one batch.
    ``compile``/``checkpoint_every`` are passed to the rollout (compile pays off after a few
    iterations; checkpointing trades recomputation for memory in long or large fits).
    """

    def __init__(self, curves: Sequence[ReferenceCurve], parameters: Sequence[FitParameter], base: ReflexParams,
                 protocol: StretchProtocol | None = None, *, baseline_velocity_deg_s: float = 10.0,
                 plant: ElbowPlant | None = None, dtype: torch.dtype = torch.float64, device=None,
                 compile: bool = False, checkpoint_every: int | None = None):
        self.compile = compile
        self.checkpoint_every = checkpoint_every
        if not curves:
            raise ReferenceError_("at least one reference curve is needed")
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
            raise ReferenceError_(f"only {self.n_used} reference point(s) lie inside the stretch range "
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
        base_te = self._passive_terms(baseline_velocity_deg_s, ang)
        self.ref_angle = torch.as_tensor(ang, dtype=dt, device=dev)
        self.ref_reflex = torch.as_tensor(tor, dtype=dt, device=dev)
        self.weights = torch.as_tensor(wts, dtype=dt, device=dev)
        self.baseline = torch.as_tensor(base_te, dtype=dt, device=dev)  # T_e at the reference angles

    def _passive_terms(self, velocity: float, angles: np.ndarray) -> np.ndarray:
        """``T_e`` at the reference angles; sets ``b_v``, ``I_eff`` and ``v_0`` (as the analysis does)."""
        from torchelbow.analysis import analyze

        self.protocol.check_velocity(velocity)
        velocities = sorted({float(velocity), *(c.velocity_deg_s for c in self.curves)})
        with torch.no_grad():
            off = run_stretch([Trial(spasticity_preset("none"), v) for v in velocities], self.protocol,
                              plant=self.plant)
        passive = analyze(off, plant=self.plant)
        b_v = passive.settings["viscous_damping_nm_s_per_rad"]
        self.viscous_damping = float(b_v) if math.isfinite(b_v) else 0.0
        self.effective_inertia = float(passive.settings["effective_inertia_kg_m2"])
        self.baseline_speed_rad_s = math.radians(float(velocity))
        self._baseline_fn = passive.baseline
        return passive.baseline(angles)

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

    def simulate(self, values: torch.Tensor):
        """Run the S × C trials; returns the StretchResult (trial index = s * C + c)."""
        S, C = values.shape[0], len(self.curves)
        params, delay = self.reflex_params(values)
        rows = {f: getattr(params, f).repeat_interleave(C, dim=0) for f in _GAIN_FIELDS + _THRESHOLD_FIELDS}
        trials = [Trial(ReflexParams(**{f: v[b] for f, v in rows.items()}, model=self.base.model),
                        self.curves[b % C].velocity_deg_s) for b in range(S * C)]
        protocol = self.protocol
        if delay is not None:
            protocol = replace(protocol, reflex=replace(protocol.reflex, delay_s=delay.repeat_interleave(C)))
        return run_stretch(trials, protocol, plant=self.plant, compile=self.compile,
                           checkpoint_every=self.checkpoint_every)

    def _series(self, res) -> torch.Tensor:
        """(B, T) ``T_total - T_i - T_v``; ``T_s`` is this minus ``T_e(θ)``."""
        rec = res.record
        inertial = -self.effective_inertia * rec.qacc  # T_i, resistance sign
        viscous = self.viscous_damping * (-rec.qdot - self.baseline_speed_rad_s)  # T_v relative to v_0
        return res.resistance_torque_nm - inertial - viscous

    def reflex_curves(self, values: torch.Tensor) -> list[tuple[np.ndarray, np.ndarray]]:
        """Simulated ``T_s`` vs angle on the ramp, per trial (parameter set-major), for plotting."""
        from torchelbow.analysis import PassiveBaseline  # noqa: F401  (same definition as the analysis)

        with torch.no_grad():
            res = self.simulate(values)
            series = self._series(res)
        out = []
        for b in range(series.shape[0]):
            m = res.on_ramp[b]
            a = res.angle_deg[b][m].cpu().numpy()
            out.append((a, series[b][m].cpu().numpy() - self._baseline_fn(a)))
        return out

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        S, C = values.shape[0], len(self.curves)
        res = self.simulate(values)
        sim = interpolate_on_ramp(res, self.ref_angle.repeat(S, 1), self._series(res))  # (S*C, J) at ref angles
        err = (sim - self.baseline.repeat(S, 1) - self.ref_reflex.repeat(S, 1)) * self.weights.repeat(S, 1)
        sq = err.pow(2).reshape(S, C, -1).sum(dim=(1, 2))
        return torch.sqrt(sq / self.n_used)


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

    Raises:
        FitDivergedError: the loss or a gradient became non-finite (with the last good parameters).
    """
    from tqdm.auto import tqdm

    cfg = config or FitConfig()
    params = loss.parameters
    P, S = len(params), cfg.restarts
    dt, dev = loss.plant.dtype, loss.plant.device
    lower = torch.tensor([p.lower for p in params], dtype=dt, device=dev)
    upper = torch.tensor([p.upper for p in params], dtype=dt, device=dev)
    start = [(initial or {}).get(p.name, p.initial) for p in params]
    for p, v in zip(params, start):
        if not (p.lower <= v <= p.upper):
            raise ValueError(f"initial value of {p.name} = {v} must lie in [{p.lower}, {p.upper}]")
    gen = torch.Generator().manual_seed(cfg.seed)
    raw0 = torch.empty(S, P, dtype=dt)
    raw0[0] = torch.tensor([_to_raw(v, p) for v, p in zip(start, params)], dtype=dt)
    if S > 1:
        frac = torch.rand(S - 1, P, generator=gen, dtype=dt) * (1 - 2e-3) + 1e-3
        raw0[1:] = torch.log(frac / (1 - frac))
    raw = raw0.to(dev).requires_grad_(True)

    def values_of(r: torch.Tensor) -> torch.Tensor:
        return _from_raw(r, lower, upper)

    def named(v: torch.Tensor) -> dict[str, float]:
        return {p.name: float(x) for p, x in zip(params, v.detach().cpu())}

    t0 = time.perf_counter()
    history: list[float] = []
    best = torch.full((S,), math.inf, dtype=dt)
    best_vals = values_of(raw.detach()).cpu()
    last_good = named(best_vals[0])
    initial_rmse = None
    opt = (torch.optim.Adam([raw], lr=cfg.learning_rate) if cfg.optimizer == "adam"
           else torch.optim.LBFGS([raw], lr=1.0, max_iter=1, line_search_fn="strong_wolfe"))
    bar = tqdm(total=cfg.iterations, desc=f"fit ({cfg.optimizer}, {S} restart{'s' * (S > 1)})",
               disable=not cfg.progress, leave=False)
    it = 0

    def evaluate() -> torch.Tensor:
        per_set = loss(values_of(raw))
        if not bool(torch.isfinite(per_set).all()):
            raise FitDivergedError(f"loss became non-finite at iteration {it}", last_good)
        return per_set

    def closure():
        opt.zero_grad()
        per_set = evaluate()
        total = per_set.sum()
        total.backward()
        if not bool(torch.isfinite(raw.grad).all()):
            raise FitDivergedError(f"gradient became non-finite at iteration {it}", last_good)
        closure.per_set = per_set.detach().cpu()
        closure.values = values_of(raw.detach()).cpu()
        return total

    try:
        closure()  # loss and gradient at the starting point
        while True:
            per_set, vals = closure.per_set, closure.values
            improved = per_set < best
            best = torch.where(improved, per_set, best)
            best_vals = torch.where(improved.unsqueeze(1), vals, best_vals)
            last_good = named(best_vals[int(torch.argmin(best))])
            if initial_rmse is None:
                initial_rmse = float(per_set[0])
            cur = float(best.min())
            history.append(cur)
            bar.set_postfix(rmse_nm=f"{cur:.4f}")
            converged = (len(history) > cfg.patience
                         and history[-cfg.patience - 1] - cur <= cfg.tolerance * max(cur, 1e-12))
            if it >= cfg.iterations or converged:
                break
            if cfg.optimizer == "adam":
                opt.step()
                closure()
            else:
                opt.step(closure)  # L-BFGS evaluates the closure itself (line search)
            it += 1
            bar.update(1)
    finally:
        bar.close()
    i_best = int(torch.argmin(best))
    final = best_vals[i_best]
    rp, delay = loss.reflex_params(final.unsqueeze(0).to(dt))
    return FitResult(named(final), float(best[i_best]), float(initial_rmse), it, time.perf_counter() - t0,
                     [float(x) for x in best], loss.n_used, loss.n_excluded, history,
                     reflex_params=rp, delay_s=None if delay is None else float(delay[0]))
