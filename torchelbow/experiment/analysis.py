"""Analysis of stretch experiments (docs/physics.md §5, the paper's §II-C), in numpy.

The analysis is not differentiated: it works on detached float64 CPU copies of a
:class:`~torchelbow.experiment.protocol.StretchResult`. Differentiable losses belong to the fitting code.

Analysis
--------
Conventions: angles are clinical elbow angles ``theta`` (``StretchResult.angle_deg``, 180° = full
extension, a stretch increases ``theta``); torques are the robot's *resistance* torque
``T_total = StretchResult.resistance_torque_nm``, positive when it opposes the extension. The
*ramp* of a trial is the constant-velocity part of a step ramp (``StretchResult.on_ramp``); for the
smooth ramp and the shipped recordings the movement from 1 % of the way to within 1 % of the peak
angle; for a user's trajectory the whole of it. ``StretchResult.stretch_mask`` is the stretch up to
its first maximum angle (what torque–angle figures plot). Velocities are in °/s (rad/s inside ``T_v``).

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
  ``b_v`` (N·m·s/rad) is the least-squares slope through the origin of ``T_total - T_i - T_e(theta)``
  against ``dtheta/dt - w_0(theta)`` over every ramp sample of every reflexes-off trial, ``w_0(theta)``
  being the baseline run's own velocity at that angle: exact for ramps whose velocity is not
  constant (the smooth ramp's blends, recorded trajectories), where a slope of the medians against
  the nominal velocities reads low (0.447 vs the model's 0.5 N·m·s/rad on the default smooth 80→160°
  protocol at 10/30/60/90 °/s; now 0.503). The instantaneous viscous torque is ``b_v * (dtheta/dt - v_0)``. With
  ``subtract_viscous`` the baseline is also freed of its own velocity fluctuations.
* **Reflex torque** — ONE definition, :func:`reflex_torque` (used by :func:`analyze`, the figures,
  ``StretchAnalysis.reflex_torque_series`` and the fit loss), with the terms it subtracts computed
  once by :func:`reflex_torque_terms` (:class:`ReflexTorqueTerms`). The protocol's
  ``reflex_torque`` names the method:

  - ``"decomposition"`` (default; physiological profile): ``T_s = T_total - T_e(theta) -
    b_v*(dtheta/dt - v_0) - T_i`` at every step (meaningful on the ramp).
  - ``"reflex-off difference"`` (published profile, as the published figures): ``T_s = T_fb -
    T_fb,off``, the robot's feedback (PID) torque minus that of the same run with reflexes off
    (same velocity, same trajectory), step by step; the passive-torque feed-forward is in neither.
 ``analyze(..., subtract_inertial=False, subtract_viscous=False)`` gives the plain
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

* **Honest metrics** — a trial whose numbers would mislead gets NaN metrics (empty in the CSV), a
  ``reason`` and is left out of the velocity-dependence fits (listed as excluded there):
  ``saturated`` (the robot's feedback torque reached its limit: the reflex torque is what it could
  apply, not what the reflex asked for), ``left_joint_range``, ``stalled`` (the measured angle stayed
  more than ``stall_tolerance_deg`` = 2° short of the reference's peak) and ``clonus`` (on the ramp
  and the hold after it the joint velocity reversed ≥ ``clonus_reversals`` = 3 times beyond
  ±``clonus_velocity_fraction`` = 25 % of the trial's peak reference velocity).
* **Velocity dependence** (:func:`velocity_dependence`): for every parameter set (model, gains,
  thresholds), the least-squares slope (per °/s), intercept and Pearson ``r`` of each numeric
  metric against the stretch velocity, over the velocities where the metric is finite (NaN with
  < 2 points; ``r`` NaN when either variable is constant). Shapes and saturation are listed per
  velocity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from torchelbow.control.reflex import ReflexParams, spasticity_preset

__all__ = [
    "METRICS",
    "check_analysis_settings",
    "ReflexTorqueTerms",
    "reflex_torque",
    "reflex_torque_terms",
    "trial_exclusions",
    "McPhersonComparison",
    "mcpherson_comparison",
    "MCPHERSON_VELOCITY_DEG_S",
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


# ---------------------------------------------------------------------------------------------- metrics
def check_analysis_settings(*, onset_fraction: float = 0.1, min_reflex_torque_nm: float = 0.1,
                            rising_window_deg: float = 2.0, plateau_fraction: float = 0.9) -> None:
    """Raise ``ValueError`` naming the setting and its range (call before any simulation)."""
    checks = (("onset_fraction", onset_fraction, lambda x: 0 < x <= 1, "(0, 1]"),
              ("min_reflex_torque_nm", min_reflex_torque_nm, lambda x: x >= 0, "[0, inf) N·m"),
              ("rising_window_deg", rising_window_deg, lambda x: x >= 0, "[0, inf) deg"),
              ("plateau_fraction", plateau_fraction, lambda x: 0 < x <= 1, "(0, 1]"))
    for name, value, ok, allowed in checks:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not ok(value):
            raise ValueError(f"{name} must lie in {allowed}, got {value!r}")


def reflex_metrics(angle_deg, reflex_torque_nm, time_s=None, *, onset_fraction: float = 0.1,
                   min_reflex_torque_nm: float = 0.1, rising_window_deg: float = 2.0,
                   plateau_fraction: float = 0.9) -> dict[str, float | str]:
    """Metrics of one trial's reflex torque ``T_s`` on its ramp (samples in time order).

    See the module docstring for the definitions. Returns a dict with ``peak_reflex_torque_nm``,
    ``angle_at_peak_deg``, ``time_at_peak_s``, ``onset_angle_deg``, ``onset_time_s``,
    ``reflex_stiffness_nm_per_deg``, ``end_reflex_torque_nm``, ``shape_after_peak``, ``n_ramp_samples``.
    """
    check_analysis_settings(onset_fraction=onset_fraction, min_reflex_torque_nm=min_reflex_torque_nm,
                            rising_window_deg=rising_window_deg, plateau_fraction=plateau_fraction)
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
    stalled: bool
    clonus: bool
    reason: str  # why the reflex metrics are empty ("" when they are reported)
    peak_resistance_torque_nm: float
    max_abs_exo_torque_nm: float
    viscous_torque_nm: float
    n_ramp_samples: int
    trajectory_source: str = ""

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
    terms: ReflexTorqueTerms | None = None  # what reflex_torque subtracted
    reflex_torque_nm: np.ndarray | None = None  # (B, T) reflex_torque(result, terms) at every step

    @property
    def trials(self):
        return self.result.trials

    def reflex_torque_series(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """``(time_s, T_s)`` over every valid step of trial ``b``: :func:`reflex_torque` (meaningful
        on the ramp / stretch)."""
        r = self.result
        n = int(r.n_steps[b])
        return _np(r.time_s[b])[:n], self.reflex_torque_nm[b, :n]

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
    simulator, dtype and device, and ``trajectory`` when the result came from one."""
    from torchelbow.experiment.protocol import Trial, run_stretch

    trials = [Trial(spasticity_preset("none"), float(v), "reflex-off") for v in velocities_deg_s]
    rec = result.record
    if plant is not None and (plant.dtype != rec.q.dtype or plant.device != rec.q.device):
        plant = None
    protocol = result.protocol
    if getattr(result, "compensation", None) is not None:  # reuse the resolved table: same feed-forward
        protocol = replace(protocol, passive_compensation=result.compensation)
    return run_stretch(trials, protocol, backend=result.backend, plant=plant, trajectory=trajectory,
                       dtype=rec.q.dtype, device=rec.q.device)


