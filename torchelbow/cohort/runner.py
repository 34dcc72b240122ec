"""Simulating one shard of a cohort: its patients' stretches, their metrics and Parquet tables.

A shard's patients are grouped by (protocol profile, start angle); each group is one batch of
``run_stretch`` holding, per patient, a stretch at every velocity with the patient's reflex and the
same stretches with reflexes off (the patient's own passive baseline ``T_e`` and viscous estimate:
its muscles are its own, so the baseline of the model would be wrong). The plant carries each
trial's muscle strength and passive force (:meth:`ElbowPlant.with_muscle_scales`). Each patient's
trials are analysed by :func:`~torchelbow.experiment.analysis.analyze` (the definitions of
``torchelbow paper``), then the clinical summary of a robot assessment is derived from them.

The result depends only on (config, seed, shard index, shard count, n): sampling is per patient
index, the simulation deterministic, the tables have a fixed schema and no timestamps.
"""

from __future__ import annotations

import functools
import io
import math
from dataclasses import fields, is_dataclass, replace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from torchelbow.cohort.config import CohortConfig
from torchelbow.cohort.sampling import PATIENT_FEEDBACK, Patients, sample_patients, shard_ranges
from torchelbow.control.reflex import spasticity_preset
from torchelbow.experiment.analysis import analyze, linear_fit
from torchelbow.experiment.protocol import (
    StretchProtocol,
    StretchResult,
    Trial,
    calibrate_passive_compensation,
    protocol_profile,
    run_stretch,
)
from torchelbow.sim.plant import ElbowPlant
from torchelbow.sim.rollout import Record

__all__ = [
    "profile_protocol",
    "patients_schema",
    "trials_schema",
    "timeseries_schema",
    "patients_table",
    "simulate_shard",
    "table_bytes",
    "TRIAL_METRICS",
    "CLINICAL_COLUMNS",
]

# per-trial metrics taken from analyze() (definitions: torchelbow.experiment.analysis)
TRIAL_METRICS: tuple[tuple[str, pa.DataType], ...] = (
    ("peak_reflex_torque_nm", pa.float64()), ("angle_at_peak_deg", pa.float64()), ("time_at_peak_s", pa.float64()),
    ("onset_angle_deg", pa.float64()), ("onset_time_s", pa.float64()),
    ("reflex_stiffness_nm_per_deg", pa.float64()), ("end_reflex_torque_nm", pa.float64()),
    ("shape_after_peak", pa.string()), ("saturated", pa.bool_()), ("left_joint_range", pa.bool_()),
    ("stalled", pa.bool_()), ("clonus", pa.bool_()),
    ("peak_resistance_torque_nm", pa.float64()), ("max_abs_exo_torque_nm", pa.float64()),
    ("viscous_torque_nm", pa.float64()), ("n_ramp_samples", pa.int64()), ("trajectory_source", pa.string()),
)
# per-patient clinical summary, repeated on each of the patient's rows
CLINICAL_COLUMNS: tuple[tuple[str, pa.DataType], ...] = (
    ("catch_angle_deg", pa.float64()),            # R1: reflex onset angle at the fastest velocity
    ("passive_range_deg", pa.float64()),          # R2: largest angle reached at the slowest velocity
    ("tardieu_difference_deg", pa.float64()),     # R2 - R1
    ("reflex_stiffness_fastest_nm_per_deg", pa.float64()),
    ("peak_reflex_torque_fastest_nm", pa.float64()),
    ("velocity_dependence_nm_per_deg_s", pa.float64()),  # slope of peak T_s vs velocity
    ("velocity_dependence_pearson_r", pa.float64()),
    ("velocity_dependence_n", pa.int64()),
    ("any_saturated", pa.bool_()),
    ("any_left_joint_range", pa.bool_()),
    ("clinical_reason", pa.string()),             # why a clinical metric is empty ("" when none is)
)
_RECORD_FIELDS = ("q", "qdot", "motor_torque", "joint_torque", "qacc")
_PARQUET_OPTIONS = dict(compression="zstd", compression_level=3, use_dictionary=False, write_statistics=True,
                        version="2.6", data_page_version="1.0", store_schema=True)


