"""The stretch protocol: robot tracking, torch vs MuJoCo closed loop per model, batching, gradients."""

from __future__ import annotations

import warnings
from dataclasses import replace

import pytest
import torch

from torchelbow import ElbowPlant
from torchelbow.experiment.protocol import (StretchProtocol, Trial, WorkLimits, grid_trials, paper_trials,
                                           protocol_profile, run_stretch)
from torchelbow.control.reflex import ReflexConfig, ReflexParams, spasticity_preset
from torchelbow.control.robot import RobotGains, TorqueProfile, pulse_train
from torchelbow.control.trajectory import RecordedTrajectory

# the step ramp: the numbers measured on SHORT (torch vs MuJoCo, tracking, saturation) are the step's
SHORT = StretchProtocol(start_deg=80.0, end_deg=160.0, hold_before_s=0.1, hold_after_s=0.2, ramp="step")
MODELS = [spasticity_preset("none"), spasticity_preset("length", 2), spasticity_preset("velocity", 2),
          spasticity_preset("force", 3), spasticity_preset("hybrid", 2, 0.35)]


@pytest.fixture(scope="module")
def plant() -> ElbowPlant:
    return ElbowPlant(gravity=False)


@pytest.fixture(scope="module")
def both_backends(plant):
    trials = grid_trials(MODELS, [90.0])
    return run_stretch(trials, SHORT, plant=plant), run_stretch(trials, SHORT, plant=plant, backend="mujoco")


@pytest.mark.parametrize("i", range(len(MODELS)), ids=[m.model for m in MODELS])
def test_torch_and_mujoco_torque_traces_agree_for_every_model(both_backends, i):
    a, b = both_backends
    err = (a.resistance_torque_nm[i] - b.resistance_torque_nm[i]).abs().max().item()
    # measured max over the five models: 1.1e-11 N·m (velocity model, which hits the 30 N·m limit),
    # ≤ 2.8e-13 for the others; tolerance 100x the worst
    assert err < 1e-9, f"{MODELS[i].model}: torque traces differ by {err:.3g} N·m"
    assert (a.excitation[i] - b.excitation[i]).abs().max().item() < 1e-11  # measured ≤ 2.3e-13
    assert (a.record.q[i] - b.record.q[i]).abs().max().item() < 1e-12  # measured ≤ 3.1e-14 rad


def test_robot_tracks_the_ramp_velocity(both_backends):
    a, _ = both_backends
    passive = 0  # reflexes off
    ramp = a.on_ramp[passive]
    late = ramp & (a.time_s[passive] > SHORT.hold_before_s + 0.2)  # after the start transient
    mean_v = a.velocity_deg_s[passive][late].mean().item()
    assert mean_v == pytest.approx(90.0, rel=0.01)
    final = a.angle_deg[passive][a.n_steps[passive] - 1].item()
    assert final == pytest.approx(160.0, abs=0.5)


def test_saturated_trials_are_flagged_and_finite(plant):
    # measured with a 30 N·m limit: velocity G=3 peaks at 20.1 N·m, reflexes off at 6.7 N·m
    proto = StretchProtocol(start_deg=80, end_deg=140, hold_before_s=0.1, hold_after_s=0.1,
                            robot=RobotGains(torque_limit_nm=10.0), ramp="step")
    res = run_stretch(grid_trials([spasticity_preset("velocity", 3), spasticity_preset("none")], [30.0]), proto,
                      plant=plant)
    assert res.saturated.tolist() == [True, False]
    assert bool(torch.isfinite(res.resistance_torque_nm).all())
    assert res.resistance_torque_nm.abs().max().item() <= 10.0 + 1e-12


def test_velocity_model_reaches_the_robot_limit_without_nan(both_backends):
    a, _ = both_backends
    i = [m.model for m in MODELS].index("velocity")
    assert bool(a.saturated[i])
    assert bool(torch.isfinite(a.record.q).all())