# ---------------------------------------------------------------------------------------------- T_s
@dataclass(frozen=True)
class ReflexTorqueTerms:
    """What the reflex torque subtracts, computed once (from reflexes-off runs) and not differentiated.

    ``definition``: ``"decomposition"`` or ``"reflex-off difference"`` (module docstring).
    Decomposition terms: ``baseline`` ``T_e(θ)``, ``viscous_damping_nm_s_per_rad`` ``b_v`` and
    ``effective_inertia_kg_m2`` ``I_eff`` (0 = not subtracted), ``baseline_velocity_deg_s`` ``v_0``.
    Reflex-off difference terms: ``reflex_off_feedback_nm``, per (velocity °/s, trajectory source),
    the feedback torque (T,) of the reflexes-off run (paper sign, float64 CPU).
    """

    definition: str
    baseline: PassiveBaseline | None
    viscous_damping_nm_s_per_rad: float = 0.0
    effective_inertia_kg_m2: float = 0.0
    baseline_velocity_deg_s: float = float("nan")
    reflex_off_feedback_nm: tuple[tuple[float, str, torch.Tensor], ...] = ()

    def __post_init__(self) -> None:
        if self.definition not in ("decomposition", "reflex-off difference"):
            raise ValueError(f"definition={self.definition!r} must be 'decomposition' or 'reflex-off difference'")
        if self.definition == "decomposition" and self.baseline is None:
            raise ValueError("the decomposition needs the passive baseline T_e")

    def reflex_off_series(self, velocity_deg_s: float, source: str) -> torch.Tensor:
        for v, src, series in self.reflex_off_feedback_nm:
            if math.isclose(v, velocity_deg_s, abs_tol=1e-9) and src == source:
                return series
        have = [(v, src) for v, src, _ in self.reflex_off_feedback_nm]
        raise ValueError(f"no reflexes-off run at {velocity_deg_s:g} deg/s ({source}) among the terms' {have}")


