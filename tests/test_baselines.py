"""The hand-written baseline controllers (torchelbow.control.baselines) against the torch controllers:
the same robot torque and reflex excitation, step by step, on the same observation sequence — every
spasticity model, with a feedback delay (whole and fractional), a zero-order-hold update period, the
step, smooth and recorded trajectories and the passive-torque feed-forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchelbow import ElbowPlant
from torchelbow.assets import robot_trajectory_path
from torchelbow.control.baselines import NumpyController, PythonController, baseline_setup
from torchelbow.control.reflex import (
    PAPER_NORMALIZERS,
    EquationReflex,
    ReflexConfig,
    ReflexLoop,
    ReflexParams,
    derive_normalizers,
    spasticity_preset,
)
from torchelbow.control.robot import PassiveCompensation, PositionController, RobotGains
from torchelbow.control.trajectory import RampAndHold, RecordedTrajectory, SmoothRampAndHold, theta_to_q
from torchelbow.experiment.protocol import StretchController
from torchelbow.sim.rollout import rollout
from torchelbow.sim.state import Observation


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def plant() -> ElbowPlant:
    return ElbowPlant(gravity=False)


# every model; gains high enough that the reflexes fire within the short stretches below
PARAMS = [spasticity_preset("length", 3.0), spasticity_preset("velocity", 2.0), spasticity_preset("force", 3.0, 0.0),
          spasticity_preset("hybrid", 2.0, 0.35), spasticity_preset("none")]
VELOCITIES = (90.0, 60.0, 120.0, 90.0, 90.0)


class _Truncated:
    """The first ``duration_s`` of a trajectory (for a short rollout of a long recording)."""

    def __init__(self, inner, duration_s):
        self.inner, self.duration = inner, duration_s

    def reference(self, t):
        return self.inner.reference(t)

    def duration_s(self, dtype=torch.float64, device=None):
        return torch.full((self.inner.batch_size,), self.duration, dtype=dtype, device=device)

    @property
    def batch_size(self):
        return self.inner.batch_size


def _case(name, plant):
    if name == "step ramp, 30 ms delay, every step":
        return (RampAndHold(80.0, 100.0, VELOCITIES, hold_before_s=0.05, hold_after_s=0.1),
                ReflexConfig(delay_s=0.030), derive_normalizers(plant, start_deg=80.0, end_deg=100.0), None)
    if name == "smooth ramp, fractional 5 ms delay, 20 ms hold":
        return (SmoothRampAndHold(80.0, 110.0, VELOCITIES, hold_before_s=0.05, hold_after_s=0.1),
                ReflexConfig(delay_s=0.005, period_s=0.020), derive_normalizers(plant), None)
    if name == "recorded 90 deg/s, no delay, 20 ms hold, feed-forward":
        recorded = RecordedTrajectory.from_csv(robot_trajectory_path(90.0))
        table = PassiveCompensation([70.0, 90.0, 120.0, 150.0, 170.0], [-5.0, -3.5, -1.0, 1.5, 6.0])
        return (_Truncated(recorded, 0.9), ReflexConfig(delay_s=0.0, period_s=0.020), PAPER_NORMALIZERS, table)
    raise KeyError(name)


CASES = ["step ramp, 30 ms delay, every step", "smooth ramp, fractional 5 ms delay, 20 ms hold",
         "recorded 90 deg/s, no delay, 20 ms hold, feed-forward"]


def _torch_controller(plant, trajectory, reflex, norms, compensation):
    R = len(reflex.muscles)
    stacked = ReflexParams(**{n: torch.stack([torch.as_tensor(getattr(p, n), dtype=torch.float64).expand(R)
                                              for p in PARAMS]) for n in ReflexParams.GAINS + ReflexParams.THRESHOLDS})
    robot = PositionController(trajectory, plant.timestep, RobotGains(), compensation=compensation)
    return StretchController(plant, robot, ReflexLoop(plant, EquationReflex(stacked, norms), reflex))


@pytest.mark.parametrize("name", CASES)
def test_baselines_equal_the_torch_controllers_on_the_same_observations(plant, name):
    trajectory, reflex, norms, compensation = _case(name, plant)
    s = baseline_setup(plant, trajectory, PARAMS, norms, reflex, RobotGains(), compensation)
    B, T = len(PARAMS), s.T
    # a realistic observation sequence: a closed-loop torch rollout of these trials
    theta0 = trajectory.reference(torch.zeros(B, dtype=torch.float64))[0]
    state0 = plant.initial_state(theta_to_q(theta0.expand(B).contiguous()))
    with torch.no_grad():
        rec = rollout(plant, state0, controller=_torch_controller(plant, trajectory, reflex, norms, compensation),
                      n_steps=T)
    assert np.array_equal(s.q0, rec.q[:, 0].numpy())
    # the torch controller, fresh, on that sequence: its outputs before the plant's ctrlrange clamp
    ctl_torch = _torch_controller(plant, trajectory, reflex, norms, compensation)
    state = ctl_torch.initial_state(B, torch.float64, "cpu")
    zero = torch.zeros(B, dtype=torch.float64)
    cols = s.muscle_act[s.reflex_ids]
    torque_ref, exc_ref = np.empty((B, T)), np.empty((B, T, len(cols)))
    with torch.no_grad():
        for k in range(T):
            obs = Observation(rec.time[:, k], rec.q[:, k], rec.qdot[:, k], rec.act[:, k], rec.muscle_length[:, k],
                              rec.muscle_velocity[:, k], rec.muscle_moment[:, k], rec.muscle_force[:, k],
                              rec.muscle_torque[:, k], zero)
            ctrl, state = ctl_torch(obs, state)
            torque_ref[:, k] = (ctrl[:, s.motor_id] * s.motor_scale).numpy()
            exc_ref[:, k] = ctrl[:, cols].numpy()
    np.testing.assert_allclose(torque_ref, rec.motor_torque.numpy(), rtol=1e-15, atol=1e-13)  # the same run
    assert exc_ref.max() > 0.05 and (exc_ref[-1] == 0).all()  # the reflexes fire (and are off for "none")
    assert name.startswith("step") or (np.diff(exc_ref[0], axis=0) != 0).any(axis=1).sum() < T / 5  # a ZOH holds
    q, qdot = rec.q.numpy(), rec.qdot.numpy()
    length, velocity, force = (getattr(rec, f).numpy() for f in ("muscle_length", "muscle_velocity", "muscle_force"))
    # numpy: all trials at once
    ctl = NumpyController(s)
    torque_np, exc_np = np.empty((T, B)), np.empty((T, B, len(cols)))
    for k in range(T):
        torque_np[k], exc_np[k] = ctl(k, q[:, k], qdot[:, k], length[:, k], velocity[:, k], force[:, k])
    # Python: one trial at a time
    torque_py, exc_py = np.empty((B, T)), np.empty((B, T, len(cols)))
    for b in range(B):
        ctl_b = PythonController(s, b)
        for k in range(T):
            torque_py[b, k], exc_py[b, k] = ctl_b(k, float(q[b, k]), float(qdot[b, k]), length[b, k].tolist(),
                                                  velocity[b, k].tolist(), force[b, k].tolist())
    scale = np.abs(torque_ref).max()
    assert 1.0 < scale
    for got_torque, got_exc in ((torque_np.T, exc_np.transpose(1, 0, 2)), (torque_py, exc_py)):
        np.testing.assert_allclose(got_torque, torque_ref, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(got_exc, exc_ref, rtol=0, atol=1e-13)


def test_baselines_refuse_steps_out_of_order_and_per_trial_delays(plant):
    trajectory, reflex, norms, _ = _case(CASES[0], plant)
    s = baseline_setup(plant, trajectory, PARAMS, norms, reflex)
    z = np.zeros(len(PARAMS))
    zm = np.zeros((len(PARAMS), plant.n_muscles))
    with pytest.raises(ValueError, match="step 3 called after step -1"):
        NumpyController(s)(3, z, z, zm, zm, zm)
    with pytest.raises(ValueError, match="step 1 called after step -1"):
        PythonController(s, 0)(1, 0.0, 0.0, [0.0] * 6, [0.0] * 6, [0.0] * 6)
    with pytest.raises(ValueError, match="one delay for all trials"):
        baseline_setup(plant, trajectory, PARAMS, norms, ReflexConfig(delay_s=torch.full((5,), 0.01)))
