"""The robot (docs/physics.md §4): passive-torque compensation (feed-forward) and how it combines with the
saturated PID part of the position controller."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchelbow import ElbowPlant
from torchelbow.control.robot import PassiveCompensation, PositionController, RobotGains
from torchelbow.control.trajectory import RampAndHold, SmoothRampAndHold, q_to_theta, theta_to_q
from torchelbow.experiment.protocol import StretchController
from torchelbow.sim.rollout import rollout
from torchelbow.sim.state import Observation


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@settings(max_examples=25, deadline=None)
@given(angles=st.lists(st.floats(60.0, 175.0), min_size=2, max_size=12, unique=True),
       seed=st.integers(0, 2**31 - 1))
def test_compensation_interpolates_like_numpy(angles, seed):
    """Linear interpolation between the table's points, the end values held outside (numpy.interp's rule),
    whatever the order of the table's rows."""
    rng = np.random.default_rng(seed)
    torque = rng.normal(size=len(angles)) * 5
    comp = PassiveCompensation(angles, torque)
    x = np.concatenate([rng.uniform(40.0, 190.0, size=50), np.asarray(angles)])
    order = np.argsort(angles)
    expected = np.interp(x, np.asarray(angles)[order], torque[order])
    got = comp(torch.tensor(x, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    assert comp.angle_range_deg == (min(angles), max(angles))


def test_compensation_is_differentiable_in_the_table_and_the_angle():
    angle = torch.tensor([80.0, 100.0, 130.0, 160.0], dtype=torch.float64)
    torque = torch.tensor([0.5, 1.0, 2.5, 6.0], dtype=torch.float64, requires_grad=True)
    theta = torch.tensor([85.0, 101.0, 129.0, 150.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda tq, th: PassiveCompensation(angle, tq)(th), (torque, theta))
    # d(torque at 150 deg)/d(table) is the interpolation weight: 1/3 on the 130 deg point, 2/3 on 160
    (g,) = torch.autograd.grad(PassiveCompensation(angle, torque)(torch.tensor([150.0], dtype=torch.float64)).sum(),
                               torque)
    assert torch.allclose(g, torch.tensor([0.0, 0.0, 1 / 3, 2 / 3], dtype=torch.float64))
    comp32 = PassiveCompensation(angle, torque.detach())
    assert comp32(torch.tensor([115.0], dtype=torch.float32)).dtype == torch.float32


def test_feedforward_opposes_the_passive_resistance_in_mujoco_sign():
    comp = PassiveCompensation([80.0, 160.0], [1.0, 5.0])  # paper sign: + opposes extension
    q = torch.tensor([theta_to_q(120.0)], dtype=torch.float64)
    assert comp(q_to_theta(q)).item() == pytest.approx(3.0)
    # the robot must push towards extension (decreasing q, negative in MuJoCo's sign) to carry it
    assert comp.feedforward_nm(q).item() == pytest.approx(-3.0)


def test_compensation_csv(tmp_path):
    path = tmp_path / "passive.csv"
    path.write_bytes("\ufeff# relaxed arm, slow stretch\nangle_deg,torque_nm\n160,4.0\n80,0.0\n120,1.0\n".encode())
    comp = PassiveCompensation.from_csv(path)  # BOM and comment accepted, rows in any order
    assert comp.source == str(path)
    assert comp(torch.tensor([100.0, 140.0], dtype=torch.float64)).tolist() == pytest.approx([0.5, 2.5])


@pytest.mark.parametrize("text, match", [
    ("angle,torque\n80,0\n160,1\n", r"missing column\(s\) \['angle_deg', 'torque_nm'\]"),
    ("angle_deg;torque_nm\n80;0\n160;1\n", r"separated by semicolons.*save it as CSV"),
    ("angle_deg,torque_nm\n80,0,5\n160,1\n", r"line 2 has 3 fields.*decimal commas\?"),
    ("# c\nangle_deg,torque_nm\n80,0\n160,x\n", r"line 4 is not numeric"),
    ("angle_deg,torque_nm\n80,0\n", r"at least 2 \(angle_deg, torque_nm\) points, got 1"),
    ("angle_deg,torque_nm\n80,0\n80,1\n", r"holds 80 deg more than once"),
    ("angle_deg,torque_nm\n80,0\n160,nan\n", r"line 3 contains NaN or inf"),
])
def test_bad_compensation_csv(tmp_path, text, match):
    path = tmp_path / "t.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        PassiveCompensation.from_csv(path)
    assert str(path) in str(info.value)  # every error names the file


def test_compensation_csv_missing_or_binary(tmp_path):
    with pytest.raises(ValueError, match="passive-compensation table not found"):
        PassiveCompensation.from_csv(tmp_path / "nope.csv")
    path = tmp_path / "b.csv"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    with pytest.raises(ValueError, match=r"b.csv: not a text file"):
        PassiveCompensation.from_csv(path)


def _observations(q_deg, qdot_deg_s, h):
    z = torch.zeros(1, dtype=torch.float64)
    zm = torch.zeros(1, 6, dtype=torch.float64)
    for k, (a, w) in enumerate(zip(q_deg, qdot_deg_s)):
        q = torch.tensor([theta_to_q(a)], dtype=torch.float64)
        qdot = torch.tensor([-math.radians(w)], dtype=torch.float64)
        yield Observation(z + k * h, q, qdot, zm, zm, zm, zm, zm, zm, z)


def test_limit_clips_the_pid_part_and_the_feedforward_is_added_after_it():
    """Same observations with and without compensation: the PID states evolve identically and the
    torques differ by exactly the feed-forward, also while the PID part saturates at ±30 N·m."""
    h = 0.002
    traj = RampAndHold(80.0, 160.0, 90.0, hold_before_s=0.0, hold_after_s=0.1)
    comp = PassiveCompensation([80.0, 120.0, 160.0], [0.5, 2.0, 8.0])
    plain = PositionController(traj, h, RobotGains())
    fed = PositionController(traj, h, RobotGains(), compensation=comp)
    # the arm lags far behind the reference (the PID saturates), then catches up (it unsaturates)
    angles = [80.0] * 60 + list(np.linspace(80.0, 140.0, 60))
    speeds = [0.0] * 60 + [500.0] * 60
    s_plain, s_fed = plain.initial_state(1, torch.float64, "cpu"), fed.initial_state(1, torch.float64, "cpu")
    saturated = 0
    for obs in _observations(angles, speeds, h):
        t_plain, s_plain = plain(obs, s_plain)
        t_fed, s_fed = fed(obs, s_fed)
        ff = -comp(q_to_theta(obs.q))
        assert torch.equal(fed.feedforward_torque_nm(obs.q), ff) and float(ff) < 0
        assert float((t_fed - (t_plain + ff)).abs()) <= 1e-14
        assert all(torch.equal(a, b) for a, b in zip(s_plain, s_fed))
        saturated += int(abs(float(t_plain)) == 30.0)
        assert abs(float(t_fed - ff)) <= 30.0  # the limit is the PID part's, not the total's
    assert 10 < saturated < len(angles)
    assert bool((plain.feedforward_torque_nm(torch.ones(3)) == 0).all())
    with pytest.raises(TypeError, match="compensation must be a PassiveCompensation"):
        PositionController(traj, h, compensation=lambda th: th)


def test_feedforward_of_the_arms_passive_torque_unloads_the_pid_in_closed_loop():
    """A relaxed arm stretched slowly, with the model's static passive torque (muscles at zero activation
    + joint spring, at rest) as the feed-forward table: the PID (feedback) part is left with the small
    dynamic rest (inertia, damping) — no start transient of the passive offset — and the arm follows the
    same stretch."""
    plant = ElbowPlant(gravity=False)
    traj = SmoothRampAndHold(80.0, 110.0, 30.0, hold_before_s=0.1, hold_after_s=0.1)
    n = int(math.ceil(float(traj.duration_s()) / plant.timestep - 1e-9)) + 1
    state0 = plant.initial_state(torch.tensor([theta_to_q(80.0)], dtype=torch.float64))

    def run(compensation):
        robot = PositionController(traj, plant.timestep, RobotGains(), compensation=compensation)
        with torch.no_grad():
            rec = rollout(plant, state0, controller=StretchController(plant, robot), n_steps=n,
                          record=("q", "motor_torque"))
        return q_to_theta(rec.q[0]), rec.motor_torque[0] - robot.feedforward_torque_nm(rec.q[0])

    grid = torch.linspace(70.0, 120.0, 51, dtype=torch.float64)
    rest = plant.observe(plant.initial_state(theta_to_q(grid)))
    # resistance in the paper's sign: the joint torque of everything but the robot, which the robot must carry
    table = PassiveCompensation(grid, rest.muscle_torque.sum(-1) + rest.passive_torque)
    assert float(table(torch.tensor([80.0], dtype=torch.float64))) == pytest.approx(-4.35, abs=0.01)  # the offset
    theta_off, feedback_off = run(None)
    theta_on, feedback_on = run(table)
    assert float(feedback_off.abs().max()) > 4.0  # without: the PID carries the passive torque
    assert float(feedback_on.abs().max()) < 0.1 * float(feedback_off.abs().max())
    assert float((theta_on - theta_off).abs().max()) < 1.0
    assert float(theta_on[-1]) == pytest.approx(110.0, abs=0.05)