def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """``np.interp`` in torch (constant outside ``xp``), differentiable in ``x`` and ``fp``."""
    idx = torch.searchsorted(xp, x.detach().contiguous(), right=True).clamp(1, xp.numel() - 1)
    x0, x1, f0, f1 = xp[idx - 1], xp[idx], fp[idx - 1], fp[idx]
    w = ((x - x0) / torch.clamp(x1 - x0, min=1e-300)).clamp(0.0, 1.0)
    return f0 + w * (f1 - f0)


def reflex_torque(result, terms: ReflexTorqueTerms) -> torch.Tensor:
    """THE reflex torque ``T_s`` (B, T) of every step of every trial, N·m, + opposes extension
    (docs/physics.md §5; module docstring), differentiable in the result's tensors:

    * ``"decomposition"``: ``T_total - T_i - T_v - T_e(θ)`` with ``T_i = I_eff θ̈``,
      ``T_v = b_v (θ̇ - v_0)`` and ``T_e`` interpolated at the measured angle;
    * ``"reflex-off difference"``: ``T_fb - T_fb,off``, the feedback torque minus the reflexes-off
      run's at the same velocity and trajectory, step by step (padded with its last value).

    Meaningful on each trial's ramp / stretch (``on_ramp``, ``stretch_mask``)."""
    rec = result.record
    dt, dev = rec.motor_torque.dtype, rec.motor_torque.device
    if terms.definition == "decomposition":
        ts = result.resistance_torque_nm
        if terms.effective_inertia_kg_m2:
            ts = ts + terms.effective_inertia_kg_m2 * rec.qacc  # - T_i, T_i = -I_eff q̈ (paper sign)
        if terms.viscous_damping_nm_s_per_rad:
            w0 = math.radians(terms.baseline_velocity_deg_s)
            ts = ts - terms.viscous_damping_nm_s_per_rad * (-rec.qdot - w0)
        xp = torch.as_tensor(terms.baseline.angle_deg, dtype=dt, device=dev)
        fp = torch.as_tensor(terms.baseline.torque_nm, dtype=dt, device=dev)
        return ts - _interp(result.angle_deg, xp, fp)
    T = rec.motor_torque.shape[1]
    sources = list(getattr(result, "trajectory_source", []) or ["user"] * len(result.trials))
    rows = []
    for trial, src in zip(result.trials, sources):
        off = terms.reflex_off_series(trial.velocity_deg_s, src).to(dtype=dt, device=dev)
        off = off[:T] if off.numel() >= T else torch.cat([off, off[-1:].expand(T - off.numel())])
        rows.append(off)
    return result.feedback_torque_nm - torch.stack(rows)


