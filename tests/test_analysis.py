"""Stretch analysis: metric definitions on synthetic curves, and the analysis of short real runs."""

from __future__ import annotations

import math

import numpy as np
import torch
import pytest

from torchelbow.experiment.analysis import (
    METRICS,
    PassiveBaseline,
    analyze,
    is_reflex_off,
    linear_fit,
    load_mcpherson_reference,
    reference_rmse,
    reflex_metrics,
    velocity_dependence,
)
from torchelbow.sim.plant import ElbowPlant
from torchelbow.experiment.protocol import StretchProtocol, Trial, grid_trials, run_stretch
from torchelbow.control.reflex import ReflexParams, spasticity_preset
from torchelbow.control.robot import RobotGains
from torchelbow.control.trajectory import RecordedTrajectory

SHORT = StretchProtocol(start_deg=80.0, end_deg=120.0, hold_before_s=0.1, hold_after_s=0.1)
SETS = [spasticity_preset("none"), spasticity_preset("hybrid", 2.0), spasticity_preset("length", 2.0)]
VELOCITIES = [60.0, 90.0]


# ---------------------------------------------------------------------------------------------- synthetic
def _ramp(slope=0.2, onset=100.0, top=140.0, after=None):
    """T_s = 0 before ``onset``, rising linearly with ``slope`` N·m/deg to ``top``, then ``after(a)``."""
    a = np.linspace(80.0, 160.0, 801)
    ts = np.clip(slope * (a - onset), 0.0, None)
    peak = slope * (top - onset)
    ts = np.where(a > top, peak if after is None else after(a), ts)
    return a, ts, peak


def test_linear_ramp_stiffness_onset_and_plateau_are_recovered():
    a, ts, peak = _ramp()
    m = reflex_metrics(a, ts, a / 10.0)
    assert m["peak_reflex_torque_nm"] == pytest.approx(peak)
    assert m["angle_at_peak_deg"] == pytest.approx(140.0)
    # first sample where T_s ≥ 0.1 * 8 N·m: 100 + 0.8/0.2 = 104°
    assert m["onset_angle_deg"] == pytest.approx(104.0, abs=0.1 + 1e-9)
    assert m["onset_time_s"] == pytest.approx(m["onset_angle_deg"] / 10.0)
    assert m["reflex_stiffness_nm_per_deg"] == pytest.approx(0.2, rel=1e-9)
    assert m["shape_after_peak"] == "plateau"
    assert m["end_reflex_torque_nm"] == pytest.approx(peak)


@pytest.mark.parametrize("after, top, shape", [
    (lambda a: 8.0 - 0.2 * (a - 140.0), 140.0, "decline"),  # falls to 4 N·m = 50 % of the peak
    (lambda a: 8.0 - 0.01 * (a - 140.0), 140.0, "plateau"),  # stays ≥ 90 %
    (None, 159.0, "rising"),  # peak within the last 2° of the ramp
])
def test_shape_after_peak(after, top, shape):
    a, ts, _ = _ramp(top=top, after=after)
    assert reflex_metrics(a, ts)["shape_after_peak"] == shape


def test_no_reflex_below_min_torque():
    a = np.linspace(80.0, 160.0, 100)
    m = reflex_metrics(a, np.full_like(a, 0.05), min_reflex_torque_nm=0.1)
    assert m["shape_after_peak"] == "none"
    assert math.isnan(m["onset_angle_deg"]) and math.isnan(m["reflex_stiffness_nm_per_deg"])
    assert math.isnan(m["angle_at_peak_deg"])
    assert m["peak_reflex_torque_nm"] == pytest.approx(0.05)


def test_onset_fraction_and_short_rise():
    a = np.array([80.0, 81.0, 82.0, 83.0])
    ts = np.array([0.0, 0.0, 5.0, 5.0])
    m = reflex_metrics(a, ts, onset_fraction=0.5)
    assert m["onset_angle_deg"] == 82.0 and m["angle_at_peak_deg"] == 82.0
    assert math.isnan(m["reflex_stiffness_nm_per_deg"])  # fewer than 3 samples onset → peak
    with pytest.raises(ValueError, match="onset_fraction"):
        reflex_metrics(a, ts, onset_fraction=0.0)


def test_linear_fit_edge_cases():
    assert linear_fit([1, 2, 3], [2, 4, 6]) == pytest.approx((2.0, 0.0, 1.0))
    assert all(math.isnan(x) for x in linear_fit([1.0], [1.0]))
    assert all(math.isnan(x) for x in linear_fit([1.0, np.nan], [1.0, 2.0]))
    slope, _, r = linear_fit([1, 2, 3], [5, 5, 5])
    assert slope == 0.0 and math.isnan(r)


