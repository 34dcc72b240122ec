"""Honest comparison of a learned reflex with the equation reflex it stands in for (issue 15).

What is compared, per trial (both runs share the protocol, the trajectory and the time grid):

* the **reflex torque** ``T_s`` — THE definition, :func:`torchelbow.experiment.analysis.reflex_torque`
  with the terms :func:`~torchelbow.experiment.analysis.reflex_torque_terms` computes from
  reflexes-off runs of the same protocol (:func:`passive_analysis`; ``T_total - T_e(θ) - T_v - T_i``
  under the protocol's default "decomposition") — on the equation run's ramp; ``reflex_rel_err`` = RMSE(``T_s,nn - T_s,eq``) / ``max T_s,eq``;
* the **reflex excitation** of the reflex muscles (what the law sent, after the loop's clip) on the
  ramp; ``excitation_rel_err`` = RMSE over steps and muscles / its peak in the equation run.

The passive, viscous and inertial torques both runs share are *not* in either error (a 0.3 N·m
reflex inside a 4 N·m resistance torque is judged as a 0.3 N·m reflex).

A trial whose equation reflex peak is below ``SMALL_REFLEX_NM`` (0.5 N·m) is reported in absolute
terms only (N·m, excitation units), since a ratio to a near-zero peak means nothing. A trial in
which either run hit the robot's torque limit, or left the joint range, is *counted apart*
(``n_saturated`` / ``n_out_of_range``) and never enters an error: clamped traces cannot differ.
A split's ``reflex_rel_err`` is the **worst** over its remaining trials (``..._mean`` beside it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields, replace
from typing import Any

import numpy as np
import torch

from torchelbow.experiment.analysis import ReflexTorqueTerms, reflex_torque as _reflex_torque, reflex_torque_terms
from torchelbow.experiment.protocol import StretchProtocol, StretchResult, Trial, run_stretch
from torchelbow.control.reflex import spasticity_preset

__all__ = ["SMALL_REFLEX_NM", "passive_analysis", "reflex_torque", "reflex_excitation", "compare_trial",
           "summarise_split", "slice_result", "worst_finite", "reflex_torque_all"]

#: below this equation reflex peak (N·m) a trial's errors are reported in absolute terms only
SMALL_REFLEX_NM = 0.5


def passive_analysis(protocol: StretchProtocol, velocities_deg_s: Sequence[float], plant) -> ReflexTorqueTerms:
    """The reflex-torque terms (:func:`~torchelbow.experiment.analysis.reflex_torque_terms`) of
    reflexes-off runs at ``velocities_deg_s`` (one batch): they define ``T_s`` for any run of the
    same protocol and trajectory at those velocities (the reflex timing does not matter: no reflex)."""
    trials = [Trial(spasticity_preset("none"), float(v), "reflex-off") for v in sorted(set(velocities_deg_s))]
    with torch.no_grad():
        off = run_stretch(trials, protocol, plant=plant)
    return reflex_torque_terms(off, plant=plant)[0]


def reflex_torque_all(terms: ReflexTorqueTerms, result: StretchResult) -> np.ndarray:
    """(B, T) ``T_s`` of every trial of ``result`` at every step (float64 numpy)."""
    with torch.no_grad():
        return _reflex_torque(result, terms).detach().to("cpu", torch.float64).numpy()


def reflex_torque(terms: ReflexTorqueTerms, result: StretchResult, b: int) -> np.ndarray:
    """``T_s`` (T_b,) of trial ``b`` of ``result`` at its valid steps."""
    return reflex_torque_all(terms, result)[b, : int(result.n_steps[b])]


def reflex_excitation(result: StretchResult, b: int) -> np.ndarray:
    """(T_b, R) excitation of the reflex muscles of trial ``b`` (valid steps)."""
    cols = [result.muscle_names.index(m) for m in result.reflex_muscles]
    n = int(result.n_steps[b])
    return result.excitation[b, :n][:, cols].detach().to("cpu", torch.float64).numpy()


def _out_of_range(result: StretchResult, b: int) -> tuple[bool, bool]:
    return bool(result.saturated[b]), bool(result.record.left_joint_range[b])


def compare_trial(terms: ReflexTorqueTerms, eq: StretchResult, nn: StretchResult, b: int,
                  ts_eq: np.ndarray | None = None, ts_nn: np.ndarray | None = None) -> dict[str, Any]:
    """Errors of trial ``b`` of ``nn`` against the same trial of ``eq`` (see the module docstring).
    ``ts_eq``/``ts_nn``: the runs' (B, T) ``T_s`` if already computed (:func:`reflex_torque_all`)."""
    n = min(int(eq.n_steps[b]), int(nn.n_steps[b]))
    ramp = eq.on_ramp[b, :n].cpu().numpy()
    ts_eq = reflex_torque_all(terms, eq) if ts_eq is None else ts_eq
    ts_nn = reflex_torque_all(terms, nn) if ts_nn is None else ts_nn
    ts_eq, ts_nn = ts_eq[b, :n][ramp], ts_nn[b, :n][ramp]
    ex_eq, ex_nn = reflex_excitation(eq, b)[:n][ramp], reflex_excitation(nn, b)[:n][ramp]
    sat_eq, left_eq = _out_of_range(eq, b)
    sat_nn, left_nn = _out_of_range(nn, b)
    peak = float(ts_eq.max()) if ts_eq.size else float("nan")
    ex_peak = float(ex_eq.max()) if ex_eq.size else float("nan")
    rmse = float(np.sqrt(np.mean((ts_nn - ts_eq) ** 2)))
    ex_rmse = float(np.sqrt(np.mean((ex_nn - ex_eq) ** 2)))
    small = not peak >= SMALL_REFLEX_NM
    return {"reflex_peak_nm": peak, "reflex_peak_nn_nm": float(ts_nn.max()) if ts_nn.size else float("nan"),
            "reflex_rmse_nm": rmse, "excitation_peak": ex_peak, "excitation_rmse": ex_rmse,
            "reflex_rel_err": None if small else rmse / peak,
            "excitation_rel_err": None if small or not ex_peak > 0 else ex_rmse / ex_peak,
            "small_reflex": small, "saturated": sat_eq or sat_nn, "out_of_range": left_eq or left_nn,
            "saturated_eq": sat_eq, "saturated_nn": sat_nn, "left_range_eq": left_eq, "left_range_nn": left_nn,
            "n_ramp_samples": int(ramp.sum())}