def profile_protocol(profile: str, start_deg: float, end_deg: float, hold_before_s: float | None = None,
                     hold_after_s: float | None = None) -> StretchProtocol:
    """The named profile's :class:`StretchProtocol` (docs/physics.md §5.3: ``published`` = the
    authors' code, ``physiological`` = the paper's text) at these angles and holds."""
    over = dict(start_deg=float(start_deg), end_deg=float(end_deg))
    if hold_before_s is not None:
        over["hold_before_s"] = float(hold_before_s)
    if hold_after_s is not None:
        over["hold_after_s"] = float(hold_after_s)
    return protocol_profile(profile, **over)


# ------------------------------------------------------------------------------------------ schemas
def patients_schema(reflex_muscles: tuple[str, ...], muscle_names: tuple[str, ...]) -> pa.Schema:
    cols = [("patient_id", pa.int64()), ("shard", pa.int32()), ("profile", pa.string()), ("start_deg", pa.float64()),
            ("end_deg", pa.float64()), ("model", pa.string())]
    for kind in ("gain", "threshold"):
        for fb in PATIENT_FEEDBACK:
            cols += [(f"{kind}_{fb}_{m}", pa.float64()) for m in reflex_muscles]
    # reflex_delay_ms: the patient's one delay (NaN when each reflex muscle has its own, the cohort's
    # reflex.per_muscle_delay); reflex_delay_ms_<muscle>: each reflex muscle's delay, always filled
    cols += [("reflex_delay_ms", pa.float64())]
    cols += [(f"reflex_delay_ms_{m}", pa.float64()) for m in reflex_muscles]
    cols += [("reflex_period_ms", pa.float64())]
    cols += [(f"force_scale_{m}", pa.float64()) for m in muscle_names]
    cols += [(f"passive_scale_{m}", pa.float64()) for m in muscle_names]
    return pa.schema(cols)


def trials_schema() -> pa.Schema:
    cols = [("patient_id", pa.int64()), ("velocity_deg_s", pa.float64()), ("max_angle_deg", pa.float64()),
            *TRIAL_METRICS, ("metric_reason", pa.string()), *CLINICAL_COLUMNS]
    return pa.schema(cols)


def timeseries_schema(reflex_muscles: tuple[str, ...]) -> pa.Schema:
    cols = [("patient_id", pa.int64()), ("velocity_deg_s", pa.float64()), ("time_s", pa.float64()),
            ("angle_deg", pa.float32()), ("resistance_torque_nm", pa.float32()), ("reflex_torque_nm", pa.float32())]
    cols += [(f"excitation_{m}", pa.float32()) for m in reflex_muscles]
    return pa.schema(cols)


def table_bytes(table: pa.Table) -> bytes:
    """Parquet bytes of ``table``: fixed options, no timestamps, so equal tables give equal bytes."""
    buf = io.BytesIO()
    pq.write_table(table, buf, **_PARQUET_OPTIONS)
    return buf.getvalue()


def patients_table(config: CohortConfig, n: int, shards: int, plant: ElbowPlant | None = None) -> pa.Table:
    """Every generating parameter of patients ``0 … n-1`` (one row each), with their shard index."""
    muscle_names = _muscle_names(plant)
    pts = sample_patients(config, n, muscle_names)
    shard = np.zeros(n, dtype=np.int32)
    for i, (a, b) in enumerate(shard_ranges(n, shards)):
        shard[a:b] = i
    return _patients_columns(config, pts, shard)


def _muscle_names(plant) -> tuple[str, ...]:
    if plant is not None:
        return tuple(plant.muscle_names)
    from torchelbow.sim.load import load_model

    return tuple(load_model(None).muscles.names)


