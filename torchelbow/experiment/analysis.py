"""Analysis of stretch experiments (docs/physics.md §5, the paper's §II-C), in numpy.

The analysis is not differentiated: it works on detached float64 CPU copies of a
:class:`~torchelbow.experiment.protocol.StretchResult`. Differentiable losses belong to the fitting code.

Analysis
--------
Conventions: angles are clinical elbow angles ``theta`` (``StretchResult.angle_deg``, 180° = full
extension, a stretch increases ``theta``); torques are the robot's *resistance* torque
``T_total = StretchResult.resistance_torque_nm``, positive when it opposes the extension. The
*ramp* of a trial is the constant-velocity part of its reference (``StretchResult.on_ramp``; for a
recorded trajectory the whole recording). Velocities are in °/s (rad/s inside ``T_v``).

The paper decomposes ``T_total = T_p + T_s`` with ``T_p = T_e + T_v + T_i`` (elastic, viscous,
inertial) and takes ``T_i = 0`` on the constant-velocity part. The simulated robot does not reach
the ramp velocity instantly: at 90 °/s the first ≈50 ms of the ramp carry an inertial torque of
≈10 N·m (and the joint velocity overshoots), which would otherwise be read as a reflex by every
model. So, by default, :func:`analyze` removes the *measured* inertial and viscous torques:

* **Inertial torque** ``T_i(t) = I_eff * d²theta/dt²`` (N·m), from the recorded joint
  acceleration; ``I_eff`` is the joint inertia in the simulated torque balance
  (``joint_torque = I_eff*qacc + b*qdot``, with MuJoCo's implicit damping ``I_eff = I + h*b``).
* **Passive elastic baseline** ``T_e(theta)``: ``T_total - T_i`` on the ramp of the reflexes-off
  trial (all reflex gains zero) at the lowest velocity ``v_0`` of the sweep, as a function of the
  measured angle (samples sorted by angle, evaluated with ``np.interp``, held constant outside the
  baseline's angle range). It contains the viscous torque at ``v_0``. If the sweep lacks that
  trial, :func:`analyze` runs it with the same protocol, backend, dtype and device.
* **Viscous estimate** ``T_v(v)`` (reported per velocity, ``viscous.csv``): for the reflexes-off
  trial at velocity ``v``, the median over its ramp of ``T_total - T_i - T_e(theta)`` (0 at
  ``v_0`` by construction, i.e. relative to the baseline's velocity). The viscous damping
  ``b_v`` (N·m·s/rad) is the least-squares slope of ``T_v`` against ``v - v_0`` (rad/s) through
  the origin; the instantaneous viscous torque is ``b_v * (dtheta/dt - v_0)``. With
  ``subtract_viscous`` the baseline is also freed of its own velocity fluctuations.
* **Reflex torque** ``T_s = T_total - T_e(theta) - b_v*(dtheta/dt - v_0) - T_i`` on each trial's
  ramp. ``analyze(..., subtract_inertial=False, subtract_viscous=False)`` gives the plain
  ``T_s = T_total - T_e(theta)`` of docs/physics.md §5 (``T_e`` then taken from ``T_total`` as is).
* **Per-trial metrics**, on the ramp only (:func:`reflex_metrics`):

  - ``peak_reflex_torque_nm``: ``max T_s``; ``angle_at_peak_deg`` / ``time_at_peak_s``: where it
    occurs (first maximum in time).
  - A trial *has a reflex* when the peak is ≥ ``min_reflex_torque_nm`` (default 0.1 N·m);
    otherwise onset, stiffness and the angle at the peak are NaN and the shape is ``"none"``.
  - ``onset_angle_deg`` — the reflex onset or "catch" angle: the measured angle at the first ramp
    sample (in time) where ``T_s`` reaches ``onset_fraction`` (default 0.1) × the peak. It is
    never after the peak (in time).
  - ``reflex_stiffness_nm_per_deg``: least-squares slope of ``T_s`` against angle over the samples
    from the onset to the peak (inclusive); NaN with fewer than 3 samples or no angle spread.
  - ``shape_after_peak``: ``"none"`` (no reflex), ``"rising"`` (peak within the last
    ``rising_window_deg`` = 2° of the ramp, i.e. at an angle ≥ the final ramp angle − 2°),
    ``"plateau"`` (``T_s`` at the end of the ramp ≥ ``plateau_fraction`` = 90 % of the peak), else
    ``"decline"``. ``end_reflex_torque_nm`` is ``T_s`` at the end of the ramp.
  - ``saturated``: the robot hit its torque limit in the trial (``StretchResult.saturated``);
    ``left_joint_range``: ``q`` left the joint range (the torch plant is then not MuJoCo-exact).

* **Velocity dependence** (:func:`velocity_dependence`): for every parameter set (model, gains,
  thresholds), the least-squares slope (per °/s), intercept and Pearson ``r`` of each numeric
  metric against the stretch velocity, over the velocities where the metric is finite (NaN with
  < 2 points; ``r`` NaN when either variable is constant). Shapes and saturation are listed per
  velocity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from torchelbow.control.reflex import ReflexParams, spasticity_preset

__all__ = [
    "METRICS",
    "PassiveBaseline",
    "TrialMetrics",
    "ViscousEstimate",
    "StretchAnalysis",
    "analyze",
    "run_reflex_off",
    "effective_inertia",
    "reflex_metrics",
    "velocity_dependence",
    "linear_fit",
    "is_reflex_off",
    "param_values",
    "param_key",
    "load_mcpherson_reference",
    "reference_rmse",
]

# numeric per-trial metrics whose velocity dependence is reported
METRICS: tuple[str, ...] = ("peak_reflex_torque_nm", "angle_at_peak_deg", "onset_angle_deg",
                            "reflex_stiffness_nm_per_deg", "end_reflex_torque_nm")
SHAPES = ("none", "rising", "plateau", "decline")


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy() if x.is_floating_point() else x.detach().cpu().numpy()


# ---------------------------------------------------------------------------------------------- params
def param_values(params: ReflexParams) -> dict[str, float | tuple[float, ...]]:
    """Gains and thresholds of a parameter set as floats (or tuples when they differ per muscle)."""
    out: dict[str, float | tuple[float, ...]] = {}
    for name in ReflexParams.GAINS + ReflexParams.THRESHOLDS:
        v = getattr(params, name)
        v = v.detach().cpu().double() if isinstance(v, torch.Tensor) else torch.as_tensor(v, dtype=torch.float64)
        v = v.reshape(-1)
        vals = tuple(float(x) for x in v)
        out[name] = vals[0] if len(set(vals)) == 1 else vals
    return out


def param_key(params: ReflexParams) -> tuple:
    """A hashable identity of a parameter set: ``(model, gains..., thresholds...)``."""
    return (params.model, *param_values(params).values())


def is_reflex_off(params: ReflexParams) -> bool:
    """True when every reflex gain is zero (the equation reflex then sends no excitation).

    With a custom reflex ``law`` the trial parameters are only labels: pass ``baseline=`` to
    :func:`analyze` explicitly in that case."""
    return all(float(torch.as_tensor(getattr(params, g)).detach().abs().max()) == 0.0 for g in ReflexParams.GAINS)


# ---------------------------------------------------------------------------------------------- baseline
@dataclass(frozen=True)
class PassiveBaseline:
    """``T_e(theta)``: resistance torque of a reflexes-off trial on its ramp, sorted by angle.

    ``trial`` is the baseline's index in the analysed result, or ``None`` when it came from an
    extra run (:func:`run_reflex_off`)."""

    angle_deg: np.ndarray
    torque_nm: np.ndarray
    velocity_deg_s: float
    trial: int | None = None

    @classmethod
    def from_samples(cls, angle_deg, torque_nm, velocity_deg_s: float, trial: int | None = None) -> PassiveBaseline:
        a, t = np.asarray(angle_deg, dtype=np.float64).ravel(), np.asarray(torque_nm, dtype=np.float64).ravel()
        if a.shape != t.shape or a.size < 2:
            raise ValueError("a passive baseline needs ≥ 2 (angle, torque) samples of equal length, "
                             f"got {a.size}, {t.size}")
        if not (np.isfinite(a).all() and np.isfinite(t).all()):
            raise ValueError("the passive baseline contains NaN or inf")
        order = np.argsort(a, kind="stable")
        return cls(a[order], t[order], float(velocity_deg_s), trial)

    def __call__(self, angle_deg) -> np.ndarray:
        """``T_e`` at ``angle_deg`` (N·m, positive opposes extension); constant outside the range."""
        return np.interp(np.asarray(angle_deg, dtype=np.float64), self.angle_deg, self.torque_nm)


def _check_ramp_protocol(result) -> None:
    """Raise if ``result`` did not come from the protocol's ramp-and-hold (then a trajectory is needed)."""
    p = result.protocol
    v = np.array([t.velocity_deg_s for t in result.trials], dtype=np.float64)
    expected = p.hold_before_s + abs(p.end_deg - p.start_deg) / v
    if not (abs(result.ramp_start_s - p.hold_before_s) < 1e-9 and np.allclose(_np(result.ramp_end_s), expected)):
        raise ValueError("the result has no reflexes-off trial at its lowest velocity and did not come from the "
                         "protocol's ramp-and-hold: pass trajectory= (the one it was run with) or baseline=")