def test_trials_of_different_lengths_equal_their_solo_runs(plant):
    proto = StretchProtocol(start_deg=80, end_deg=130, hold_before_s=0.1, hold_after_s=0.1)
    trials = grid_trials([spasticity_preset("hybrid", 2, 0.2)], [30.0, 90.0])
    together = run_stretch(trials, proto, plant=plant)
    assert together.n_steps[0] > together.n_steps[1]
    for b, trial in enumerate(trials):
        alone = run_stretch([trial], proto, plant=plant)
        n = int(alone.n_steps[0])
        assert int(together.n_steps[b]) == n
        diff = (together.resistance_torque_nm[b, :n] - alone.resistance_torque_nm[0, :n]).abs().max().item()
        assert diff < 1e-12  # batched and solo runs do the same arithmetic up to round-off


@pytest.mark.parametrize("profile, force_lambda", [("published", 0.0), ("physiological", 0.1)])
def test_paper_trials_cover_table_one_and_fig5(profile, force_lambda):
    trials = paper_trials(profile=profile)
    assert len(trials) == (4 * 3 + 3 + 1) * 9  # Table I, the three Fig. 5 hybrids, reflexes off
    assert sorted({t.velocity_deg_s for t in trials}) == [10.0 * k for k in range(1, 10)]
    hybrids = {(t.params.gain_length, t.params.threshold_length) for t in trials if t.params.model == "hybrid"}
    assert hybrids == {(1.0, 0.1), (2.0, 0.1), (3.0, 0.1), (1.0, 0.2), (1.0, 0.35), (2.0, 0.35)}
    forces = {(t.params.gain_force, t.params.threshold_force) for t in trials if t.params.model == "force"}
    assert forces == {(1.0, force_lambda), (2.0, force_lambda), (3.0, force_lambda)}


def test_profiles_settings():
    """The two named profiles (issue 12): the published code's settings and the paper's text."""
    pub = StretchProtocol.published()
    assert pub.profile == "published" and protocol_profile("published") == pub
    assert (pub.reflex.delay_s, pub.reflex.period_s) == (0.0, 0.020)  # every 20 ms, zero-order hold, no delay
    assert pub.normalizers == "paper" and pub.force_threshold == 0.0 and pub.ramp == "recorded"
    assert pub.passive_compensation == "model" and pub.reflex_torque == "reflex-off difference"
    phy = StretchProtocol.physiological()
    assert phy.profile == "physiological" and protocol_profile("physiological") == phy
    assert (phy.reflex.delay_s, phy.reflex.period_s) == (0.030, None)  # 30 ms delay, every step
    assert phy.ramp == "smooth" and phy.passive_compensation is None and phy.force_threshold == 0.1
    assert phy.reflex_torque == "decomposition" and phy.normalizers == "derived"
    # the geometry is the paper's for both, and overrides keep the name but are listed
    for p in (pub, phy):
        assert (p.start_deg, p.end_deg, p.gravity) == (80.0, 160.0, False)
        assert p.profile_deviations() == {}
    moved = StretchProtocol.published(reflex=ReflexConfig(delay_s=0.03, period_s=0.02), start_deg=85.0)
    assert moved.profile == "published" and list(moved.profile_deviations()) == ["reflex.delay_s"]
    assert StretchProtocol().profile == "custom" and StretchProtocol().ramp == "smooth"
    with pytest.raises(ValueError, match=r"profile='paper' must be one of \['published', 'physiological'\]"):
        protocol_profile("paper")


@pytest.mark.parametrize("protocol, velocity, match", [
    (StretchProtocol(start_deg=10.0), 30.0, r"start_deg=10.0 must lie in the joint range"),
    (StretchProtocol(end_deg=185.0), 30.0, r"end_deg=185.0 must lie in the joint range"),
    (StretchProtocol(start_deg=150.0, end_deg=100.0), 30.0, "must be smaller than end_deg"),
    (StretchProtocol(), 0.0, r"velocity 0.0 deg/s must lie in \(0, 180.0\]"),
    (StretchProtocol(), -10.0, r"velocity -10.0 deg/s must lie in"),
    (StretchProtocol(), 500.0, r"velocity 500.0 deg/s must lie in"),
    (StretchProtocol(reflex=ReflexConfig(muscles=("BIClong", "BRD"))), 30.0, "unknown muscle 'BRD'"),
])
def test_bad_protocol_input(plant, protocol, velocity, match):
    with pytest.raises((ValueError, KeyError), match=match):
        run_stretch([Trial(spasticity_preset("length", 1), velocity)], protocol, plant=plant)


