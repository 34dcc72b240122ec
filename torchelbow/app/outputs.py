"""Files written by a stretch run (see :func:`write_outputs`).

* ``summary.csv`` — one row per trial: the protocol ``profile``, the ``trajectory_source``
  (``recorded:<file>``, ``smooth ramp``, ``step ramp``, ``user``), the parameter set, the velocity and
  every :class:`~torchelbow.experiment.analysis.TrialMetrics` field (units in the column names;
  ``nan`` = not defined, e.g. no reflex). A trial whose numbers would mislead (the robot saturated,
  the stretch stalled, clonus, the joint range left) has its reflex metrics *empty* and says why in
  ``reason``. Per-muscle parameters, if they differ, are ``;``-joined.
* ``timeseries.parquet`` — the full time series, long format, one row per valid step of each trial
  (steps after a trial's end are not written), one row group per trial. Columns: ``trial`` (the
  summary's ``trial``), ``time_s``, ``on_ramp``, ``angle_deg`` (clinical, 180 = extended),
  ``reference_angle_deg``, ``velocity_deg_s`` (+ = extension), ``exo_torque_nm`` (robot torque on
  the joint, MuJoCo sign: + towards flexion), ``resistance_torque_nm`` (``-exo_torque_nm``, + opposes
  extension), ``feedforward_torque_nm`` / ``feedback_torque_nm`` (the robot's passive-torque
  feed-forward and its PID part, + opposes extension; they sum to the resistance torque),
  ``on_stretch`` (the stretch movement up to its first maximum angle), ``elastic_torque_nm``
  (``T_e(theta)``), ``reflex_torque_nm`` (``T_s`` of :func:`torchelbow.experiment.analysis.reflex_torque`
  at every step; meaningful where ``on_ramp``), and per muscle ``<m>_length_m``,
  ``<m>_velocity_m_s`` (+ = lengthening), ``<m>_force_n`` (tension, + = pulling, i.e. ``-``MuJoCo's
  ``actuator_force``), ``<m>_excitation``, ``<m>_activation``.
* ``velocity_dependence.csv`` — per parameter set, slope (per °/s), intercept and Pearson r of each
  metric against velocity (:func:`~torchelbow.experiment.analysis.velocity_dependence`).
* ``viscous.csv`` — the viscous estimate ``T_v`` per velocity.
* ``summary.txt`` — the summary table as text (what the CLI prints).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from torchelbow.experiment.analysis import METRICS, StretchAnalysis, preset_gain_threshold

__all__ = [
    "SUMMARY_COLUMNS",
    "summary_rows",
    "write_summary_csv",
    "write_timeseries",
    "write_velocity_dependence",
    "write_viscous",
    "format_summary_table",
    "format_pivot",
    "format_report",
    "write_outputs",
    "read_csv_rows",
]

SUMMARY_COLUMNS: tuple[str, ...] = (
    "trial", "label", "profile", "trajectory_source", "model", "gain_length", "gain_velocity", "gain_force", "threshold_length",
    "threshold_velocity", "threshold_force", "velocity_deg_s", "reflex_off", "peak_reflex_torque_nm",
    "angle_at_peak_deg", "time_at_peak_s", "onset_angle_deg", "onset_time_s", "reflex_stiffness_nm_per_deg",
    "end_reflex_torque_nm", "shape_after_peak", "reason", "saturated", "left_joint_range", "stalled", "clonus",
    "peak_resistance_torque_nm",
    "max_abs_exo_torque_nm", "viscous_torque_nm", "n_ramp_samples")


def _cell(v) -> str:
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, tuple | list):
        return ";".join(_cell(x) for x in v)
    if isinstance(v, float | np.floating):
        return "nan" if not math.isfinite(v) else format(float(v), ".10g")
    return str(v)


def summary_rows(an: StretchAnalysis) -> list[dict[str, object]]:
    """One dict per trial, keys :data:`SUMMARY_COLUMNS`; the reflex metrics of a trial with a
    ``reason`` are empty cells (not ``nan``): they are not numbers to read."""
    rows = []
    for m in an.metrics:
        d = {**m.as_dict(), "profile": an.result.profile}
        row = {k: d[k] for k in SUMMARY_COLUMNS}
        if m.reason:
            for k in METRICS + ("time_at_peak_s", "onset_time_s"):
                row[k] = ""
        rows.append(row)
    return rows


def _write_csv(path: Path, rows: Sequence[dict[str, object]], columns: Sequence[str] | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = list(columns or (rows[0].keys() if rows else []))
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow([_cell(r.get(c, "")) for c in columns])
    return path


def read_csv_rows(path: Path) -> list[dict[str, str]]:
    """Rows of a CSV written here, as strings (for tests and quick checks)."""
    with Path(path).open(newline="") as fh:
        return list(csv.DictReader(fh))


def write_summary_csv(an: StretchAnalysis, path: Path) -> Path:
    return _write_csv(path, summary_rows(an), SUMMARY_COLUMNS)


def write_velocity_dependence(an: StretchAnalysis, path: Path) -> Path:
    return _write_csv(path, an.velocity_dependence)


def write_viscous(an: StretchAnalysis, path: Path) -> Path:
    rows = [dict(velocity_deg_s=e.velocity_deg_s, viscous_torque_nm=e.viscous_torque_nm,
                 viscous_damping_nm_s_per_rad=e.viscous_damping_nm_s_per_rad,
                 trial="" if e.trial is None else e.trial) for e in an.viscous]
    return _write_csv(path, rows, ["velocity_deg_s", "viscous_torque_nm", "viscous_damping_nm_s_per_rad", "trial"])


def _np(x) -> np.ndarray:
    return x.detach().cpu().double().numpy() if x.is_floating_point() else x.detach().cpu().numpy()


def write_timeseries(an: StretchAnalysis, path: Path, *, compression: str = "zstd",
                     on_trial: Callable[[int], None] | None = None) -> Path:
    """Write the long-format time series (see the module docstring) to a Parquet file;
    ``on_trial(b)`` is called after each trial's row group (progress)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    r = an.result
    rec = r.record
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(r.muscle_names)
    t_all, ang_all, ref_all = _np(r.time_s), _np(r.angle_deg), _np(r.reference_deg)
    vel_all, exo_all, ramp_all = _np(r.velocity_deg_s), _np(rec.motor_torque), _np(r.on_ramp).astype(bool)
    ff_all, fb_all, stretch_all = _np(r.feedforward_torque_nm), _np(r.feedback_torque_nm), _np(r.stretch_mask)
    per_muscle = {"length_m": _np(rec.muscle_length), "velocity_m_s": _np(rec.muscle_velocity),
                  "force_n": -_np(rec.muscle_force), "excitation": _np(r.excitation), "activation": _np(rec.act)}
    writer = None
    meta = {"description": "torchelbow stretch time series; see torchelbow.app.outputs for column definitions",
            "muscles": ",".join(names), "force_sign": "tension, positive = pulling (-MuJoCo actuator_force)",
            "angle": "clinical elbow angle, 180 deg = full extension",
            "torque_sign": "exo_torque_nm: MuJoCo sign (+ towards flexion); "
                           "resistance/feedforward/feedback/reflex/elastic: + opposes extension",
            "profile": str(r.profile),
            "reflex_torque_definition": str(an.settings.get("reflex_torque_definition", ""))}
    try:
        for b in range(len(r.trials)):
            n = int(r.n_steps[b])
            ts = an.reflex_torque_nm[b, :n]
            cols: dict[str, np.ndarray] = {
                "trial": np.full(n, b, dtype=np.int32), "time_s": t_all[b, :n], "on_ramp": ramp_all[b, :n],
                "on_stretch": stretch_all[b, :n].astype(bool),
                "angle_deg": ang_all[b, :n], "reference_angle_deg": ref_all[b, :n], "velocity_deg_s": vel_all[b, :n],
                "exo_torque_nm": exo_all[b, :n], "resistance_torque_nm": -exo_all[b, :n],
                "feedforward_torque_nm": ff_all[b, :n], "feedback_torque_nm": fb_all[b, :n],
                "elastic_torque_nm": an.baseline(ang_all[b, :n]), "reflex_torque_nm": ts}
            for k, name in enumerate(names):
                for suffix, arr in per_muscle.items():
                    cols[f"{name}_{suffix}"] = arr[b, :n, k]
            table = pa.table(cols)
            if writer is None:
                schema = table.schema.with_metadata({k.encode(): v.encode() for k, v in meta.items()})
                flags = ("trial", "on_ramp", "on_stretch")
                # float columns: byte-stream split and no dictionary (their values are nearly all distinct,
                # so a dictionary is built and dropped per column chunk; the paper's 144 trials: 1.4 -> 0.8 s
                # to write, 76 -> 51 MB, values unchanged)
                writer = pq.ParquetWriter(path, schema, compression=compression, use_dictionary=list(flags),
                                          use_byte_stream_split=[c for c in cols if c not in flags])
            writer.write_table(table.cast(writer.schema))
            if on_trial is not None:
                on_trial(b)
    finally:
        if writer is not None:
            writer.close()
    return path