# ---------------------------------------------------------------------------------------------- metrics
def reflex_metrics(angle_deg, reflex_torque_nm, time_s=None, *, onset_fraction: float = 0.1,
                   min_reflex_torque_nm: float = 0.1, rising_window_deg: float = 2.0,
                   plateau_fraction: float = 0.9) -> dict[str, float | str]:
    """Metrics of one trial's reflex torque ``T_s`` on its ramp (samples in time order).

    See the module docstring for the definitions. Returns a dict with ``peak_reflex_torque_nm``,
    ``angle_at_peak_deg``, ``time_at_peak_s``, ``onset_angle_deg``, ``onset_time_s``,
    ``reflex_stiffness_nm_per_deg``, ``end_reflex_torque_nm``, ``shape_after_peak``, ``n_ramp_samples``.
    """
    if not 0 < onset_fraction <= 1:
        raise ValueError(f"onset_fraction must lie in (0, 1], got {onset_fraction}")
    if not min_reflex_torque_nm >= 0:
        raise ValueError(f"min_reflex_torque_nm must be ≥ 0 N·m, got {min_reflex_torque_nm}")
    a = np.asarray(angle_deg, dtype=np.float64).ravel()
    ts = np.asarray(reflex_torque_nm, dtype=np.float64).ravel()
    t = np.full_like(a, np.nan) if time_s is None else np.asarray(time_s, dtype=np.float64).ravel()
    if not (a.shape == ts.shape == t.shape):
        raise ValueError(f"angle, torque and time must have equal lengths, got {a.size}, {ts.size}, {t.size}")
    nan = float("nan")
    out: dict[str, float | str] = dict(peak_reflex_torque_nm=nan, angle_at_peak_deg=nan, time_at_peak_s=nan,
                                       onset_angle_deg=nan, onset_time_s=nan, reflex_stiffness_nm_per_deg=nan,
                                       end_reflex_torque_nm=nan, shape_after_peak="none", n_ramp_samples=int(a.size))
    finite = np.isfinite(a) & np.isfinite(ts)
    if not finite.any():
        return out
    a, ts, t = a[finite], ts[finite], t[finite]
    k = int(np.argmax(ts))
    peak = float(ts[k])
    out["peak_reflex_torque_nm"] = peak
    out["end_reflex_torque_nm"] = float(ts[-1])
    if not peak >= min_reflex_torque_nm:
        return out
    out["angle_at_peak_deg"], out["time_at_peak_s"] = float(a[k]), float(t[k])
    i = int(np.argmax(ts >= onset_fraction * peak))  # first sample reaching the fraction; i ≤ k
    out["onset_angle_deg"], out["onset_time_s"] = float(a[i]), float(t[i])
    slope, _, _ = linear_fit(a[i:k + 1], ts[i:k + 1], min_points=3)
    out["reflex_stiffness_nm_per_deg"] = slope
    if a[k] >= a[-1] - rising_window_deg:
        out["shape_after_peak"] = "rising"
    elif ts[-1] >= plateau_fraction * peak:
        out["shape_after_peak"] = "plateau"
    else:
        out["shape_after_peak"] = "decline"
    return out