def test_passive_baseline_interpolates_sorted_and_clamps():
    bl = PassiveBaseline.from_samples([3.0, 1.0, 2.0], [30.0, 10.0, 20.0], 10.0)
    assert np.all(np.diff(bl.angle_deg) > 0)
    assert bl([1.5, 0.0, 5.0]) == pytest.approx([15.0, 10.0, 30.0])
    with pytest.raises(ValueError):
        PassiveBaseline.from_samples([1.0, np.nan], [1.0, 2.0], 10.0)


def test_mcpherson_reference_and_rmse():
    a, t = load_mcpherson_reference()
    assert a.size >= 20 and np.all(np.diff(a) >= 0) and np.isfinite(t).all()
    assert 60.0 < a.min() < a.max() < 160.0
    rmse, n = reference_rmse(a[::-1], t[::-1], a, t)  # unsorted simulation samples are sorted first
    assert rmse == pytest.approx(0.0, abs=1e-12) and n == a.size
    inside = a >= 80.0  # a simulation starting at 80°: only the reference angles inside its range count
    rmse, n = reference_rmse(a[inside], t[inside] + 1.0, a, t)
    assert rmse == pytest.approx(1.0, abs=1e-12)
    assert n == int(inside.sum()) < a.size


# ---------------------------------------------------------------------------------------------- real runs
@pytest.fixture(scope="module")
def plant():
    return ElbowPlant(gravity=False)


@pytest.fixture(scope="module")
def sweep(plant):
    result = run_stretch(grid_trials(SETS, VELOCITIES), SHORT, plant=plant)
    return result, analyze(result, plant=plant)


def _index(an, model, v):
    return [m.trial for m in an.metrics if m.model == model and m.velocity_deg_s == v][0]


def test_reflex_torque_is_zero_for_reflexes_off_trials(sweep):
    result, an = sweep
    for v in VELOCITIES:
        b = _index(an, "none", v)
        # measured: 2e-16 (the baseline itself) and 1.8e-4 N·m (90 °/s: tracking differences)
        assert np.abs(an.ramp_reflex_torque_nm[b]).max() < 5e-3
        assert an.metrics[b].shape_after_peak == "none" and math.isnan(an.metrics[b].onset_angle_deg)
    assert an.baseline.trial == _index(an, "none", 60.0)


def test_plain_definition_keeps_viscous_and_inertial_torque(sweep, plant):
    result, _ = sweep
    plain = analyze(result, subtract_inertial=False, subtract_viscous=False, plant=plant)
    assert np.abs(plain.ramp_reflex_torque_nm[_index(plain, "none", 60.0)]).max() == 0.0
    # at 90 °/s the ramp-start acceleration and the extra velocity show up in T_total - T_e
    assert np.abs(plain.ramp_reflex_torque_nm[_index(plain, "none", 90.0)]).max() > 0.2


def test_viscous_estimate_recovers_the_joint_damping(sweep, plant):
    _, an = sweep
    assert [e.velocity_deg_s for e in an.viscous] == VELOCITIES
    assert an.viscous[0].viscous_torque_nm == pytest.approx(0.0, abs=1e-12)
    # T_v(90) - T_v(60) = b * 30 °/s; the joint damping is 0.5 N·m·s/rad (passive muscle force has no
    # velocity dependence in MuJoCo's model; measured 0.503)
    assert an.settings["viscous_damping_nm_s_per_rad"] == pytest.approx(plant.damping, rel=0.02)
    assert an.viscous[1].viscous_torque_nm == pytest.approx(plant.damping * math.radians(30.0), rel=0.02)


def test_onset_before_peak_and_metrics_finite_for_reflex_trials(sweep):
    _, an = sweep
    for m in an.metrics:
        if m.reflex_off:
            continue
        assert m.peak_reflex_torque_nm > 1.0
        assert m.onset_time_s <= m.time_at_peak_s
        assert SHORT.start_deg - 1 <= m.onset_angle_deg <= m.angle_at_peak_deg
        assert math.isfinite(m.reflex_stiffness_nm_per_deg) and m.reflex_stiffness_nm_per_deg > 0
        assert m.shape_after_peak in ("rising", "plateau", "decline")
        assert not m.saturated