# ---------------------------------------------------------------------------------------------- tables
def _f(v, fmt: str = ".2f", width: int = 7) -> str:
    if isinstance(v, tuple):
        s = "/".join(format(x, "g") for x in v)
    elif isinstance(v, float) and not math.isfinite(v):
        s = "–"
    else:
        s = format(v, fmt)
    return s.rjust(width)


def _set_label(m) -> str:
    g, lam = preset_gain_threshold(m)
    if m.model == "none":
        return "none"
    if m.model in ("length", "velocity", "force", "hybrid"):
        return f"{m.model} G={_f(g, 'g', 0)} λ={_f(lam, 'g', 0)}"
    return (f"{m.model} Gl={_f(m.gain_length, 'g', 0)} Gv={_f(m.gain_velocity, 'g', 0)} "
            f"Gf={_f(m.gain_force, 'g', 0)} λl={_f(m.threshold_length, 'g', 0)} "
            f"λv={_f(m.threshold_velocity, 'g', 0)} λf={_f(m.threshold_force, 'g', 0)}")


def format_summary_table(an: StretchAnalysis) -> str:
    """One line per trial: set, velocity, peak T_s, its angle, onset, stiffness, shape, flags."""
    sets = [_set_label(m) for m in an.metrics]
    w = max(12, *(len(s) for s in sets))
    head = (f"{'parameter set'.ljust(w)} {'v °/s':>6} {'peak':>7} {'@θ':>7} {'onset':>7} {'k':>7} "
            f"{'T_end':>7} {'shape':<8} flags")
    units = f"{''.ljust(w)} {'':>6} {'N·m':>7} {'deg':>7} {'deg':>7} {'N·m/°':>7} {'N·m':>7}"
    lines = [head, units, "-" * len(head)]
    for s, m in zip(sets, an.metrics):
        flags = ",".join(f for f, on in (("saturated", m.saturated), ("stalled", m.stalled), ("clonus", m.clonus),
                                         ("left-range", m.left_joint_range)) if on)
        lines.append(f"{s.ljust(w)} {m.velocity_deg_s:>6g} {_f(m.peak_reflex_torque_nm)} "
                     f"{_f(m.angle_at_peak_deg, '.1f')} {_f(m.onset_angle_deg, '.1f')} "
                     f"{_f(m.reflex_stiffness_nm_per_deg, '.3f')} {_f(m.end_reflex_torque_nm)} "
                     f"{m.shape_after_peak:<8} {flags}")
    if any(m.reason for m in an.metrics):
        lines.append(EMPTY_NOTE)
    return "\n".join(lines)