def linear_fit(x, y, min_points: int = 2) -> tuple[float, float, float]:
    """Least-squares ``y ≈ slope*x + intercept`` over the finite pairs: ``(slope, intercept, r)``.

    NaN slope/intercept with fewer than ``min_points`` finite pairs or no spread in ``x``; ``r``
    (Pearson) NaN when ``x`` or ``y`` is constant."""
    x, y = np.asarray(x, dtype=np.float64).ravel(), np.asarray(y, dtype=np.float64).ravel()
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    nan = float("nan")
    if x.size < max(min_points, 2):
        return nan, nan, nan
    dx, dy = x - x.mean(), y - y.mean()
    sxx, syy, sxy = float(dx @ dx), float(dy @ dy), float(dx @ dy)
    if sxx <= 0.0:
        return nan, nan, nan
    slope = sxy / sxx
    r = sxy / math.sqrt(sxx * syy) if syy > 0.0 else nan
    return slope, float(y.mean() - slope * x.mean()), r


@dataclass(frozen=True)
class TrialMetrics:
    """Per-trial results (one row of ``summary.csv``). Torques in N·m (positive opposes extension),
    angles in clinical degrees, velocity in °/s."""

    trial: int
    label: str
    model: str
    gain_length: float | tuple[float, ...]
    gain_velocity: float | tuple[float, ...]
    gain_force: float | tuple[float, ...]
    threshold_length: float | tuple[float, ...]
    threshold_velocity: float | tuple[float, ...]
    threshold_force: float | tuple[float, ...]
    velocity_deg_s: float
    reflex_off: bool
    peak_reflex_torque_nm: float
    angle_at_peak_deg: float
    time_at_peak_s: float
    onset_angle_deg: float
    onset_time_s: float
    reflex_stiffness_nm_per_deg: float
    end_reflex_torque_nm: float
    shape_after_peak: str
    saturated: bool
    left_joint_range: bool
    peak_resistance_torque_nm: float
    max_abs_exo_torque_nm: float
    viscous_torque_nm: float
    n_ramp_samples: int

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class ViscousEstimate:
    """``T_v`` at one velocity: median of ``T_total - T_i - T_e`` over a reflexes-off trial's ramp
    (N·m), and ``T_v / (v - v_0)`` (N·m·s/rad, NaN at the baseline velocity ``v_0``). ``trial``: its
    index in the analysed result, ``None`` if run by the analysis."""

    velocity_deg_s: float
    viscous_torque_nm: float
    viscous_damping_nm_s_per_rad: float
    trial: int | None