def test_gravity_mismatch_is_an_error(plant):
    with pytest.raises(ValueError, match="gravity"):
        run_stretch([Trial(spasticity_preset("none"), 30.0)], StretchProtocol(gravity=True), plant=plant)


@pytest.mark.parametrize("name, model", [
    ("gain_length", "length"), ("threshold_length", "length"),
    ("gain_velocity", "velocity"), ("threshold_velocity", "velocity"),
    ("gain_force", "force"), ("threshold_force", "force"),
])
def test_gradients_reach_every_gain_and_threshold(plant, name, model):
    proto = StretchProtocol(start_deg=80, end_deg=160, hold_before_s=0.05, hold_after_s=0.05)
    base = spasticity_preset(model, 2.0, 0.1).as_dict()
    base.pop("model")
    leaf = torch.tensor(float(base[name]), dtype=torch.float64, requires_grad=True)
    base[name] = leaf
    res = run_stretch([Trial(ReflexParams(**base, model=model), 90.0)], proto, plant=plant)
    loss = res.resistance_torque_nm.pow(2).mean()
    (grad,) = torch.autograd.grad(loss, leaf)
    assert torch.isfinite(grad) and grad.abs().item() > 0, f"d loss / d {name} = {grad}"
    expected_sign = 1.0 if name.startswith("gain") else -1.0  # more gain → more torque; higher threshold → less
    assert torch.sign(grad).item() == expected_sign


def test_reflex_delay_is_differentiable(plant):
    proto_args = dict(start_deg=80, end_deg=140, hold_before_s=0.05, hold_after_s=0.05)
    delay = torch.tensor(0.0301, dtype=torch.float64, requires_grad=True)
    proto = StretchProtocol(**proto_args, reflex=ReflexConfig(delay_s=delay))
    res = run_stretch([Trial(spasticity_preset("velocity", 2), 60.0)], proto, plant=plant)
    (grad,) = torch.autograd.grad(res.resistance_torque_nm.sum(), delay)
    assert torch.isfinite(grad) and grad.item() != 0.0


def test_recorded_trajectory_drives_the_robot(plant, tmp_path):
    csv = tmp_path / "traj.csv"
    csv.write_text("# a recorded stretch\ntime_s,angle_deg\n0,80\n0.2,80\n1.0,130\n1.3,130\n")
    traj = RecordedTrajectory.from_csv(csv)
    res = run_stretch([Trial(spasticity_preset("length", 1), 62.5, "recorded")], SHORT, plant=plant, trajectory=traj)
    n = int(res.n_steps[0])
    assert res.angle_deg[0, n - 1].item() == pytest.approx(130.0, abs=0.5)
    assert (res.reference_deg[0, :n] - res.angle_deg[0, :n]).abs().max().item() < 3.0