def _patients_columns(config: CohortConfig, pts: Patients, shard: np.ndarray) -> pa.Table:
    timing = {}  # profile -> (delay ms, update period ms; NaN = every step)
    for name in sorted(set(pts.profile.astype(str).tolist())):
        reflex = profile_protocol(name, config.protocol.end_deg - 1.0, config.protocol.end_deg).reflex
        timing[name] = (1000.0 * float(reflex.delay_s),
                        float("nan") if reflex.period_s is None else 1000.0 * reflex.period_s)
    profile_delay = np.array([timing[str(p)][0] for p in pts.profile])
    delay = np.where(np.isnan(pts.delay_ms), profile_delay[:, None], pts.delay_ms)  # (n, R) ms
    period = [timing[str(p)][1] for p in pts.profile]
    cols = {"patient_id": pts.patient_id, "shard": shard, "profile": pts.profile.astype(str).tolist(),
            "start_deg": pts.start_deg, "end_deg": np.full(len(pts), config.protocol.end_deg),
            "model": pts.model.astype(str).tolist()}
    for kind in ("gain", "threshold"):
        for fb in PATIENT_FEEDBACK:
            for r, m in enumerate(pts.reflex_muscles):
                cols[f"{kind}_{fb}_{m}"] = pts.reflex[f"{kind}_{fb}"][:, r]
    cols["reflex_delay_ms"] = np.full(len(pts), np.nan) if config.reflex.per_muscle_delay else delay[:, 0]
    for r, m in enumerate(pts.reflex_muscles):
        cols[f"reflex_delay_ms_{m}"] = delay[:, r]
    cols["reflex_period_ms"] = np.array(period)
    for k, m in enumerate(pts.muscle_names):
        cols[f"force_scale_{m}"] = pts.force_scale[:, k]
    for k, m in enumerate(pts.muscle_names):
        cols[f"passive_scale_{m}"] = pts.passive_scale[:, k]
    schema = patients_schema(pts.reflex_muscles, pts.muscle_names)
    return pa.table({f.name: pa.array(cols[f.name], type=f.type) for f in schema}, schema=schema)


# ------------------------------------------------------------------------------------------ shard
@functools.lru_cache(maxsize=4)
def _plant(dtype: torch.dtype, device: str) -> ElbowPlant:
    """The project's plant, built once per process (shards only take scaled copies of it)."""
    return ElbowPlant(gravity=False, dtype=dtype, device=device)


def _select(result: StretchResult, index: list[int]) -> StretchResult:
    """The trials ``index`` of a batch result, as a result of their own (every (B, ...) field indexed)."""
    B = len(result.trials)
    idx = torch.as_tensor(index, device=result.n_steps.device)

    def pick(x):
        if isinstance(x, torch.Tensor) and x.ndim >= 1 and x.shape[0] == B:
            return x.index_select(0, idx.to(x.device))
        if isinstance(x, Record):
            return replace(x, **{f.name: pick(getattr(x, f.name)) for f in fields(x)})
        if isinstance(x, tuple) and type(x) is not tuple and hasattr(x, "_fields"):  # a state NamedTuple
            return type(x)(*(pick(v) for v in x))
        if isinstance(x, list) and len(x) == B:
            return [x[i] for i in index]
        return x

    assert is_dataclass(result)
    return replace(result, **{f.name: pick(getattr(result, f.name)) for f in fields(result)
                              if f.name not in ("protocol", "reflex_muscles", "muscle_names", "muscle_ctrl_index")})