EMPTY_NOTE = ("– = not reported: the trial saturated the robot, stalled, showed clonus or left the joint range "
              "(the 'reason' column of summary.csv); such trials are left out of velocity_dependence.csv")


def format_pivot(an: StretchAnalysis, metric: str, fmt: str = ".2f", title: str | None = None) -> str:
    """Parameter sets (rows) × velocities (columns) of one metric; ``*`` marks a saturated robot."""
    vs = sorted({m.velocity_deg_s for m in an.metrics})
    rows: dict[str, dict[float, object]] = {}
    for m in an.metrics:
        rows.setdefault(_set_label(m), {})[m.velocity_deg_s] = m
    w = max(12, *(len(s) for s in rows))
    cw = 8
    lines = [title or metric, f"{'parameter set'.ljust(w)} " + " ".join(f"{v:g}".rjust(cw) for v in vs)]
    lines.append("-" * len(lines[-1]))
    for label, by_v in rows.items():
        cells = []
        for v in vs:
            m = by_v.get(v)
            if m is None:
                cells.append("".rjust(cw))
                continue
            val = getattr(m, metric)
            s = (val[:7] if isinstance(val, str) else _f(val, fmt, 0)) + ("*" if m.saturated else " ")
            cells.append(s.rjust(cw))
        lines.append(f"{label.ljust(w)} " + " ".join(cells))
    return "\n".join(lines)