@dataclass
class StretchAnalysis:
    """Everything :func:`analyze` computed for a :class:`~torchelbow.experiment.protocol.StretchResult`.

    ``ramp_time_s``, ``ramp_angle_deg``, ``ramp_total_torque_nm``, ``ramp_reflex_torque_nm``: per
    trial, the ramp samples in time order. ``metrics``: one :class:`TrialMetrics` per trial.
    ``viscous``: ``T_v`` per velocity with a reflexes-off trial. ``settings``: the metric settings,
    the baseline velocity, the fitted viscous damping and which corrections were applied.
    """

    result: object
    baseline: PassiveBaseline
    ramp_time_s: list[np.ndarray]
    ramp_angle_deg: list[np.ndarray]
    ramp_total_torque_nm: list[np.ndarray]
    ramp_reflex_torque_nm: list[np.ndarray]
    metrics: list[TrialMetrics]
    viscous: list[ViscousEstimate]
    velocity_dependence: list[dict[str, object]]
    settings: dict[str, object] = field(default_factory=dict)
    inertial_scale: float = 0.0  # I_eff when T_i is subtracted, else 0
    viscous_scale: float = 0.0  # fitted damping when T_v is subtracted, else 0

    @property
    def trials(self):
        return self.result.trials

    def reflex_torque_series(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """``(time_s, T_s)`` over every valid step of trial ``b``: the ramp's formula
        ``T_total - T_e(theta) [- T_v] [- T_i]`` applied to each step (meaningful on the ramp)."""
        r = self.result
        n = int(r.n_steps[b])
        angle = _np(r.angle_deg[b])[:n]
        w = -_np(r.record.qdot[b])[:n]
        ti = -self.inertial_scale * _np(r.record.qacc[b])[:n]
        tv = self.viscous_scale * (w - math.radians(self.baseline.velocity_deg_s))
        return _np(r.time_s[b])[:n], _np(r.resistance_torque_nm[b])[:n] - self.baseline(angle) - tv - ti

    def find(self, model: str | None = None, velocity_deg_s: float | None = None, gain: float | None = None,
             threshold: float | None = None) -> list[int]:
        """Indices of trials matching a model name, velocity, the model's gain G and threshold λ
        (G/λ: the first non-zero gain and its threshold, as in the paper's presets)."""
        out = []
        for m in self.metrics:
            if model is not None and m.model != model:
                continue
            if velocity_deg_s is not None and not math.isclose(m.velocity_deg_s, velocity_deg_s, abs_tol=1e-9):
                continue
            g, lam = preset_gain_threshold(m)
            if gain is not None and not (np.isscalar(g) and math.isclose(g, gain, abs_tol=1e-9)):
                continue
            if threshold is not None and not (np.isscalar(lam) and math.isclose(lam, threshold, abs_tol=1e-9)):
                continue
            out.append(m.trial)
        return out


def preset_gain_threshold(m) -> tuple[float | tuple, float | tuple]:
    """(G, λ) of a metrics row or parameter dict: the first non-zero gain and its threshold
    (0, 0 for reflexes off)."""
    get = (lambda k: getattr(m, k)) if not isinstance(m, dict) else m.__getitem__
    for g, lam in zip(ReflexParams.GAINS, ReflexParams.THRESHOLDS):
        if np.any(np.asarray(get(g)) != 0):
            return get(g), get(lam)
    return 0.0, 0.0


# ---------------------------------------------------------------------------------------------- analyze
def effective_inertia(plant) -> tuple[float, float]:
    """``(I_eff, b)``: the joint's effective inertia (kg·m²) and damping (N·m·s/rad) in the torque
    balance of the simulated Euler step, ``joint_torque = I_eff*qacc + b*qdot`` (E4; with MuJoCo's
    implicit damping ``I_eff = I + h*b``)."""
    I, b, h = float(plant.inertia), float(plant.damping), float(plant.timestep)
    return (I + h * b if getattr(plant, "eulerdamp", True) else I), b


def _trial_arrays(result, b: int, inertia: float) -> dict[str, np.ndarray]:
    """Ramp samples of trial ``b``: time, angle, T_total, angular velocity (rad/s, + = extension),
    inertial torque ``T_i = I_eff * d²theta/dt²`` (N·m, + opposes extension)."""
    m = _np(result.on_ramp[b]).astype(bool)
    rec = result.record
    return dict(t=_np(result.time_s[b])[m], a=_np(result.angle_deg[b])[m], T=_np(result.resistance_torque_nm[b])[m],
                w=-_np(rec.qdot[b])[m], Ti=-inertia * _np(rec.qacc[b])[m])


def run_reflex_off(result, velocities_deg_s: Sequence[float], *, trajectory=None, plant=None):
    """Run reflexes-off trials at ``velocities_deg_s`` (one batch) with ``result``'s protocol,
    backend, dtype and device, and ``trajectory`` when the result came from one."""
    from torchelbow.experiment.protocol import Trial, run_stretch

    trials = [Trial(spasticity_preset("none"), float(v), "reflex-off") for v in velocities_deg_s]
    rec = result.record
    if plant is not None and (plant.dtype != rec.q.dtype or plant.device != rec.q.device):
        plant = None
    return run_stretch(trials, result.protocol, backend=result.backend, plant=plant, trajectory=trajectory,
                       dtype=rec.q.dtype, device=rec.q.device)


def analyze(result, *, baseline: PassiveBaseline | None = None, subtract_inertial: bool = True,
            subtract_viscous: bool = True, onset_fraction: float = 0.1, min_reflex_torque_nm: float = 0.1,
            rising_window_deg: float = 2.0, plateau_fraction: float = 0.9, trajectory=None,
            plant=None) -> StretchAnalysis:
    """Analyse a batch of stretches (see the module docstring for every definition).

    Args:
        result: a :class:`~torchelbow.experiment.protocol.StretchResult`.
        baseline: the passive elastic baseline ``T_e`` (used as given); by default the reflexes-off
            trial at the sweep's lowest velocity.
        subtract_inertial: remove the measured inertial torque ``T_i`` from ``T_s`` (and ``T_e``).
        subtract_viscous: remove the fitted viscous torque ``T_v`` from ``T_s`` (and ``T_e``).
            Both ``False`` gives the plain ``T_s = T_total - T_e`` of docs/physics.md §5.
        onset_fraction, min_reflex_torque_nm, rising_window_deg, plateau_fraction: metric settings.
        trajectory: the trajectory the result was run with, if not the protocol's ramp (only
            needed when reflexes-off trials have to be run).
        plant: the plant the result was run with (for the inertia, and reused for extra runs);
            default: the project's model.

    Reflexes-off trials the analysis needs but the sweep lacks (at the lowest velocity for
    ``T_e``; at every velocity with ``subtract_viscous``) are run in one extra batch.
    """
    from torchelbow.sim.plant import ElbowPlant

    trials = result.trials
    B = len(trials)
    if plant is None:
        plant = ElbowPlant(gravity=result.protocol.gravity, dtype=result.record.q.dtype, device=result.record.q.device)
    inertia, damping = effective_inertia(plant)
    _check_balance(result, inertia, damping)
    ti_scale = inertia if subtract_inertial else 0.0
    velocities = np.array([t.velocity_deg_s for t in trials], dtype=np.float64)
    off = [is_reflex_off(t.params) for t in trials]
    v_base = float(velocities.min()) if baseline is None else baseline.velocity_deg_s

    data = [_trial_arrays(result, b, ti_scale) for b in range(B)]
    off_data: dict[float, tuple[dict[str, np.ndarray], int | None]] = {}
    for b in range(B):
        if off[b] and float(velocities[b]) not in off_data and data[b]["t"].size >= 2:
            off_data[float(velocities[b])] = (data[b], b)
    need = set(np.unique(velocities).tolist()) if subtract_viscous else set()
    if baseline is None:
        need.add(v_base)
    missing = sorted(v for v in need if not any(math.isclose(v, u, abs_tol=1e-9) for u in off_data))
    extra_runs = 0
    if missing:
        if trajectory is None:
            _check_ramp_protocol(result)
        extra = run_reflex_off(result, missing, trajectory=trajectory, plant=plant)
        extra_runs = len(missing)
        for k, v in enumerate(missing):
            off_data[float(v)] = (_trial_arrays(extra, k, ti_scale), None)

    # T_e, first without the viscous correction
    if baseline is None:
        d0, b0 = off_data[min(off_data, key=lambda u: abs(u - v_base))]
        te0 = PassiveBaseline.from_samples(d0["a"], d0["T"] - d0["Ti"], v_base, b0)
    else:
        te0, d0 = baseline, None
    # viscous estimate per velocity (median over the ramp) and the damping fitted through (v_base, 0)
    viscous: list[ViscousEstimate] = []
    for v in sorted(off_data):
        d, b = off_data[v]
        tv = float(np.median(d["T"] - d["Ti"] - te0(d["a"])))
        dv = math.radians(v - v_base)
        viscous.append(ViscousEstimate(v, tv, tv / dv if abs(dv) > 1e-12 else float("nan"), b))
    pts = [(math.radians(e.velocity_deg_s - v_base), e.viscous_torque_nm) for e in viscous
           if abs(e.velocity_deg_s - v_base) > 1e-9]
    b_v = (sum(x * y for x, y in pts) / sum(x * x for x, _ in pts)) if pts else float("nan")
    w_base = math.radians(v_base)
    use_tv = subtract_viscous and math.isfinite(b_v)
    if use_tv and d0 is not None:  # remove the baseline's own velocity fluctuations (ramp-start transient)
        te = PassiveBaseline.from_samples(d0["a"], d0["T"] - d0["Ti"] - b_v * (d0["w"] - w_base), v_base, te0.trial)
    else:
        te = te0
    tv_scale = b_v if use_tv else 0.0

    reflexes = [d["T"] - d["Ti"] - te(d["a"]) - tv_scale * (d["w"] - w_base) for d in data]
    tv_at = {e.velocity_deg_s: e.viscous_torque_nm for e in viscous}
    sat = _np(result.saturated).astype(bool)
    left = _np(result.record.left_joint_range).astype(bool)
    motor = _np(result.record.motor_torque)
    n_steps = _np(result.n_steps).astype(int)
    metrics = []
    for b, trial in enumerate(trials):
        d = data[b]
        m = reflex_metrics(d["a"], reflexes[b], d["t"], onset_fraction=onset_fraction,
                           min_reflex_torque_nm=min_reflex_torque_nm, rising_window_deg=rising_window_deg,
                           plateau_fraction=plateau_fraction)
        metrics.append(TrialMetrics(
            trial=b, label=trial.label, model=trial.params.model, **param_values(trial.params),
            velocity_deg_s=float(velocities[b]), reflex_off=off[b], **m, saturated=bool(sat[b]),
            left_joint_range=bool(left[b]),
            peak_resistance_torque_nm=float(d["T"].max()) if d["T"].size else float("nan"),
            max_abs_exo_torque_nm=float(np.abs(motor[b, :n_steps[b]]).max()),
            viscous_torque_nm=float(tv_at.get(float(velocities[b]), float("nan")))))
    settings = dict(onset_fraction=onset_fraction, min_reflex_torque_nm=min_reflex_torque_nm,
                    rising_window_deg=rising_window_deg, plateau_fraction=plateau_fraction,
                    baseline_velocity_deg_s=v_base, subtract_inertial=subtract_inertial,
                    subtract_viscous=use_tv, viscous_damping_nm_s_per_rad=b_v, effective_inertia_kg_m2=inertia,
                    extra_reflex_off_runs=extra_runs)
    return StretchAnalysis(result, te, [d["t"] for d in data], [d["a"] for d in data], [d["T"] for d in data],
                           reflexes, metrics, viscous, velocity_dependence(metrics), settings,
                           inertial_scale=ti_scale, viscous_scale=tv_scale)


def _check_balance(result, inertia: float, damping: float) -> None:
    """The record must satisfy ``joint_torque = I_eff*qacc + b*qdot`` (else: wrong plant given)."""
    rec = result.record
    lhs = _np(rec.joint_torque)
    rhs = inertia * _np(rec.qacc) + damping * _np(rec.qdot)
    scale = max(1.0, float(np.abs(lhs).max()))
    eps = 1e-6 if rec.q.dtype == torch.float64 else 1e-2
    err = float(np.abs(lhs - rhs)[_np(result.valid).astype(bool)].max())
    if not err <= eps * scale:
        raise ValueError(f"the record does not match the plant's torque balance (error {err:.3g} N·m): pass the "
                         "plant the result was run with as plant=")


def velocity_dependence(metrics: Sequence[TrialMetrics]) -> list[dict[str, object]]:
    """Per parameter set (in first-appearance order): slope (per °/s), intercept and Pearson ``r``
    of each numeric metric in :data:`METRICS` against the stretch velocity, plus the velocities,
    the shapes after the peak per velocity and the saturated velocities."""
    groups: dict[tuple, list[TrialMetrics]] = {}
    for m in metrics:
        key = (m.model, *(getattr(m, k) for k in ReflexParams.GAINS + ReflexParams.THRESHOLDS))
        groups.setdefault(key, []).append(m)
    rows = []
    for key, ms in groups.items():
        ms = sorted(ms, key=lambda m: m.velocity_deg_s)
        v = np.array([m.velocity_deg_s for m in ms])
        row: dict[str, object] = {"model": key[0]}
        row.update(zip(ReflexParams.GAINS + ReflexParams.THRESHOLDS, key[1:]))
        row["n_velocities"] = len(ms)
        row["velocities_deg_s"] = ";".join(f"{x:g}" for x in v)
        for name in METRICS:
            y = np.array([getattr(m, name) for m in ms], dtype=np.float64)
            slope, intercept, r = linear_fit(v, y)
            row[f"{name}_slope_per_deg_s"] = slope
            row[f"{name}_intercept"] = intercept
            row[f"{name}_pearson_r"] = r
            row[f"{name}_n"] = int(np.isfinite(y).sum())
        row["shape_by_velocity"] = ";".join(f"{m.velocity_deg_s:g}:{m.shape_after_peak}" for m in ms)
        row["saturated_velocities_deg_s"] = ";".join(f"{m.velocity_deg_s:g}" for m in ms if m.saturated)
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------- reference
def load_mcpherson_reference() -> tuple[np.ndarray, np.ndarray]:
    """The shipped McPherson et al. 2019 reflex torque curve: ``(angle_deg, torque_nm)`` sorted by
    angle (clinical degrees; N·m, positive opposes extension)."""
    from torchelbow.assets import MCPHERSON_REFLEX_TORQUE_FILE, asset_path
    from torchelbow.experiment.reference import read_angle_torque_csv

    table = read_angle_torque_csv(asset_path(MCPHERSON_REFLEX_TORQUE_FILE))
    return table.angle_deg, table.torque_nm


def reference_rmse(sim_angle_deg, sim_torque_nm, ref_angle_deg, ref_torque_nm) -> tuple[float, int]:
    """RMSE (N·m) between a simulated curve and reference points, at the reference angles.

    The simulated samples are sorted by angle and interpolated (``np.interp``) at the reference
    angles that lie inside the simulated angle range (no extrapolation). Returns
    ``(rmse, number of reference points used)``; NaN, 0 when none overlap."""
    sa, st = np.asarray(sim_angle_deg, dtype=np.float64), np.asarray(sim_torque_nm, dtype=np.float64)
    ra, rt = np.asarray(ref_angle_deg, dtype=np.float64), np.asarray(ref_torque_nm, dtype=np.float64)
    ok = np.isfinite(sa) & np.isfinite(st)
    sa, st = sa[ok], st[ok]
    if sa.size < 2:
        return float("nan"), 0
    order = np.argsort(sa, kind="stable")
    sa, st = sa[order], st[order]
    inside = (ra >= sa[0]) & (ra <= sa[-1]) & np.isfinite(rt)
    if not inside.any():
        return float("nan"), 0
    err = np.interp(ra[inside], sa, st) - rt[inside]
    return float(np.sqrt(np.mean(err**2))), int(inside.sum())