def _worst(values: list[float]) -> float | None:
    return max(values) if values else None


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def summarise_split(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One split's numbers: worst (and mean) relative errors over the trials that neither saturated
    nor left the joint range and whose reflex peak is ≥ 0.5 N·m; the small-reflex trials' worst
    absolute errors; the counts of each kind. ``None`` where a split has no such trial."""
    usable = [r for r in rows if not (r["saturated"] or r["out_of_range"])]
    rel = [r for r in usable if not r["small_reflex"]]
    small = [r for r in usable if r["small_reflex"]]
    return {"reflex_rel_err": _worst([r["reflex_rel_err"] for r in rel]),
            "excitation_rel_err": _worst([r["excitation_rel_err"] for r in rel if r["excitation_rel_err"] is not None]),
            "reflex_rel_err_mean": _mean([r["reflex_rel_err"] for r in rel]),
            "n_trials": len(rows), "n_saturated": sum(int(r["saturated"]) for r in rows),
            "n_out_of_range": sum(int(r["out_of_range"] and not r["saturated"]) for r in rows),
            "n_rel": len(rel), "n_small_reflex": len(small),
            "small_reflex_abs_err_nm": _worst([r["reflex_rmse_nm"] for r in small]),
            "small_excitation_abs_err": _worst([r["excitation_rmse"] for r in small])}


def worst_finite(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return max(vals) if vals else None


def slice_result(result: StretchResult, start: int, stop: int) -> StretchResult:
    """Trials ``start:stop`` of a result: every per-trial field of the result and of its record
    (tensors and lists whose first dimension is the batch) sliced, the rest shared."""
    B = len(result.trials)

    def cut(obj):
        out = {}
        for f in fields(obj):
            v = getattr(obj, f.name)
            if isinstance(v, torch.Tensor) and v.ndim >= 1 and v.shape[0] == B:
                out[f.name] = v[start:stop]
            elif isinstance(v, list) and len(v) == B:
                out[f.name] = v[start:stop]
        return out

    return replace(result, **cut(result), record=replace(result.record, **cut(result.record)))