def test_hybrid_peak_increases_with_velocity_and_velocity_dependence(sweep):
    _, an = sweep
    slow, fast = (an.metrics[_index(an, "hybrid", v)] for v in VELOCITIES)
    assert fast.peak_reflex_torque_nm > slow.peak_reflex_torque_nm + 1.0
    # the length model's reflex starts later (its threshold is a length), the hybrid's velocity part early
    length = an.metrics[_index(an, "length", 60.0)]
    assert slow.onset_angle_deg < length.onset_angle_deg
    rows = {r["model"]: r for r in an.velocity_dependence}
    assert set(rows) == {"none", "hybrid", "length"}
    h = rows["hybrid"]
    expected = (fast.peak_reflex_torque_nm - slow.peak_reflex_torque_nm) / 30.0
    assert h["peak_reflex_torque_nm_slope_per_deg_s"] == pytest.approx(expected)
    # (two velocities: Pearson r is ±1 by construction and checks nothing; see the synthetic test below)
    assert math.isnan(rows["none"]["onset_angle_deg_slope_per_deg_s"])  # no finite points
    assert rows["none"]["onset_angle_deg_n"] == 0


def test_linear_fit_and_velocity_dependence_match_numpy_on_noisy_data():
    """Slope, intercept and Pearson r against numpy's own polyfit and corrcoef (independent
    implementations) on five noisy velocities, and NaN metrics left out of the fit."""
    from torchelbow.experiment.analysis import TrialMetrics

    rng = np.random.default_rng(7)
    v = np.array([10.0, 30.0, 50.0, 70.0, 90.0])
    peak = 0.05 * v + 1.0 + rng.normal(0.0, 0.4, v.size)
    slope, intercept, r = linear_fit(v, peak)
    ref_slope, ref_intercept = np.polyfit(v, peak, 1)
    assert slope == pytest.approx(ref_slope, rel=1e-12) and intercept == pytest.approx(ref_intercept, rel=1e-12)
    assert r == pytest.approx(np.corrcoef(v, peak)[0, 1], rel=1e-12) and 0.5 < r < 1.0
    base = dict(label="x", model="length", gain_length=1.0, gain_velocity=0.0, gain_force=0.0, threshold_length=0.1,
                threshold_velocity=0.0, threshold_force=0.0, reflex_off=False, angle_at_peak_deg=120.0,
                time_at_peak_s=1.0, onset_angle_deg=100.0, onset_time_s=0.5, reflex_stiffness_nm_per_deg=0.1,
                end_reflex_torque_nm=1.0, shape_after_peak="plateau", saturated=False, left_joint_range=False,
                stalled=False, clonus=False, reason="", peak_resistance_torque_nm=5.0, max_abs_exo_torque_nm=5.0,
                viscous_torque_nm=0.0, n_ramp_samples=10)
    rows = [TrialMetrics(trial=i, velocity_deg_s=float(v[i]), peak_reflex_torque_nm=float(peak[i]), **base)
            for i in range(v.size)]
    rows.append(TrialMetrics(trial=5, velocity_deg_s=110.0, peak_reflex_torque_nm=float("nan"),
                             **{**base, "saturated": True, "reason": "saturated"}))
    row = velocity_dependence(rows)[0]
    assert row["peak_reflex_torque_nm_slope_per_deg_s"] == pytest.approx(ref_slope, rel=1e-12)
    assert row["peak_reflex_torque_nm_pearson_r"] == pytest.approx(np.corrcoef(v, peak)[0, 1], rel=1e-12)
    assert row["peak_reflex_torque_nm_n"] == 5 and row["excluded_velocities_deg_s"] == "110"


def test_velocity_dependence_groups_by_parameter_set(sweep):
    _, an = sweep
    rows = velocity_dependence(an.metrics)
    assert len(rows) == len(SETS) and all(r["n_velocities"] == len(VELOCITIES) for r in rows)
    assert rows[1]["gain_length"] == 2.0 and rows[1]["threshold_length"] == 0.1  # exact, not float32-rounded


def test_missing_reflexes_off_trials_are_run(sweep, plant):
    result, an = sweep
    only = run_stretch(grid_trials([SETS[1]], VELOCITIES), SHORT, plant=plant)
    an2 = analyze(only, plant=plant)
    assert an2.settings["extra_reflex_off_runs"] == 2  # baseline at 60 °/s and T_v at 90 °/s
    assert an2.baseline.trial is None
    np.testing.assert_allclose(an2.baseline.torque_nm, an.baseline.torque_nm, atol=1e-12)
    b = _index(an, "hybrid", 90.0)
    assert an2.metrics[1].peak_reflex_torque_nm == pytest.approx(an.metrics[b].peak_reflex_torque_nm, abs=1e-9)


def test_recorded_trajectory_without_baseline_needs_the_trajectory(plant):
    traj = RecordedTrajectory((0.0, 0.1, 0.5, 0.6), (80.0, 80.0, 110.0, 110.0))
    res = run_stretch([Trial(spasticity_preset("length", 2.0), 75.0)], SHORT, plant=plant, trajectory=traj)
    with pytest.raises(ValueError, match="trajectory"):
        analyze(res, plant=plant)
    an = analyze(res, plant=plant, trajectory=traj)
    assert an.metrics[0].peak_reflex_torque_nm > 0.5 and an.settings["extra_reflex_off_runs"] == 1