def test_torque_mode_pulses_move_the_relaxed_arm(plant):
    from torchelbow.experiment.protocol import StretchController
    from torchelbow.sim.rollout import rollout

    pulses = pulse_train(start_s=0.1, period_s=0.3, width_s=0.05, amplitude_nm=-2.0, count=2)
    controller = StretchController(plant, TorqueProfile(pulses))
    state = plant.initial_state(1.5, 0.0, 0.0, batch_size=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rec = rollout(plant, state, controller=controller, n_steps=400)
    torque = rec.motor_torque[0]
    assert torque[:50].abs().max().item() == 0.0 and torque[60].item() == pytest.approx(-2.0)
    assert rec.q[0, -1].item() < 1.5  # negative torque extends the elbow


@pytest.mark.parametrize("backend", ["torch", "mujoco"])
def test_record_keeps_only_the_asked_fields(plant, backend):
    """``run_stretch(record=...)``: the asked series (and the time axis), the same numbers as a full
    record; the others are None; unknown names are errors naming the valid ones."""
    trials = [Trial(spasticity_preset("hybrid", 2.0), 90.0)]
    res = run_stretch(trials, SHORT, plant=plant, backend=backend, record=("q", "motor_torque"))
    rec = res.record
    assert rec.time is not None and rec.q is not None and rec.motor_torque is not None
    assert all(getattr(rec, f) is None for f in ("qdot", "qacc", "act", "ctrl", "muscle_force", "joint_torque"))
    full = run_stretch(trials, SHORT, plant=plant, backend=backend)
    assert torch.equal(rec.motor_torque, full.record.motor_torque) and torch.equal(rec.q, full.record.q)
    assert torch.equal(res.resistance_torque_nm, full.resistance_torque_nm)
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['torque'\].*motor_torque"):
        run_stretch(trials, SHORT, plant=plant, backend=backend, record=("q", "torque"))


class _NeverRun:
    """A Simulator that fails the test if anything is simulated: errors must come before any work."""

    name = "never"

    def __init__(self, plant):
        self.timestep, self.dtype, self.device = plant.timestep, plant.dtype, plant.device
        self.n_muscles, self.n_actuators, self.model = plant.n_muscles, plant.n_actuators, plant.model

    def rollout(self, *args, **kwargs):
        raise AssertionError("the simulator was called before the input was refused")


@pytest.mark.parametrize("protocol, velocity, match", [
    # issue 11 item 7: work that cannot finish, named with the number and the option
    # (durations and step counts of the step ramp: 0.8 + 80/v + 0.5 s)
    (StretchProtocol(ramp="step"), 0.01, r"trial 0 lasts 8001.3 s = 4,000,651 steps of 2 ms, above the limit of 500,000 "
                              r"steps per trial \(StretchProtocol.limits.max_steps_per_trial\); set by velocity 0.01"),
    (StretchProtocol(hold_before_s=1e5), 30.0, r"= 50,001,\d+ steps .*hold_before_s=100000"),
    (StretchProtocol(limits=WorkLimits(max_record_bytes=10**5), ramp="step"), 30.0,
     r"record of 1 trials × 1,985 steps would take .* GiB, above the limit .*max_record_bytes"),
    # item 7/8: reflex periods
    (StretchProtocol(reflex=ReflexConfig(period_s=0.003)), 30.0,
     r"reflex period_s=0.003 s must be a positive multiple of the plant timestep 0.002 s"),
    (StretchProtocol(reflex=ReflexConfig(period_s=100.0), ramp="step"), 30.0,
     r"reflex period_s=100 s is longer than the stretch of trial 0 \(2.66\d* s\)"),
    # item 10: a 0.01° stretch, refused before the analysis trips over it
    (StretchProtocol(start_deg=80.0, end_deg=80.01, ramp="step"), 90.0, r"lasts 0.111 ms, under 3 plant steps of 2 ms"),
    (StretchProtocol(ramp="ideal"), 30.0, r"ramp='ideal' must be one of \['recorded', 'smooth', 'step'\]"),
    (StretchProtocol(accel_time_s=-1.0), 30.0, r"accel_time_s must be > 0 s or None"),
    (StretchProtocol(force_threshold=1.5), 30.0, r"force_threshold \(λ_f\) must lie in \[0, 1\]"),
    (StretchProtocol(reflex_torque="plain"), 30.0, r"reflex_torque='plain' must be one of"),
    (StretchProtocol(passive_compensation="/nonexistent/table.csv"), 30.0, "passive_compensation: file not found"),
    (StretchProtocol(passive_compensation="yes"), 30.0, r"passive_compensation='yes': use None, 'model'"),
])
def test_options_are_refused_before_any_simulation(plant, protocol, velocity, match):
    with pytest.raises(ValueError, match=match):
        run_stretch([Trial(spasticity_preset("length", 1), velocity)], protocol, plant=plant,
                    simulator=_NeverRun(plant))


def test_a_trajectory_faster_than_the_robot_is_refused(plant, tmp_path):
    from torchelbow.control.trajectory import TrajectoryError

    traj = RecordedTrajectory((0.0, 0.1, 0.102, 0.3), (80.0, 80.0, 160.0, 160.0))  # 80° in 2 ms: 40,000 °/s
    with pytest.raises(TrajectoryError, match=r"asks the robot for 40000 deg/s .*max_velocity_deg_s=180"):
        run_stretch([Trial(spasticity_preset("none"), 30.0)], SHORT, plant=plant, trajectory=traj,
                    simulator=_NeverRun(plant))
    long = RecordedTrajectory((0.0, 1e5), (80.0, 81.0))  # a 100,000 s trajectory
    with pytest.raises(ValueError, match=r"50,000,001 steps .*max_steps_per_trial.*trajectory's length"):
        run_stretch([Trial(spasticity_preset("none"), 30.0)], SHORT, plant=plant, trajectory=long,
                    simulator=_NeverRun(plant))


def test_limits_are_documented_numbers_and_can_be_raised(plant):
    assert WorkLimits().max_steps_per_trial == 500_000 and WorkLimits().max_record_bytes == 16 * 2**30
    with pytest.raises(ValueError, match=r"WorkLimits.max_steps_per_trial must be a positive integer"):
        WorkLimits(max_steps_per_trial=0)
    from torchelbow.experiment.protocol import validate_stretch

    est = validate_stretch([Trial(spasticity_preset("none"), 30.0)] * 2, StretchProtocol(ramp="step"), plant)
    # the step ramp: 0.8 + 80/30 + 0.5 s = 3.9667 s → ceil(1983.3) + 1 = 1985 steps; 56 series values + the reference, 8 B each
    assert (est.n_trials, est.max_steps_per_trial, est.total_steps) == (2, 1985, 3970)
    assert est.record_bytes == 1985 * 2 * (6 + 6 * 6 + 2 * 7 + 1) * 8


@pytest.mark.parametrize("device, match", [
    ("foo", r"device='foo' is not a device; choose 'cpu' or 'cuda'"),
    ("mps", r"device='mps': torchelbow runs on 'cpu' or 'cuda' only"),
    ("xpu", r"device='xpu': torchelbow runs on 'cpu' or 'cuda' only"),
    ("meta", r"device='meta': torchelbow runs on 'cpu' or 'cuda' only"),
])
def test_device_is_checked_in_one_library_function(device, match):
    from torchelbow.conventions import resolve_device

    with pytest.raises(ValueError, match=match):
        resolve_device(device)
    with pytest.raises(ValueError, match=match):
        run_stretch([Trial(spasticity_preset("none"), 30.0)], SHORT, device=device)
    assert resolve_device(None) == torch.device("cpu") and resolve_device("cpu") == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only message")
def test_cuda_on_a_cpu_only_torch_is_refused():
    from torchelbow.conventions import resolve_device

    with pytest.raises(ValueError, match=r"device='cuda'.*(built without CUDA|no CUDA device is visible)"):
        resolve_device("cuda")


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int64, torch.complex128])
def test_unsupported_dtypes_are_refused(dtype):
    with pytest.raises(TypeError, match=r"dtype=torch\.\w+ is not supported; choose torch.float32 or torch.float64"):
        run_stretch([Trial(spasticity_preset("none"), 30.0)], SHORT, dtype=dtype)