def reflex_torque_terms(result, *, definition: str | None = None, baseline: PassiveBaseline | None = None,
                        subtract_inertial: bool = True, subtract_viscous: bool = True, trajectory=None,
                        plant=None) -> tuple[ReflexTorqueTerms, list[ViscousEstimate], dict[str, object]]:
    """The terms :func:`reflex_torque` subtracts for ``result`` (module docstring), from its
    reflexes-off trials, running those it lacks in one extra batch (same protocol, simulator and
    trajectory). Returns ``(terms, viscous estimates per velocity, settings)``; ``definition``
    defaults to the protocol's ``reflex_torque``."""
    from torchelbow.sim.plant import ElbowPlant

    definition = definition or getattr(result.protocol, "reflex_torque", "decomposition")
    trials = result.trials
    B = len(trials)
    if plant is None:
        plant = ElbowPlant(gravity=result.protocol.gravity, dtype=result.record.q.dtype, device=result.record.q.device)
    inertia, damping = effective_inertia(plant)
    _check_balance(result, inertia, damping)
    ti_scale = inertia if subtract_inertial else 0.0
    velocities = np.array([t.velocity_deg_s for t in trials], dtype=np.float64)
    sources = list(getattr(result, "trajectory_source", []) or ["user"] * B)
    off = [is_reflex_off(t.params) for t in trials]
    v_base = float(velocities.min()) if baseline is None else baseline.velocity_deg_s

    off_data: dict[float, tuple[dict[str, np.ndarray], int | None]] = {}
    for b in range(B):
        if off[b] and float(velocities[b]) not in off_data:
            d = _trial_arrays(result, b, ti_scale)
            if d["t"].size >= 2:
                off_data[float(velocities[b])] = (d, b)
    need = set(np.unique(velocities).tolist()) if subtract_viscous else set()
    if baseline is None:
        need.add(v_base)
    missing = sorted(v for v in need if not any(math.isclose(v, u, abs_tol=1e-9) for u in off_data))
    # reflex-off difference: a reflexes-off run per (velocity, trajectory source) of the result
    keys = sorted({(float(velocities[b]), sources[b]) for b in range(B)})
    off_fb: dict[tuple[float, str], torch.Tensor] = {}
    if definition == "reflex-off difference":
        for b in range(B):
            key = (float(velocities[b]), sources[b])
            if off[b] and key not in off_fb:
                off_fb[key] = result.feedback_torque_nm[b, :int(result.n_steps[b])].detach().to("cpu", torch.float64)
    missing_fb = sorted({k[0] for k in keys if k not in off_fb}) if definition == "reflex-off difference" else []
    to_run = sorted(set(missing) | set(missing_fb))
    extra_runs = 0
    if to_run:
        if trajectory is None and "user" in sources:
            raise ValueError("the result has no reflexes-off trial at the velocities the analysis needs "
                             f"({to_run} deg/s) and came from a user trajectory: pass trajectory= (the one it was "
                             "run with) or baseline=")
        extra = run_reflex_off(result, to_run, trajectory=trajectory, plant=plant)
        extra_runs = len(to_run)
        for k, v in enumerate(to_run):
            if v in missing:
                off_data[float(v)] = (_trial_arrays(extra, k, ti_scale), None)
            key = (float(v), extra.trajectory_source[k] if extra.trajectory_source else "user")
            if definition == "reflex-off difference" and key not in off_fb:
                off_fb[key] = extra.feedback_torque_nm[k, :int(extra.n_steps[k])].detach().to("cpu", torch.float64)

    # T_e, first without the viscous correction
    if baseline is None:
        d0, b0 = off_data[min(off_data, key=lambda u: abs(u - v_base))]
        te0 = PassiveBaseline.from_samples(d0["a"], d0["T"] - d0["Ti"], v_base, b0)
    else:
        te0, d0 = baseline, None
    # viscous estimate: T_total - T_i - T_e0(θ) = b_v (ω - ω_0(θ)) on every ramp sample, with ω_0(θ) the
    # baseline run's own velocity at the same angle (T_e0 holds its viscous part): a least-squares
    # slope through 0 that stays exact when the velocity is not constant (smooth or recorded ramps'
    # blends). Per velocity: the median residual torque T_v and that trial's own slope.
    w_base = math.radians(v_base)
    if d0 is not None:
        order = np.argsort(d0["a"], kind="stable")

        def w_0(a: np.ndarray) -> np.ndarray:
            return np.interp(a, d0["a"][order], d0["w"][order])
    else:  # a given baseline: its velocity is the nominal one
        def w_0(a: np.ndarray) -> np.ndarray:
            return np.full_like(a, w_base)
    viscous: list[ViscousEstimate] = []
    sxy = sxx = 0.0
    for v in sorted(off_data):
        d, b = off_data[v]
        y = d["T"] - d["Ti"] - te0(d["a"])
        x = d["w"] - w_0(d["a"])
        tv = float(np.median(y))
        fitted = abs(v - v_base) > 1e-9 and float(x @ x) > 0.0
        viscous.append(ViscousEstimate(v, tv, float(x @ y) / float(x @ x) if fitted else float("nan"), b))
        if fitted:
            sxy, sxx = sxy + float(x @ y), sxx + float(x @ x)
    b_v = sxy / sxx if sxx > 0.0 else float("nan")
    use_tv = subtract_viscous and math.isfinite(b_v)
    if use_tv and d0 is not None:  # remove the baseline's own velocity fluctuations (ramp-start transient)
        te = PassiveBaseline.from_samples(d0["a"], d0["T"] - d0["Ti"] - b_v * (d0["w"] - w_base), v_base, te0.trial)
    else:
        te = te0
    terms = ReflexTorqueTerms(definition, te, b_v if use_tv else 0.0, ti_scale, v_base,
                              tuple((v, src, off_fb[(v, src)]) for v, src in sorted(off_fb)))
    settings = dict(reflex_torque_definition=definition, baseline_velocity_deg_s=v_base,
                    subtract_inertial=subtract_inertial, subtract_viscous=use_tv,
                    viscous_damping_nm_s_per_rad=b_v, effective_inertia_kg_m2=inertia, extra_reflex_off_runs=extra_runs)
    return terms, viscous, settings


