"""Reference trajectories: ramp-and-hold, minimum-jerk, recorded samples (and their bad input)."""

from __future__ import annotations

import pytest
import torch

from torchelbow.control.trajectory import MinimumJerk, RampAndHold, RecordedTrajectory, TrajectoryError, q_to_theta, theta_to_q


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
    ("time_s,angle_deg\n0,80\n1,abc\n", "row 3 is not numeric"),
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