def format_report(an: StretchAnalysis, *, compact: bool | None = None, header: bool = True) -> str:
    """The text printed by the CLI: the per-trial table (or, for many trials, pivots of peak
    torque, onset angle, stiffness and shape by velocity), the viscous estimate and the settings."""
    if compact is None:
        compact = len(an.metrics) > 40
    parts = [f"Protocol profile: {an.result.profile}"] if header else []
    if compact:
        parts += [format_pivot(an, "peak_reflex_torque_nm", ".2f", "Peak reflex torque T_s [N·m] by velocity [°/s] "
                                                                   "(* = robot saturated, – = not reported)"),
                  format_pivot(an, "onset_angle_deg", ".1f", "Reflex onset (catch) angle [deg] by velocity [°/s]"),
                  format_pivot(an, "reflex_stiffness_nm_per_deg", ".3f",
                               "Reflex stiffness [N·m/deg] by velocity [°/s]"),
                  format_pivot(an, "shape_after_peak", "", "Shape after the peak by velocity [°/s]")]
    else:
        parts.append(format_summary_table(an))
    if compact and any(m.reason for m in an.metrics):
        parts.append(EMPTY_NOTE)
    s = an.settings
    visc = ", ".join(f"{e.velocity_deg_s:g}: {e.viscous_torque_nm:.3f}" for e in an.viscous)
    parts.append(f"Viscous torque T_v [N·m] by velocity [°/s] (relative to {s['baseline_velocity_deg_s']:g} °/s): "
                 f"{visc or 'no reflexes-off trials'}; fitted damping "
                 f"{s['viscous_damping_nm_s_per_rad']:.4f} N·m·s/rad")
    if s.get("reflex_torque_definition") == "reflex-off difference":
        definition = ("T_s = T_fb - T_fb,off (the robot's feedback torque minus that of the same run with reflexes "
                      "off, docs/physics.md §5.2)")
    else:
        definition = (f"T_s = T_total - T_e(θ){' - T_v' if s['subtract_viscous'] else ''}"
                      f"{' - T_i' if s['subtract_inertial'] else ''}")
    parts.append(f"{definition}; onset at {s['onset_fraction']:g} × peak, "
                 f"reflex when peak ≥ {s['min_reflex_torque_nm']:g} N·m")
    return "\n\n".join(parts)


def write_outputs(an: StretchAnalysis, out_dir: Path, *, extra: dict[str, object] | None = None) -> dict[str, Path]:
    """Write summary.csv, velocity_dependence.csv, viscous.csv, summary.txt and analysis.json
    (settings + ``extra``) into ``out_dir``; returns the paths by name. ``timeseries.parquet`` is
    :func:`write_timeseries` (the runs write it on a thread of its own, beside the figures)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"summary": write_summary_csv(an, out_dir / "summary.csv"),
             "velocity_dependence": write_velocity_dependence(an, out_dir / "velocity_dependence.csv"),
             "viscous": write_viscous(an, out_dir / "viscous.csv")}
    txt = out_dir / "summary.txt"
    txt.write_text(f"Protocol profile: {an.result.profile}\n\n" + format_summary_table(an) + "\n\n"
                   + format_report(an, compact=True, header=False) + "\n")
    files["summary_table"] = txt
    info = {"settings": an.settings, "metrics": list(METRICS), **(extra or {})}
    js = out_dir / "analysis.json"
    js.write_text(json.dumps(_clean(info), indent=2, default=_json_default, allow_nan=False) + "\n")
    files["analysis"] = js
    return files


def _clean(o):
    """Non-finite floats → None (valid JSON), recursively."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, float | np.floating):
        return float(o) if math.isfinite(o) else None
    return o


def _json_default(o):
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)