def test_saturated_trial_has_empty_metrics_with_a_reason(plant):
    """Issue 12: a reflex torque the robot could not apply is no plain number: NaN metrics, a
    reason, out of the velocity-dependence fits; the series stay finite for plotting."""
    weak = StretchProtocol(start_deg=80.0, end_deg=120.0, hold_before_s=0.1, hold_after_s=0.1,
                           robot=RobotGains(torque_limit_nm=20.0))  # measured peaks: hybrid 17.7 / 28.1 N·m
    res = run_stretch(grid_trials([spasticity_preset("hybrid", 2.0), spasticity_preset("none")], [60.0, 90.0]),
                      weak, plant=plant)
    an = analyze(res, plant=plant)
    m = an.metrics[1]  # hybrid at 90 °/s
    assert m.saturated and m.max_abs_exo_torque_nm == pytest.approx(20.0)
    assert m.reason.startswith("saturated: the robot's feedback torque reached its 20 N·m limit")
    assert all(math.isnan(getattr(m, k)) for k in METRICS) and m.shape_after_peak == "excluded"
    slow = an.metrics[0]  # hybrid at 60 °/s: within the limit, reported
    assert not slow.saturated and slow.reason == "" and math.isfinite(slow.peak_reflex_torque_nm)
    row = an.velocity_dependence[0]
    assert row["excluded_velocities_deg_s"] == "90" and row["peak_reflex_torque_nm_n"] == 1
    for b in range(4):
        _, ts = an.reflex_torque_series(b)
        assert np.isfinite(ts).all()


def test_is_reflex_off():
    assert is_reflex_off(spasticity_preset("none"))
    assert is_reflex_off(ReflexParams(threshold_length=0.3, model="length"))
    assert not is_reflex_off(spasticity_preset("force", 1.0))


def test_mcpherson_comparison_is_made_at_90_deg_s_only(sweep):
    """Issue 11 item 3: without a 90 °/s trial there is no RMSE (None + reason), never one made at
    another velocity."""
    from dataclasses import replace as dc_replace

    from torchelbow.experiment.analysis import mcpherson_comparison, reference_rmse

    _, an = sweep
    c = mcpherson_comparison(an, gain=2.0, threshold=0.1)
    b = _index(an, "hybrid", 90.0)
    assert c.trial == b and c.reason == "" and c.n_points > 10
    # the same number from the public pieces: T_s on the stretch mask vs the reference points
    mask = an.result.stretch_mask[b].numpy()
    ref_a, ref_t = load_mcpherson_reference()
    assert c.rmse_nm == pytest.approx(reference_rmse(an.result.angle_deg[b].numpy()[mask],
                                                     an.reflex_torque_nm[b][mask], ref_a, ref_t)[0], rel=1e-12)
    only_60 = dc_replace(an, metrics=[m for m in an.metrics if m.velocity_deg_s == 60.0])
    c60 = mcpherson_comparison(only_60, gain=2.0, threshold=0.1)
    assert c60.rmse_nm is None and c60.trial is None
    assert "measured at 90 deg/s: no 90 deg/s trial (velocities 60); skipped" in c60.reason


@pytest.mark.parametrize("settings, match", [
    (dict(onset_fraction=0.0), r"onset_fraction must lie in \(0, 1\], got 0.0"),
    (dict(min_reflex_torque_nm=-1.0), r"min_reflex_torque_nm must lie in \[0, inf\) N·m"),
    (dict(plateau_fraction=1.5), r"plateau_fraction must lie in \(0, 1\]"),
    (dict(rising_window_deg=float("nan")), r"rising_window_deg must lie in"),
])
def test_analysis_settings_are_checked_without_simulating(settings, match):
    from torchelbow.experiment.analysis import check_analysis_settings

    with pytest.raises(ValueError, match=match):
        check_analysis_settings(**settings)


def test_stretch_mask_ends_at_the_first_maximum_angle(sweep):
    result, _ = sweep
    mask = result.stretch_mask
    for b in range(len(result.trials)):
        n = int(result.n_steps[b])
        angle = result.angle_deg[b, :n]
        k_max = int(torch.argmax(angle))
        idx = torch.nonzero(mask[b])[:, 0]
        assert int(idx[-1]) == k_max and bool(mask[b, int(idx[0]):k_max + 1].all())  # contiguous up to the max
        assert float(result.time_s[b, int(idx[0])]) >= SHORT.hold_before_s - 1e-12