# ---------------------------------------------------------------------------------------------- published profile
PUBLISHED_SHORT = dict(hold_before_s=0.1, hold_after_s=0.1)


def test_passive_calibration_matches_a_slow_reflexes_off_stretch(plant):
    """The model calibration (quasi-static limit of a slow stretch) against an actual slow
    stretch at 5 °/s: the robot's torque on the ramp minus the joint damping's b·θ̇."""
    from torchelbow.experiment.protocol import calibrate_passive_compensation

    proto = StretchProtocol(start_deg=120.0, end_deg=130.0, hold_before_s=0.2, hold_after_s=0.0, ramp="smooth",
                            accel_time_s=0.2)
    table = calibrate_passive_compensation(plant, proto)
    assert table.angle_range_deg == (115.0, 135.0)
    with torch.no_grad():
        slow = run_stretch([Trial(spasticity_preset("none"), 5.0)], proto, plant=plant)
    ramp = slow.on_ramp[0] & (slow.time_s[0] > 0.6)  # the plateau at 5 °/s
    measured = slow.resistance_torque_nm[0][ramp] - plant.damping * torch.deg2rad(slow.velocity_deg_s[0][ramp])
    err = (measured - table(slow.angle_deg[0][ramp])).abs().max().item()
    assert err < 0.1, err  # measured 0.050 N·m (the PI loop's ripple around the slow ramp; T_e here ≈ 1–3 N·m)