# ---------------------------------------------------------------------------------------------- exclusions
def trial_exclusions(result, *, stall_tolerance_deg: float = 2.0, clonus_reversals: int = 3,
                     clonus_velocity_fraction: float = 0.25) -> list[dict[str, object]]:
    """Per trial: ``saturated``, ``left_joint_range``, ``stalled``, ``clonus`` (module docstring) and
    ``reason`` (``""`` when none applies, else the conditions with their numbers, ``"; "``-joined)."""
    sat = _np(result.saturated).astype(bool)
    left = _np(result.record.left_joint_range).astype(bool)
    angle, ref = _np(result.angle_deg), _np(result.reference_deg)
    vel = _np(result.velocity_deg_s)
    ramp_or_after = _np(result.valid & ~result.before_ramp).astype(bool)
    n_steps = _np(result.n_steps).astype(int)
    h = float(result.time_s[0, 1] - result.time_s[0, 0]) if result.time_s.shape[1] > 1 else 1.0
    out = []
    for b in range(len(result.trials)):
        n = n_steps[b]
        reasons = []
        if sat[b]:
            reasons.append(f"saturated: the robot's feedback torque reached its {result.torque_limit_nm:g} N·m limit")
        if left[b]:
            reasons.append("left the joint range")
        peak_ref, peak = float(ref[b, :n].max()), float(angle[b, :n].max())
        stalled = peak < peak_ref - stall_tolerance_deg
        if stalled:
            reasons.append(f"stalled at {peak:.1f} deg, short of the reference's {peak_ref:.1f} deg")
        ref_speed = float(np.abs(np.diff(ref[b, :n])).max() / h) if n > 1 else 0.0
        thr = clonus_velocity_fraction * ref_speed
        v = vel[b][ramp_or_after[b]]
        sign = np.where(v > thr, 1, np.where(v < -thr, -1, 0))
        sign = sign[sign != 0]
        reversals = int(np.count_nonzero(np.diff(sign) != 0)) if sign.size > 1 else 0
        clonus = reversals >= clonus_reversals
        if clonus:
            reasons.append(f"clonus: the joint velocity reversed {reversals} times beyond ±{thr:.3g} deg/s")
        out.append(dict(saturated=bool(sat[b]), left_joint_range=bool(left[b]), stalled=bool(stalled),
                        clonus=bool(clonus), reason="; ".join(reasons)))
    return out


