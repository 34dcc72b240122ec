"""Reference trajectories: ramp-and-hold, minimum-jerk, recorded samples (and their bad input)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from torchelbow.assets import RECORDED_VELOCITIES_DEG_S, robot_trajectory_path
from torchelbow.control.trajectory import (
    MinimumJerk,
    PerTrialTrajectory,
    RampAndHold,
    RecordedTrajectories,
    RecordedTrajectory,
    SmoothRampAndHold,
    TrajectoryError,
    check_speed_limit,
    default_accel_time_s,
    q_to_theta,
    theta_to_q,
)


def test_angle_conventions():
    assert theta_to_q(180.0) == 0.0
    assert q_to_theta(theta_to_q(80.0)) == pytest.approx(80.0)
    assert float(theta_to_q(torch.tensor(160.0))) == pytest.approx(0.349066, abs=1e-6)


def test_ramp_and_hold_shape():
    traj = RampAndHold(80.0, 160.0, (10.0, 80.0), hold_before_s=0.8, hold_after_s=0.5)
    assert traj.duration_s().tolist() == pytest.approx([0.8 + 8.0 + 0.5, 0.8 + 1.0 + 0.5])
    t = torch.tensor([0.5, 0.5], dtype=torch.float64)
    theta, dtheta = traj.reference(t)
    assert theta.tolist() == [80.0, 80.0] and dtheta.tolist() == [0.0, 0.0]
    theta, dtheta = traj.reference(torch.tensor([1.3, 1.3], dtype=torch.float64))
    assert theta.tolist() == pytest.approx([85.0, 120.0]) and dtheta.tolist() == [10.0, 80.0]
    theta, dtheta = traj.reference(torch.tensor([9.0, 2.0], dtype=torch.float64))
    assert theta.tolist() == pytest.approx([160.0, 160.0]) and dtheta.tolist() == [0.0, 0.0]


def test_minimum_jerk_endpoints_and_midpoint():
    traj = MinimumJerk(80.0, 160.0, 1.0, hold_before_s=0.2)
    theta, dtheta = traj.reference(torch.tensor([0.0, 0.7, 1.2, 2.0], dtype=torch.float64))
    assert theta.tolist() == pytest.approx([80.0, 120.0, 160.0, 160.0])
    assert dtheta[1].item() == pytest.approx(80.0 * 1.875)  # peak speed of a min-jerk move: 15/8 × mean


def test_recorded_interpolation():
    traj = RecordedTrajectory((0.0, 1.0, 2.0), (80.0, 100.0, 100.0))
    theta, dtheta = traj.reference(torch.tensor([0.5, 1.5, 3.0], dtype=torch.float64))
    assert theta.tolist() == pytest.approx([90.0, 100.0, 100.0])
    assert dtheta.tolist() == pytest.approx([20.0, 0.0, 0.0])


@pytest.mark.parametrize("kwargs, match", [
    (dict(start_deg=80, end_deg=160, velocity_deg_s=0.0), "velocity_deg_s must be > 0"),
    (dict(start_deg=80, end_deg=160, velocity_deg_s=-5.0), "velocity_deg_s must be > 0"),
    (dict(start_deg=80, end_deg=80, velocity_deg_s=10.0), "must differ"),
    (dict(start_deg=float("nan"), end_deg=160, velocity_deg_s=10.0), "start_deg must be finite"),
    (dict(start_deg=80, end_deg=160, velocity_deg_s=10.0, hold_before_s=-1), "hold_before_s must be"),
])
def test_bad_ramp(kwargs, match):
    with pytest.raises(TrajectoryError, match=match):
        RampAndHold(**kwargs)


@pytest.mark.parametrize("text, match", [
    ("time,angle\n0,80\n1,90\n", r"missing column\(s\) \['angle_deg', 'time_s'\]"),
    ("time_s,angle_deg\n0,80\n1,90\n0.5,100\n", "strictly increasing"),
    ("time_s,angle_deg\n0,80\n1,nan\n", "NaN"),
    ("time_s,angle_deg\n0,80\n1,abc\n", "line 3 is not numeric"),
    ("time_s,angle_deg\n0,80\n", "at least 2 samples"),
])
def test_bad_trajectory_csv(tmp_path, text, match):
    path = tmp_path / "t.csv"
    path.write_text(text)
    with pytest.raises(TrajectoryError, match=match):
        RecordedTrajectory.from_csv(path)


def test_missing_trajectory_file(tmp_path):
    with pytest.raises(TrajectoryError, match="not found"):
        RecordedTrajectory.from_csv(tmp_path / "nope.csv")


# ----------------------------------------------------------------------------- smooth ramp-and-hold
def _fine(traj, dt=1e-4, dtype=torch.float64):
    T = float(traj.duration_s().max()) + 0.05
    t = torch.arange(0.0, T, dt, dtype=dtype)
    theta, omega = traj.reference(t.unsqueeze(1).expand(-1, traj.batch_size).contiguous())
    return t, theta, omega


@pytest.mark.parametrize("accel", [None, 0.25])
def test_smooth_ramp_velocity_and_acceleration(accel):
    traj = SmoothRampAndHold(80.0, 160.0, (10.0, 40.0, 90.0), hold_before_s=0.3, hold_after_s=0.2, accel_time_s=accel)
    V = torch.tensor([10.0, 40.0, 90.0], dtype=torch.float64)
    T = torch.tensor([0.12, 0.30, 0.60] if accel is None else [accel] * 3, dtype=torch.float64)
    assert torch.allclose(traj.accel_times_s(), T, rtol=1e-12, atol=0)
    dt = 2e-4
    t, theta, omega = _fine(traj, dt)
    lo, hi = traj.constant_velocity_s()
    assert torch.allclose(lo, 0.3 + T) and torch.allclose(hi, 0.3 + 80.0 / V)
    for b in range(3):
        plateau = (t > lo[b]) & (t < hi[b])
        assert int(plateau.sum()) > 10 and bool((omega[plateau, b] == V[b]).all())  # exactly the velocity
        assert float(omega[:, b].max()) == float(V[b])  # and never faster (no overshoot)
    # the velocity is the angle's derivative: central differences of theta vs the mean of omega
    fd = (theta[2:] - theta[:-2]) / (2 * dt)
    assert (fd - omega[1:-1]).abs().max().item() < 2e-3 * float(V.max())
    # |acceleration| ≤ pi V / (2 T), reached mid-blend
    acc = torch.diff(omega, dim=0) / dt
    bound = torch.as_tensor(traj.peak_acceleration_deg_s2(), dtype=torch.float64)
    assert torch.allclose(bound, torch.pi * V / (2 * T))
    assert bool((acc.abs().amax(0) <= bound * (1 + 1e-9)).all())
    assert bool((acc.abs().amax(0) >= 0.999 * bound).all())
    # continuity: no jump in angle or velocity larger than the bounds allow in one dt (also at the blends' ends)
    assert bool((torch.diff(theta, dim=0).abs().amax(0) <= V * dt * (1 + 1e-9)).all())
    assert bool((torch.diff(omega, dim=0).abs().amax(0) <= bound * dt * (1 + 1e-9)).all())
    # holds: exactly the start before, exactly the end after the move
    before, after = t <= 0.3, t >= 0.3 + traj.ramp_duration_s().unsqueeze(0).T
    assert bool((theta[before] == 80.0).all()) and bool((omega[before] == 0).all())
    for b in range(3):
        assert bool((theta[after[b], b] == 160.0).all()) and bool((omega[after[b], b] == 0).all())
    assert torch.allclose(traj.duration_s(), 0.3 + 80.0 / V + T + 0.2)


def test_smooth_ramp_extension_and_flexion_float32():
    traj = SmoothRampAndHold((80.0, 160.0), (160.0, 80.0), 60.0, hold_before_s=0.1, hold_after_s=0.1)
    t, theta, omega = _fine(traj, 1e-3, torch.float32)
    assert theta.dtype == torch.float32
    assert theta[-1].tolist() == [160.0, 80.0] and omega[:, 0].max().item() == 60.0 and omega[:, 1].min().item() == -60.0


def test_default_accel_time_follows_the_velocity_and_fits_short_stretches():
    assert default_accel_time_s(10.0) == pytest.approx(0.12) and default_accel_time_s(90.0) == pytest.approx(0.6)
    # 4 deg at 90 deg/s take 0.044 s: the default 0.6 s blend is capped at distance / velocity
    short = SmoothRampAndHold(80.0, 84.0, 90.0)
    assert short.accel_times_s().item() == pytest.approx(4.0 / 90.0)
    t, theta, omega = _fine(short)
    assert float(omega.max()) <= 90.0 and theta[-1].item() == 84.0
    mid = torch.tensor([0.8 + 4.0 / 90.0], dtype=torch.float64)  # all blend: full speed at its midpoint only
    assert short.reference(mid)[1].item() == pytest.approx(90.0, rel=1e-12)
    assert short.reference(mid)[0].item() == pytest.approx(82.0, rel=1e-12)


@pytest.mark.parametrize("kwargs, match", [
    (dict(accel_time_s=0.0), r"accel_time_s must be > 0 s \(RampAndHold is the instantaneous velocity step\)"),
    (dict(accel_time_s=-0.1), "accel_time_s must be > 0"),
    (dict(accel_time_s=1.5), r"accel_time_s=1.5 s is longer than the stretch allows at 90 deg/s over 80 deg: "
                             r"it must lie in \(0, 0.888889\] s"),
    (dict(accel_time_s=float("nan")), "accel_time_s must be finite"),
    (dict(velocity_deg_s=0.0), "velocity_deg_s must be > 0"),
    (dict(end_deg=80.0), "must differ"),
    (dict(hold_after_s=-1.0), "hold_after_s must be"),
])
def test_bad_smooth_ramp(kwargs, match):
    args = dict(start_deg=80.0, end_deg=160.0, velocity_deg_s=90.0) | kwargs
    with pytest.raises(TrajectoryError, match=match):
        SmoothRampAndHold(**args)


# ----------------------------------------------------------------------------- recorded trajectories (assets)
def _recording_facts(traj):
    t, a = (x.numpy() for x in traj._tensors)
    vel = np.gradient(a, t)
    return t, a, vel


def _blend_fit(t, vel, V, rising):
    """Least-squares raised-cosine blend duration fitted to a recording's speed at its start (or end):
    a grid search over (duration, blend start), coarse then fine, on the samples within 1 s of the edge."""
    i = np.nonzero(vel > 0.5 * V)[0]
    edge = t[i[0]] if rising else t[i[-1]]
    near = np.abs(t - edge) < 1.0
    tw, vw = t[near], vel[near]

    def search(durations, offsets):
        d = durations[:, None, None]
        starts = edge + offsets[None, :, None] * (1 if rising else -1)
        x = (tw - starts) / d if rising else (starts - tw) / d
        model = V * 0.5 * (1 - np.cos(np.pi * np.clip(x, 0.0, 1.0)))
        err = ((model - vw) ** 2).mean(-1)
        k, j = np.unravel_index(np.argmin(err), err.shape)
        return durations[k], offsets[j]

    d0, o0 = search(np.arange(0.05, 0.9, 0.02), np.arange(-0.9, 0.05, 0.01))
    d1, _ = search(np.arange(d0 - 0.02, d0 + 0.02, 0.002), np.arange(o0 - 0.01, o0 + 0.01, 0.002))
    return float(d1)


def test_recordings_are_shipped_with_provenance_and_load():
    assert RECORDED_VELOCITIES_DEG_S == (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)
    for v in RECORDED_VELOCITIES_DEG_S:
        path = robot_trajectory_path(v)
        assert path.name == f"stretch_{v:g}_deg_s.csv" and path.parent.name == "robot_trajectories"
        header = [line for line in path.read_text().splitlines() if line.startswith("#")]
        assert "SpasticMyoElbow" in header[0] + header[1] and any("Apache-2.0" in h for h in header)
        traj = RecordedTrajectory.from_csv(path)
        assert traj.source == str(path) and len(traj.time_s) > 1000
        check_speed_limit(traj, 180.0)  # the protocol's cap: every recording is within it
    provenance = (Path(robot_trajectory_path(10.0)).parent.parent / "PROVENANCE.md").read_text()
    assert "robot_trajectories/stretch_<v>_deg_s.csv" in provenance and "ref_data_0_1.pkl" in provenance
    with pytest.raises(ValueError, match=r"no recorded robot trajectory for 45 deg/s; recordings exist for "
                                         r"10, 20, 30, 40, 50, 60, 70, 80, 90 deg/s"):
        robot_trajectory_path(45)


def test_recordings_facts_stated_in_provenance_and_the_default_accel_time():
    """The numbers assets/PROVENANCE.md states, and the default blend duration against a least-squares
    fit of the same raised-cosine blend to every recording's start and end."""
    for v in RECORDED_VELOCITIES_DEG_S:
        traj = RecordedTrajectory.from_csv(robot_trajectory_path(v))
        t, a, vel = _recording_facts(traj)
        moving = np.nonzero(vel > 0.5 * v)[0]
        plateau = float(np.median(vel[moving[0] + (moving[-1] - moving[0]) // 4: moving[-1] - (moving[-1] - moving[0]) // 4]))
        onset = t[np.nonzero(vel > 0.02 * plateau)[0][0]]
        assert 80.16 <= a[0] <= 80.17 and 0.59 <= onset <= 0.93, v
        assert abs(plateau - v) <= 0.006 * v, v
        assert 160.46 <= a.max() <= 160.58 and 160.22 <= a[-1] <= 160.37, v
        peak = float(traj.peak_speed_deg_s()[0])
        assert peak == pytest.approx({10.0: 11.9, 90.0: 91.5}.get(v, peak), abs=0.05)
        if v in (10.0, 50.0, 90.0):  # the 10-90 % speed rise, recording vs the default smooth ramp
            rise = t[np.nonzero(vel > 0.9 * plateau)[0][0]] - t[np.nonzero(vel > 0.1 * plateau)[0][0]]
            ts = torch.arange(0.0, 2.0, 1e-4, dtype=torch.float64)
            w = SmoothRampAndHold(80.0, 160.0, v, hold_before_s=0.5).reference(ts)[1].numpy()
            rise_default = ts[np.nonzero(w > 0.9 * v)[0][0]] - ts[np.nonzero(w > 0.1 * v)[0][0]]
            assert rise == pytest.approx({10.0: 0.092, 50.0: 0.184, 90.0: 0.348}[v], abs=0.003)
            assert float(rise_default) == pytest.approx({10.0: 0.071, 50.0: 0.213, 90.0: 0.354}[v], abs=0.002)
        for rising in (True, False):
            fitted = _blend_fit(t, vel, plateau, rising)
            assert abs(fitted - default_accel_time_s(v)) <= 0.065, (v, rising, fitted)
            if v in (10.0, 90.0):
                assert fitted == pytest.approx({(10.0, True): 0.15, (10.0, False): 0.18, (90.0, True): 0.61,
                                                (90.0, False): 0.62}[(v, rising)], abs=0.006)


def test_speed_limit_refuses_a_too_fast_recording_naming_the_option():
    fast = RecordedTrajectory((0.0, 0.002, 1.0), (80.0, 160.0, 160.0))  # 80 -> 160 deg in 2 ms
    with pytest.raises(TrajectoryError, match=r"asks the robot for 40000 deg/s \(trial 0\), above the cap "
                                              r"StretchProtocol.max_velocity_deg_s=180 deg/s; raise "
                                              r"StretchProtocol.max_velocity_deg_s to allow it"):
        check_speed_limit(fast, 180.0)
    check_speed_limit(fast, 40000.0)
    check_speed_limit(RampAndHold(80.0, 160.0, (90.0, 180.0)), 180.0)
    with pytest.raises(TrajectoryError, match=r"asks the robot for 181 deg/s \(trial 1\)"):
        check_speed_limit(SmoothRampAndHold(80.0, 160.0, (90.0, 181.0)), 180.0)
    with pytest.raises(TrajectoryError, match=r"150 deg/s"):
        check_speed_limit(MinimumJerk(80.0, 160.0, 1.0), 120.0)  # peak 15/8 × 80 deg/s


class _Wrapped:
    """A user trajectory that is none of this module's classes (like train's TruncatedTrajectory)."""

    def __init__(self, inner):
        self.inner = inner

    def reference(self, t):
        return self.inner.reference(t)

    def duration_s(self, dtype=torch.float64, device=None):
        return self.inner.duration_s(dtype, device)

    @property
    def batch_size(self):
        return self.inner.batch_size


def test_run_stretch_refuses_a_too_fast_trajectory_before_simulating():
    from torchelbow import ElbowPlant, StretchProtocol, Trial, spasticity_preset
    from torchelbow.experiment.protocol import run_stretch

    plant = ElbowPlant(gravity=False)
    trials = [Trial(spasticity_preset("none"), 90.0)]
    fast = RecordedTrajectory((0.0, 0.002, 0.004), (80.0, 160.0, 160.0), source="fast.csv")
    with pytest.raises(TrajectoryError, match=r"trajectory fast.csv asks the robot for 40000 deg/s"):
        run_stretch(trials, StretchProtocol(), plant=plant, trajectory=fast)
    with pytest.raises(TrajectoryError, match=r"asks the robot for 40000 deg/s"):  # sampled on the step grid
        run_stretch(trials, StretchProtocol(), plant=plant, trajectory=_Wrapped(fast))
    # the option named in the message raises the cap
    r = run_stretch(trials, StretchProtocol(max_velocity_deg_s=40000.0), plant=plant, trajectory=fast)
    assert r.record.q.shape[1] == 3
    check_speed_limit(_Wrapped(SmoothRampAndHold(80.0, 90.0, 90.0)), 90.0, 0.002)
    with pytest.raises(TypeError, match="needs the timestep"):
        check_speed_limit(_Wrapped(fast), 180.0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_recorded_trajectories_replay_each_recording_bit_for_bit(dtype):
    """The batched lookup over several recordings gives, for every trial, exactly what its own
    RecordedTrajectory gives (before, inside and after the recording), for (T, B) and (B,) times."""
    recs = [RecordedTrajectory.from_csv(robot_trajectory_path(v)) for v in RECORDED_VELOCITIES_DEG_S]
    recs.append(RecordedTrajectory((0.3, 0.5, 2.0), (100.0, 90.0, 150.0), source="short"))  # other length, start
    assignment = np.random.default_rng(0).integers(0, len(recs), 40)
    assignment[:len(recs)] = np.arange(len(recs))
    batched = RecordedTrajectories(recs, assignment)
    t = torch.linspace(-0.5, 11.0, 3001, dtype=dtype).unsqueeze(1).expand(3001, 40).contiguous()
    theta, dot = batched.reference(t)
    for b, g in enumerate(assignment):
        own_theta, own_dot = recs[g].reference(t[:, b])
        assert torch.equal(theta[:, b], own_theta) and torch.equal(dot[:, b], own_dot), b
    step_theta, step_dot = batched.reference(t[1234])
    assert torch.equal(step_theta, theta[1234]) and torch.equal(step_dot, dot[1234])
    clock = t[1234, :1].expand(40)  # one clock for the batch (a rollout's): one search per recording
    assert clock.stride() == (0,)
    step_theta, step_dot = batched.reference(clock)
    assert torch.equal(step_theta, theta[1234]) and torch.equal(step_dot, dot[1234])
    for k in (0, 1500, 2999):  # before, inside and after the recordings
        assert torch.equal(batched.reference(t[k, :1].expand(40))[0], theta[k])
    assert batched.duration_s().tolist() == [recs[g].time_s[-1] for g in assignment]
    assert batched.peak_speed_deg_s().tolist() == [float(recs[g].peak_speed_deg_s()[0]) for g in assignment]
    assert batched.sources()[len(recs) - 1] == "short"
    with pytest.raises(ValueError, match=r"t must have shape \(\.\.\., 40\)"):
        batched.reference(t[:, :3])
    with pytest.raises(TrajectoryError, match=r"assignment must name a recording in \[0, 9\]"):
        RecordedTrajectories(recs, [0, 10])


def test_per_trial_trajectory_puts_each_group_back_in_trial_order():
    """Recorded groups and a ramp mixed over the batch: every trial gets its own trajectory's
    reference; the groups must cover the batch once."""
    rec = [RecordedTrajectory.from_csv(robot_trajectory_path(v)) for v in (30.0, 90.0)]
    ramp = SmoothRampAndHold(80.0, 160.0, (45.0, 75.0), hold_before_s=0.5)
    mixed = PerTrialTrajectory([(rec[0], [3, 0]), (ramp, [1, 4]), (rec[1], [2])], 5)
    t = torch.linspace(0.0, 4.0, 501, dtype=torch.float64).unsqueeze(1).expand(501, 5).contiguous()
    theta, dot = mixed.reference(t)
    expect = {0: rec[0].reference(t[:, 0]), 3: rec[0].reference(t[:, 3]), 2: rec[1].reference(t[:, 2])}
    ramp_theta, ramp_dot = ramp.reference(t[:, [1, 4]])
    expect[1], expect[4] = (ramp_theta[:, 0], ramp_dot[:, 0]), (ramp_theta[:, 1], ramp_dot[:, 1])
    for b in range(5):
        assert torch.equal(theta[:, b], expect[b][0]) and torch.equal(dot[:, b], expect[b][1]), b
    durations = mixed.duration_s().tolist()
    assert durations[0] == rec[0].time_s[-1] and durations[2] == rec[1].time_s[-1]
    assert durations[1] == pytest.approx(float(ramp.duration_s()[0]))
    with pytest.raises(TrajectoryError, match="must cover 0..4 once each"):
        PerTrialTrajectory([(rec[0], [0, 1]), (ramp, [1, 4])], 5)


@pytest.mark.parametrize("n_recordings", [1, 3])
def test_recorded_trajectories_take_the_plants_expanded_clock(monkeypatch, n_recordings):
    """The robot looks up ``obs.time``, a 0-d clock expanded to (B,) (stride 0): the lookup gives
    what it gives for the materialised times, and hands ``searchsorted`` contiguous values (it warns,
    once per process, and copies otherwise)."""
    recs = [RecordedTrajectory((0.0, 1.0, 2.0 + i), (80.0, 100.0 + i, 100.0 + i)) for i in range(n_recordings)]
    batched = RecordedTrajectories(recs, [i % n_recordings for i in range(5)])
    seen = []
    searchsorted = torch.searchsorted

    def spy(sorted_sequence, values, *args, **kwargs):
        seen.append(values.is_contiguous())
        return searchsorted(sorted_sequence, values, *args, **kwargs)

    monkeypatch.setattr(torch, "searchsorted", spy)
    for t in (0.5, 1.5, 2.7):
        clock = torch.tensor(t, dtype=torch.float64).expand(5)
        theta, dot = batched.reference(clock)
        want_theta, want_dot = batched.reference(clock.contiguous())
        assert torch.equal(theta, want_theta) and torch.equal(dot, want_dot)
    assert seen and all(seen)