def test_compensation_moves_the_passive_torque_into_the_feedforward(plant):
    """Compensation changes neither the movement nor the reflex torque of a reflexes-off stretch
    beyond the stated tolerance; it takes the elastic torque off the feedback (PID) part."""
    from torchelbow.experiment.analysis import reflex_torque, reflex_torque_terms

    trials = grid_trials([spasticity_preset("none")], [30.0, 90.0])
    base = StretchProtocol.physiological(**PUBLISHED_SHORT)
    with torch.no_grad():
        off = run_stretch(trials, base, plant=plant)
        comp = run_stretch(trials, replace(base, passive_compensation="model"), plant=plant)
    assert off.compensation is None and comp.compensation is not None
    torch.testing.assert_close(comp.feedforward_torque_nm + comp.feedback_torque_nm, comp.resistance_torque_nm)
    ramp = off.on_ramp
    # on the ramp the movement is the same within the PI loop's changed tracking (measured 0.049°);
    # before it, compensation removes the start transient (the arm is held from t = 0: 0.47° less sag)
    assert (off.angle_deg - comp.angle_deg)[ramp].abs().max().item() < 0.1
    ts_off = reflex_torque(off, reflex_torque_terms(off, plant=plant)[0])
    ts_comp = reflex_torque(comp, reflex_torque_terms(comp, plant=plant)[0])
    # T_s of a reflexes-off stretch (≈ 0.11 N·m at 90 °/s, 0 at the baseline's 30 °/s) is unchanged:
    # measured max difference 1.6e-3 N·m
    assert (ts_off - ts_comp)[ramp].abs().max().item() < 0.01
    # the feedback part no longer carries the passive elastic torque: measured max 3.8 → 0.50 / 0.97 N·m
    for b in range(2):
        fb_off, fb_comp = (r.feedback_torque_nm[b][ramp[b]].abs().max().item() for r in (off, comp))
        assert fb_comp < 0.3 * fb_off, (b, fb_comp, fb_off)


def test_published_profile_replays_the_recordings_and_agrees_with_mujoco(plant):
    """Published profile (recorded 90 °/s trajectory, passive feed-forward, reflex every 20 ms with
    no delay): the torch plant and MuJoCo agree to round-off over the whole trial, every model."""
    proto = StretchProtocol.published()
    trials = grid_trials(MODELS, [90.0]) + [Trial(spasticity_preset("hybrid", 2.0, 0.35), 45.0)]
    with torch.no_grad():
        a = run_stretch(trials, proto, plant=plant)
    b = run_stretch(trials, proto, plant=plant, simulator="mujoco")
    assert a.profile == b.profile == "published"
    assert a.trajectory_source[:5] == ["recorded:stretch_90_deg_s.csv"] * 5 and a.trajectory_source[5] == "smooth ramp"
    assert torch.equal(a.time_s, b.time_s)
    valid = a.valid & ~(a.record.left_joint_range | b.record.left_joint_range).unsqueeze(1)
    for name in ("resistance_torque_nm", "feedback_torque_nm", "feedforward_torque_nm"):
        err = (getattr(a, name) - getattr(b, name))[valid].abs().max().item()
        assert err < 1e-9, (name, err)  # measured 2.7e-13 N·m (force G = 3, which runs to the limit)
    # the reflex is held for 20 ms (10 steps): excitation changes only at multiples of 10 steps
    exc = a.excitation[1, :, a.muscle_names.index("BIClong")]
    changes = torch.nonzero(exc[1:] != exc[:-1])[:, 0] + 1
    assert changes.numel() > 0 and bool((changes % 10 == 0).all())
    # recorded: holds at 80.17°, peaks near 160.5°
    assert a.reference_deg[0, 0].item() == pytest.approx(80.168, abs=1e-3)
    assert a.reference_deg[0, : int(a.n_steps[0])].max().item() == pytest.approx(160.5, abs=0.3)