def simulate_shard(config: CohortConfig, n: int, shards: int, index: int, *, timeseries: bool = False,
                   device: torch.device | str | None = None) -> dict[str, pa.Table]:
    """Simulate shard ``index`` of ``shards`` of an ``n``-patient cohort.

    Returns ``{"trials": Table}`` (one row per patient × velocity, :func:`trials_schema`) and, with
    ``timeseries``, ``{"timeseries": Table}`` (downsampled series of the reflex trials).
    """
    ranges = shard_ranges(n, shards)
    if not 0 <= index < shards:
        raise ValueError(f"shard index must lie in [0, {shards - 1}], got {index}")
    start, stop = ranges[index]
    dtype = torch.float64 if config.simulation.dtype == "float64" else torch.float32
    plant = _plant(dtype, str(torch.device(device)) if device is not None else "cpu")
    pts = sample_patients(config, stop, tuple(plant.muscle_names)).select(slice(start, stop))
    velocities = config.protocol.velocities_deg_s
    V = len(velocities)
    stride = int(round(config.simulation.timeseries_period_ms / (1000.0 * plant.timestep)))
    trial_rows: list[dict] = []
    series: list[dict[str, np.ndarray]] = []
    keys = sorted({(str(pts.profile[j]), float(pts.start_deg[j])) for j in range(len(pts))})
    per_patient: dict[int, tuple[list[dict], list[dict]]] = {}
    for profile, start_deg in keys:
        members = [j for j in range(len(pts)) if str(pts.profile[j]) == profile and float(pts.start_deg[j]) == start_deg]
        protocol = profile_protocol(profile, start_deg, config.protocol.end_deg, config.protocol.hold_before_s,
                                    config.protocol.hold_after_s)
        # the cohort's reflex muscles (R columns of every G, λ and delay), not the profile's default ones
        protocol = replace(protocol, reflex=replace(protocol.reflex, muscles=tuple(config.reflex.muscles)))
        trials, delays, fscale, pscale = [], [], [], []
        for j in members:
            params = pts.reflex_params(j)
            label = f"patient {int(pts.patient_id[j])}"
            trials += [Trial(params, v, label) for v in velocities]
            trials += [Trial(spasticity_preset("none"), v, label + " reflex-off") for v in velocities]
            delays += [pts.delay_ms[j]] * (2 * V)  # (R,) ms each, NaN = the profile's
            fscale += [pts.force_scale[j]] * (2 * V)
            pscale += [pts.passive_scale[j]] * (2 * V)
        if isinstance(protocol.passive_compensation, str) and protocol.passive_compensation == "model":
            # the robot's feed-forward is calibrated on the model's relaxed arm, one table for all trials
            # (PassiveCompensation is 1-D), not on each patient's; the published profile's paired reflex
            # torque (docs/physics.md §5.2) cancels it except where the PID part saturates
            protocol = replace(protocol, passive_compensation=calibrate_passive_compensation(plant, protocol))
        delays_ms = np.stack(delays)  # (B, R); NaN only where reflex.delay_ms = "profile" (then all are)
        if not np.isnan(delays_ms).all():
            # per trial (B,) for a shared delay; per trial and reflex muscle (B, R) with reflex.per_muscle_delay
            chosen = delays_ms if config.reflex.per_muscle_delay else delays_ms[:, 0]
            delay_s = torch.as_tensor(chosen, dtype=dtype, device=plant.device) / 1000.0
            protocol = replace(protocol, reflex=replace(protocol.reflex, delay_s=delay_s))
        scaled = plant.with_muscle_scales(torch.as_tensor(np.stack(fscale), dtype=dtype, device=plant.device),
                                          torch.as_tensor(np.stack(pscale), dtype=dtype, device=plant.device))
        record = _RECORD_FIELDS + (("ctrl",) if timeseries else ())
        with torch.no_grad():
            result = run_stretch(trials, protocol, plant=scaled, dtype=dtype, device=plant.device,
                                 compile=config.simulation.compile, record=record)
        for k, j in enumerate(members):
            sub = _select(result, list(range(2 * V * k, 2 * V * (k + 1))))
            rows, ts = _patient_rows(sub, plant, int(pts.patient_id[j]), V, stride if timeseries else 0)
            per_patient[j] = (rows, ts)
    for j in range(len(pts)):  # patient order, whatever the grouping
        rows, ts = per_patient[j]
        trial_rows += rows
        series += ts
    out = {"trials": _rows_table(trial_rows, trials_schema())}
    if timeseries:
        schema = timeseries_schema(pts.reflex_muscles)
        cols = {f.name: np.concatenate([s[f.name] for s in series]) for f in schema}
        out["timeseries"] = pa.table({f.name: pa.array(cols[f.name], type=f.type) for f in schema}, schema=schema)
    return out


def _rows_table(rows: list[dict], schema: pa.Schema) -> pa.Table:
    return pa.table({f.name: pa.array([r[f.name] for r in rows], type=f.type) for f in schema}, schema=schema)


def _metric_reason(m) -> str:
    """Why the trial's metrics are empty (the analysis' reason), else its flags in words."""
    if m.reason:
        return str(m.reason)
    flags = (("saturated", "the robot hit its torque limit"), ("left_joint_range", "left the joint range"),
             ("stalled", "stalled before the end angle"), ("clonus", "clonus"))
    return "; ".join(text for name, text in flags if getattr(m, name))