# ---------------------------------------------------------------------------------------------- analyze
def analyze(result, *, baseline: PassiveBaseline | None = None, subtract_inertial: bool = True,
            subtract_viscous: bool = True, onset_fraction: float = 0.1, min_reflex_torque_nm: float = 0.1,
            rising_window_deg: float = 2.0, plateau_fraction: float = 0.9, trajectory=None,
            plant=None, definition: str | None = None) -> StretchAnalysis:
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
        definition: the reflex-torque definition (default: the protocol's ``reflex_torque``).

    Reflexes-off trials the analysis needs but the sweep lacks (at the lowest velocity for
    ``T_e``; at every velocity with ``subtract_viscous``; per velocity and trajectory for the
    reflex-off difference) are run in one extra batch.
    """
    check_analysis_settings(onset_fraction=onset_fraction, min_reflex_torque_nm=min_reflex_torque_nm,
                            rising_window_deg=rising_window_deg, plateau_fraction=plateau_fraction)
    trials = result.trials
    B = len(trials)
    terms, viscous, settings = reflex_torque_terms(result, definition=definition, baseline=baseline,
                                                   subtract_inertial=subtract_inertial,
                                                   subtract_viscous=subtract_viscous, trajectory=trajectory,
                                                   plant=plant)
    ti_scale = terms.effective_inertia_kg_m2
    velocities = np.array([t.velocity_deg_s for t in trials], dtype=np.float64)
    off = [is_reflex_off(t.params) for t in trials]
    with torch.no_grad():
        ts_all = _np(reflex_torque(result, terms))
    ramp = _np(result.on_ramp).astype(bool)
    data = [_trial_arrays(result, b, ti_scale) for b in range(B)]
    reflexes = [ts_all[b][ramp[b]] for b in range(B)]
    tv_at = {e.velocity_deg_s: e.viscous_torque_nm for e in viscous}
    excl = trial_exclusions(result)
    motor = _np(result.record.motor_torque)
    n_steps = _np(result.n_steps).astype(int)
    metrics = []
    for b, trial in enumerate(trials):
        d = data[b]
        m = reflex_metrics(d["a"], reflexes[b], d["t"], onset_fraction=onset_fraction,
                           min_reflex_torque_nm=min_reflex_torque_nm, rising_window_deg=rising_window_deg,
                           plateau_fraction=plateau_fraction)
        if excl[b]["reason"]:  # not a plain number: empty, with the reason
            m.update({k: float("nan") for k in m if k not in ("shape_after_peak", "n_ramp_samples")})
            m["shape_after_peak"] = "excluded"
        metrics.append(TrialMetrics(
            trial=b, label=trial.label, model=trial.params.model, **param_values(trial.params),
            velocity_deg_s=float(velocities[b]), reflex_off=off[b], **m, **excl[b],
            peak_resistance_torque_nm=float(d["T"].max()) if d["T"].size else float("nan"),
            max_abs_exo_torque_nm=float(np.abs(motor[b, :n_steps[b]]).max()),
            viscous_torque_nm=float(tv_at.get(float(velocities[b]), float("nan"))),
            trajectory_source=(list(result.trajectory_source)[b] if getattr(result, "trajectory_source", None)
                               else "user")))
    settings = dict(onset_fraction=onset_fraction, min_reflex_torque_nm=min_reflex_torque_nm,
                    rising_window_deg=rising_window_deg, plateau_fraction=plateau_fraction, **settings,
                    profile=getattr(result.protocol, "profile", "custom"))
    return StretchAnalysis(result, terms.baseline, [d["t"] for d in data], [d["a"] for d in data],
                           [d["T"] for d in data], reflexes, metrics, viscous, velocity_dependence(metrics), settings,
                           inertial_scale=ti_scale, viscous_scale=terms.viscous_damping_nm_s_per_rad, terms=terms,
                           reflex_torque_nm=ts_all)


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
    the shapes after the peak per velocity, the saturated velocities and the excluded ones (trials
    with a ``reason``: their metrics are NaN and so left out of the fits)."""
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
        # trials with a reason (saturated, stalled, clonus, left the range) have empty metrics: not fitted
        row["excluded_velocities_deg_s"] = ";".join(f"{m.velocity_deg_s:g}" for m in ms if m.reason)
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


# ---------------------------------------------------------------------------------------------- McPherson
#: McPherson et al. 2019 measured their reflex torque curve at this stretch velocity.
MCPHERSON_VELOCITY_DEG_S = 90.0


@dataclass(frozen=True)
class McPhersonComparison:
    """The hybrid G = 2, λ = 0.35 trial at 90 °/s against McPherson et al. 2019: ``rmse_nm`` at the
    reference angles (:func:`reference_rmse`) and ``n_points``, or ``None`` with a ``reason``."""

    rmse_nm: float | None
    n_points: int
    trial: int | None
    reason: str = ""


def mcpherson_comparison(an: StretchAnalysis, *, gain: float = 2.0, threshold: float = 0.35,
                         reference: tuple[np.ndarray, np.ndarray] | None = None) -> McPhersonComparison:
    """Compare the hybrid trial (``gain``, ``threshold``) at 90 °/s — McPherson's velocity, and only
    there — with the reference curve (default the shipped McPherson 2019 curve). Without such a
    trial, or when its metrics are excluded (saturated, stalled, …), ``rmse_nm`` is ``None`` and
    ``reason`` says why."""
    v = MCPHERSON_VELOCITY_DEG_S
    idx = an.find(model="hybrid", gain=gain, threshold=threshold, velocity_deg_s=v)
    if not idx:
        have = sorted({m.velocity_deg_s for m in an.metrics})
        why = (f"no {v:g} deg/s trial (velocities {', '.join(f'{x:g}' for x in have)})" if v not in have
               else f"no hybrid G={gain:g} λ={threshold:g} trial at {v:g} deg/s")
        return McPhersonComparison(None, 0, None, f"McPherson et al. 2019 measured at {v:g} deg/s: {why}; skipped")
    b = idx[0]
    if an.metrics[b].reason:
        return McPhersonComparison(None, 0, b, f"trial {b} is excluded ({an.metrics[b].reason}); skipped")
    ref_a, ref_t = load_mcpherson_reference() if reference is None else reference
    mask = _np(an.result.stretch_mask[b]).astype(bool)
    rmse, n = reference_rmse(_np(an.result.angle_deg[b])[mask], an.reflex_torque_nm[b][mask], ref_a, ref_t)
    if n == 0:
        return McPhersonComparison(None, 0, b, "the stretch does not overlap the reference's angles; skipped")
    return McPhersonComparison(rmse, n, b)