def test_simulator_contract_and_progress(plant, plants):
    """Both simulators implement one contract; run_stretch(simulator=...) takes either (the names
    are shorthands, backend= an alias), and progress reaches the MuJoCo backend's rollout. A torch
    simulator whose plant's gravity is not the protocol's is refused."""
    from torchelbow.backends.mujoco import MujocoElbow
    from torchelbow.backends.simulator import Simulator, TorchSimulator

    assert isinstance(TorchSimulator(plant), Simulator) and isinstance(MujocoElbow(plant.model), Simulator)
    calls = []
    proto = StretchProtocol(start_deg=80.0, end_deg=90.0, hold_before_s=0.1, hold_after_s=0.1)
    trials = [Trial(spasticity_preset("hybrid", 2.0, 0.35), 60.0)]
    res = run_stretch(trials, proto, plant=plant, simulator=MujocoElbow(plant.model, gravity=False),
                      progress=lambda done, n: calls.append((done, n)))
    n = int(res.n_steps[0])
    assert res.backend == "mujoco" and calls[-1] == (n, n) and [c[0] for c in calls] == sorted({c[0] for c in calls})
    alias = run_stretch(trials, proto, plant=plant, backend="mujoco")
    assert torch.equal(alias.resistance_torque_nm, res.resistance_torque_nm)
    with pytest.raises(ValueError, match=r"give simulator= or backend=, not both"):
        run_stretch(trials, proto, plant=plant, simulator="torch", backend="mujoco")
    with pytest.raises(TypeError, match=r"simulator must be 'torch', 'mujoco' or a Simulator"):
        run_stretch(trials, proto, plant=plant, simulator=object())
    with pytest.raises(ValueError, match=r"the simulator's plant has gravity True, the protocol False"):
        run_stretch(trials, proto, plant=plant, simulator=TorchSimulator(plants[True]))


@pytest.mark.parametrize("profile", ["step", "published", "physiological"])
def test_float32_follows_float64_through_whole_trials(profile):
    """float32 vs float64 robot torque over whole closed-loop trials (holds included) at 40, 50, 80
    and 90 °/s (the step ramp ends on the 2 ms grid at 40, 50, 80). Once 5.06 N·m apart at one step
    (step ramp, 50 °/s): the float32 clock k·h put the ramp's end a step early; with a float64 clock,
    1.57 N·m (physiological, 10 °/s): a float32 wrap of BRA jumped 2.7 cm next to its switch
    (tests/test_paths.py). What is left is float32 round-off of the state through the PID: measured
    max 1.3e-4 N·m (published), 3.7e-3 (step; velocity model at 80-90 °/s, where it reaches the
    robot's 30 N·m), 1.7e-2 (physiological, hybrid 90 °/s; q within 4e-5 rad)."""
    protocol = StretchProtocol(ramp="step") if profile == "step" else protocol_profile(profile)
    trials = grid_trials([spasticity_preset("hybrid", 2.0), spasticity_preset("velocity", 2.0)], (40.0, 50.0, 80.0, 90.0))
    r64 = run_stretch(trials, protocol, dtype=torch.float64, record=("motor_torque",))
    r32 = run_stretch(trials, protocol, dtype=torch.float32, record=("motor_torque",))
    assert r32.record.motor_torque.dtype == torch.float32 and r32.record.time.dtype == torch.float32
    assert torch.equal(r32.record.time, r64.record.time.float())  # one clock, stored in the plant's dtype
    diff = (r64.record.motor_torque - r32.record.motor_torque.double()).abs()
    print(profile, "float32 vs float64 robot torque, max per trial (N·m):", diff.amax(1).tolist())
    assert float(diff.max()) <= {"step": 1e-2, "published": 1e-3, "physiological": 5e-2}[profile], diff.amax(1).tolist()