def _patient_rows(sub: StretchResult, plant: ElbowPlant, patient_id: int, V: int, stride: int):
    """Rows (patient × velocity) and, with ``stride`` > 0, the time series of one patient's ``2V``
    trials (reflex at each velocity, then reflexes off at each)."""
    an = analyze(sub, plant=plant)
    metrics = an.metrics[:V]
    angle = sub.angle_deg.detach().to("cpu", torch.float64).numpy()
    n_steps = sub.n_steps.cpu().numpy()
    max_angle = [float(angle[b, :n_steps[b]].max()) for b in range(V)]
    usable = [not (m.saturated or m.left_joint_range or m.stalled or m.clonus) for m in metrics]
    v = np.array([m.velocity_deg_s for m in metrics])
    fast, slow = int(np.argmax(v)), int(np.argmin(v))
    reasons = []
    nan = float("nan")

    def at_fastest(name: str) -> float:
        return float(getattr(metrics[fast], name)) if usable[fast] else nan

    catch = at_fastest("onset_angle_deg")
    if not usable[fast]:
        reasons.append(f"fastest stretch ({v[fast]:g} deg/s) {_metric_reason(metrics[fast])}")
    elif math.isnan(catch):
        reasons.append(f"no catch: no reflex at the fastest velocity ({v[fast]:g} deg/s)")
    r2 = max_angle[slow]
    peaks = np.array([m.peak_reflex_torque_nm if ok else nan for m, ok in zip(metrics, usable)])
    slope, _, r = linear_fit(v, peaks)
    n_vd = int(np.isfinite(peaks).sum())
    if n_vd < 3:  # two points always give r = ±1: not evidence of anything
        r = nan
    if n_vd < 2:
        reasons.append(f"velocity dependence needs ≥ 2 usable velocities, {n_vd} left")
    clinical = dict(catch_angle_deg=catch, passive_range_deg=r2, tardieu_difference_deg=r2 - catch,
                    reflex_stiffness_fastest_nm_per_deg=at_fastest("reflex_stiffness_nm_per_deg"),
                    peak_reflex_torque_fastest_nm=at_fastest("peak_reflex_torque_nm"),
                    velocity_dependence_nm_per_deg_s=slope, velocity_dependence_pearson_r=r,
                    velocity_dependence_n=n_vd, any_saturated=any(m.saturated for m in metrics),
                    any_left_joint_range=any(m.left_joint_range for m in metrics),
                    clinical_reason="; ".join(reasons))
    rows = []
    for b, m in enumerate(metrics):
        row = {"patient_id": patient_id, "velocity_deg_s": float(m.velocity_deg_s), "max_angle_deg": max_angle[b],
               "metric_reason": _metric_reason(m)}
        row.update({name: getattr(m, name) for name, _ in TRIAL_METRICS})
        row.update(clinical)
        rows.append(row)
    series = []
    if stride:
        time = sub.time_s.detach().to("cpu", torch.float64).numpy()
        torque = sub.resistance_torque_nm.detach().to("cpu", torch.float64).numpy()
        exc = sub.excitation.detach().to("cpu", torch.float64).numpy()  # (B, T, M)
        ids = [sub.muscle_names.index(mu) for mu in sub.reflex_muscles]
        for b, m in enumerate(metrics):
            keep = slice(0, int(n_steps[b]), stride)
            _, ts = an.reflex_torque_series(b)
            k = np.arange(int(n_steps[b]))[keep]
            s = {"patient_id": np.full(k.size, patient_id, dtype=np.int64),
                 "velocity_deg_s": np.full(k.size, float(m.velocity_deg_s)), "time_s": time[b, keep],
                 "angle_deg": angle[b, keep], "resistance_torque_nm": torque[b, keep], "reflex_torque_nm": ts[keep]}
            for name, i in zip(sub.reflex_muscles, ids):
                s[f"excitation_{name}"] = exc[b, keep, i]
            series.append(s)
    return rows, series
