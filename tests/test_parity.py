"""The torch plant equals MuJoCo step for step (docs/physics.md §2), in float64, gravity on and off.

Three kinds of check, each against :class:`~torchelbow.backends.mujoco.MujocoElbow` (MuJoCo's own ``mj_step``):

* one step from random states over the whole joint range with random controls (hypothesis):
  muscle length, velocity, moment, actuator forces, joint torque, qacc and the next state;
* open-loop rollouts of 1000 steps (2 s) under random smooth controls (sums of sinusoids:
  muscles in [0, 0.9], exo ctrl within ±0.8, i.e. ±6.8 N·m); rollouts whose joint angle
  leaves the joint range on the MuJoCo path are filtered out before the comparison (MuJoCo's
  soft joint limit is not modelled by the torch plant);
* a closed loop: the same torch PD controller ``f(obs) -> ctrl`` drives the exo on both backends
  to track a sinusoid.

Measured maxima (mujoco 4.0.1, torch 2.13, x86-64; 4000 random one-step states, ~200 rollouts of
1000 steps, seeds 1-2) are in the comments; tolerances are 10-100x those. Errors are float64
round-off (different operation order in kinematics and wrapping) amplified by the muscle force
curves (|dF/dL| up to ~1e5 N/m) and accumulated over the steps. One caveat: within ~1e-6 rad of
a wrap switch the tendon length itself differs by up to 3.8e-10 m (tests/test_paths.py); a
rollout step landing there (probability ~1e-4 per crossing) would raise the force error to ~1e-5 N.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

import torchelbow
from validate.parity import (PARITY_KEYS, VERSION_KEYS, near_switch_length_tolerance, run_parity, smooth_controls,
                             switch_distance, switch_radius)

Q_MIN, Q_MAX = 0.0, 2.26893

# one step (measured max over 4000 random states)
TOL_STEP = {
    "muscle_length": 5e-13,  # m, measured 1.7e-14
    "muscle_velocity": 1e-13,  # m/s, measured 3.1e-15
    "muscle_moment": 1e-14,  # m/rad, measured 3.1e-16
    "actuator_force": 5e-10,  # N, measured 1.7e-11 (forces up to 1.1e3 N)
    "joint_torque": 5e-11,  # N·m, measured 8.2e-13
    "qacc": 5e-10,  # rad/s², measured 9.2e-12 (|qacc| up to 8e2)
    "q": 1e-14,  # rad, measured 4.4e-16
    "qdot": 1e-12,  # rad/s, measured 1.9e-14
    "act": 1e-15,  # measured 0 (the same arithmetic)
    "ctrl": 0.0,  # the clamp is exact
}
# rollouts of 1000 steps (measured max over ~200 rollouts)
TOL_ROLLOUT = {
    "q": 2e-11,  # rad, measured 6.0e-13
    "qdot": 1e-10,  # rad/s, measured 1.8e-12
    "act": 1e-14,  # measured 0
    "muscle_length": 1e-12,  # m, measured 4.0e-14
    "muscle_moment": 5e-13,  # m/rad, measured 1.9e-14
    "muscle_force": 1e-8,  # N, measured 2.2e-10
    "joint_torque": 5e-10,  # N·m, measured 7.1e-12
    "qacc": 5e-9,  # rad/s², measured 7.5e-11
}
# Next to a wrap switch (within SWITCH_WINDOW_RAD of the angle where a tendon starts or stops
# wrapping) the wrapped path's arc angle is acos of a cosine within round-off of 1: acos(1 - e) is
# ~sqrt(2 e), so the cosine's last-bit differences between MuJoCo's and torch's arithmetic become
# radius * sqrt(2 * ulps * eps) of tendon length there (validate.parity.near_switch_length_tolerance,
# also tests/test_paths.py's bound; TRI_wrap, 1.6 cm: 3.4e-10 m for one ulp;
# measured 3.2e-10 m at 2e-8 rad from the switch, 1.9e-12 m at 5e-7 rad, 1.9e-13 m at 1e-5 rad, 5e-14 m
# at 5e-5 rad; the force, ~6.5e3 N per m of length, meets the one-step 5e-10 N at ~5e-5 rad).
# Rollouts that come that close are compared by test_geometry_next_to_the_wrap_switches instead.
SWITCH_WINDOW_RAD = 1e-4
# one step within SWITCH_WINDOW_RAD of a switch: the length error's effect on the rest (measured up to
# 9.8e-13 m/rad, 2.1e-6 N, 7.2e-8 N·m, 7.5e-7 rad/s² over 2,800 angles per switch, activation 0.1–0.3)
TOL_NEAR_SWITCH = {
    "muscle_moment": 5e-12,  # m/rad
    "actuator_force": 1e-5,  # N
    "joint_torque": 3e-7,  # N·m
    "qacc": 3e-6,  # rad/s²
}


def _far_from_switches(q: torch.Tensor, switches: list[dict]) -> torch.Tensor:
    """(B,) rollouts whose angle ``q`` (B, T) never comes within SWITCH_WINDOW_RAD of a wrap switch."""
    return torch.as_tensor((switch_distance(q.numpy(), switches) >= SWITCH_WINDOW_RAD).all(1))


# closed loop (PD on the exo), 1000 steps, fixed inputs (measured max over both gravity settings)
TOL_CLOSED = {
    "q": 5e-13,  # rad, measured 3.3e-15
    "qdot": 2e-12,  # rad/s, measured 1.5e-14
    "ctrl": 2e-12,  # exo ctrl = PD torque / 8.5, measured 1.0e-14
    "muscle_force": 1e-9,  # N, measured 7.2e-12
    "joint_torque": 2e-11,  # N·m, measured 1.5e-13
}


def _max_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.detach().double() - b.detach().double()).abs().max())


def _assert_within(errors: dict[str, float], tols: dict[str, float], what: str) -> None:
    bad = {k: (errors[k], tols[k]) for k in tols if errors[k] > tols[k]}
    assert not bad, f"{what}: errors above tolerance (err, tol): {bad}"


# --------------------------------------------------------------------------- one step
finite = dict(allow_nan=False, allow_infinity=False)


def _step_errors(res, ref) -> dict[str, float]:
    """Max errors of one torch step (``plant.step``) against the MuJoCo backend's one-step rollout."""
    obs = res.observation
    return {
        "muscle_length": _max_err(obs.muscle_length, ref.muscle_length[:, 0]),
        "muscle_velocity": _max_err(obs.muscle_velocity, ref.muscle_velocity[:, 0]),
        "muscle_moment": _max_err(obs.muscle_moment, ref.muscle_moment[:, 0]),
        "actuator_force": _max_err(res.actuator_force, ref.actuator_force[:, 0]),
        "joint_torque": _max_err(res.joint_torque, ref.joint_torque[:, 0]),
        "qacc": _max_err(res.qacc, ref.qacc[:, 0]),
        "q": _max_err(res.next_state.q, ref.final_state.q),
        "qdot": _max_err(res.next_state.qdot, ref.final_state.qdot),
        "act": _max_err(res.next_state.act, ref.final_state.act),
        "ctrl": _max_err(res.ctrl, ref.ctrl[:, 0]),
    }


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    gravity=st.booleans(),
    q=st.floats(Q_MIN, Q_MAX, **finite),
    qdot=st.floats(-10.0, 10.0, **finite),
    act=st.lists(st.floats(0.0, 1.0, **finite), min_size=6, max_size=6),
    excitation=st.lists(st.floats(-0.1, 1.1, **finite), min_size=6, max_size=6),
    exo=st.floats(-3.0, 3.0, **finite),
)
def test_one_step(plants, mujocos, wrap_switches, gravity, q, qdot, act, excitation, exo):
    plant, mj = plants[gravity], mujocos[gravity]
    # next to a wrap switch the geometry is ill-conditioned: test_geometry_next_to_the_wrap_switches
    assume(bool(_far_from_switches(torch.tensor([[q]], dtype=torch.float64), wrap_switches)))
    T = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    state = torchelbow.PlantState(T([q]), T([qdot]), T([act]))
    ctrl = plant.make_ctrl(T([excitation]), T([exo]))
    with torch.no_grad():
        res = plant.step(state, ctrl)
    errors = _step_errors(res, mj.rollout(state, ctrl.unsqueeze(1)))
    _assert_within(errors, TOL_STEP, f"one step at q={q!r}, gravity={gravity}")


def test_one_step_batch_matches_mujoco_with_gravity_difference(plants, mujocos):
    """A fixed batch: the gravity setting matters (non-trivial check) and both settings agree."""
    q = torch.linspace(0.05, 2.2, 9, dtype=torch.float64)
    state = torchelbow.PlantState(q, torch.zeros(9, dtype=torch.float64), torch.full((9, 6), 0.2, dtype=torch.float64))
    ctrl = plants[False].make_ctrl(torch.full((9, 6), 0.3, dtype=torch.float64), torch.zeros(9, dtype=torch.float64))
    qacc = {}
    for g in (False, True):
        with torch.no_grad():
            res = plants[g].step(state, ctrl)
        ref = mujocos[g].rollout(state, ctrl.unsqueeze(1))
        assert _max_err(res.qacc, ref.qacc[:, 0]) <= TOL_STEP["qacc"]
        qacc[g] = res.qacc
    assert _max_err(qacc[True], qacc[False]) > 1.0  # gravity changes qacc by rad/s² amounts


# --------------------------------------------------------------------------- open loop
def _rollout_errors(rec, ref, keep) -> dict[str, float]:
    out = {}
    for k in ("q", "qdot", "act", "muscle_length", "muscle_moment", "muscle_force", "joint_torque", "qacc"):
        a, b = getattr(rec, k)[keep], getattr(ref, k)[keep]
        if k in ("q", "qdot", "act"):  # include the state after the last step
            a = torch.cat([a, getattr(rec.final_state, k)[keep].unsqueeze(1)], 1)
            b = torch.cat([b, getattr(ref.final_state, k)[keep].unsqueeze(1)], 1)
        out[k] = _max_err(a, b)
    return out


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    gravity=st.booleans(),
    muscle_max=st.floats(0.05, 0.45, **finite),
    exo_amp=st.floats(0.0, 0.8, **finite),
    n_sines=st.integers(1, 4),
)
@example(seed=761861982, gravity=True, muscle_max=0.12062068684291154, exo_amp=0.32013622715763423, n_sines=2)
def test_open_loop_smooth_controls(plants, mujocos, wrap_switches, seed, gravity, muscle_max, exo_amp, n_sines):
    plant, mj = plants[gravity], mujocos[gravity]
    rng = np.random.default_rng(seed)
    B, T = 4, 1000
    ctrl = smooth_controls(plant, B, T, rng, muscle_max=muscle_max, exo_amp=exo_amp, n_sines=n_sines)
    assert ctrl.shape == (B, T, plant.n_actuators)
    muscles = ctrl[:, :, plant.muscle_ctrl_index]
    assert float(muscles.min()) >= 0.0 and float(muscles.max()) <= 2 * muscle_max + 1e-12
    q0 = torch.as_tensor(rng.uniform(0.25, 2.0, B), dtype=torch.float64)
    state = torchelbow.PlantState(q0, torch.zeros(B, dtype=torch.float64), muscles[:, 0].clone())
    ref = mj.rollout(state, ctrl)  # cheap: screen first, then run the torch plant on the survivors
    # (the example above: a step 3e-7 rad from BRA's wrap switch, 8.1e-12 m of BRA length apart)
    keep = ~ref.left_joint_range & _far_from_switches(torch.cat([ref.q, ref.final_state.q[:, None]], 1), wrap_switches)
    assume(bool(keep.any()))
    idx = keep.nonzero()[:, 0]
    sub = torchelbow.PlantState(*(x[idx] for x in state))
    with torch.no_grad():
        rec = torchelbow.rollout(plant, sub, ctrl[idx])
    ref = mj.rollout(sub, ctrl[idx])
    assert not bool(rec.left_joint_range.any())
    errors = _rollout_errors(rec, ref, slice(None))
    print(f"open loop (gravity={gravity}, {len(idx)} of {B} in range): " + ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    _assert_within(errors, TOL_ROLLOUT, "open-loop rollout")


@pytest.mark.parametrize("gravity", [False, True])
def test_geometry_next_to_the_wrap_switches(plants, mujocos, wrap_switches, model, gravity):
    """One step at 2,800 angles within SWITCH_WINDOW_RAD of each switch (linear, and logarithmic down
    to 1e-15 rad on both sides): the tendon lengths agree within the conditioning bound of the arc's
    acos, the rest within TOL_NEAR_SWITCH; just outside the window, within the one-step tolerances."""
    plant, mj = plants[gravity], mujocos[gravity]
    for s in wrap_switches:
        q0 = 0.5 * (s["below"] + s["above"])
        near = np.concatenate([q0 + np.linspace(-SWITCH_WINDOW_RAD, SWITCH_WINDOW_RAD, 2001),
                               q0 + np.logspace(-15, -4, 400), q0 - np.logspace(-15, -4, 400)])
        outside = q0 + np.concatenate([np.linspace(1, 10, 50), -np.linspace(1, 10, 50)]) * SWITCH_WINDOW_RAD
        length_bound = float(near_switch_length_tolerance(0.0, switch_radius(model, [s])))  # the window's worst
        for qs, tols in ((near, {"muscle_length": length_bound, **TOL_NEAR_SWITCH}), (outside, TOL_STEP)):
            q = torch.as_tensor(qs, dtype=torch.float64)
            B = q.shape[0]
            state = torchelbow.PlantState(q, torch.zeros(B, dtype=torch.float64), torch.full((B, 6), 0.3, dtype=torch.float64))
            ctrl = plant.make_ctrl(torch.full((B, 6), 0.3, dtype=torch.float64), torch.zeros(B, dtype=torch.float64))
            with torch.no_grad():
                res = plant.step(state, ctrl)
            errors = _step_errors(res, mj.rollout(state, ctrl.unsqueeze(1)))
            where = "within" if qs is near else "just outside"
            print(f"{s['tendons']} {where} {SWITCH_WINDOW_RAD:g} rad: " + ", ".join(f"{k} {errors[k]:.1e}" for k in tols))
            _assert_within(errors, tols, f"{where} the window of the switch at {q0:.6f}")


def test_open_loop_crosses_both_wrap_switches(plants, mujocos, wrap_switches):
    """A fixed sweep between the joint ends through both wrap switches (BRA ~0.78, triceps ~1.24)."""
    plant, mj = plants[False], mujocos[False]
    T = 1000
    t = torch.arange(T, dtype=torch.float64) * plant.timestep
    exo = (0.3 * torch.sin(2 * math.pi * 1.0 * t)).expand(2, T)  # ±2.55 N·m at 1 Hz: q in ~[0.06, 1.52]
    ctrl = plant.make_ctrl(torch.full((2 * T, 6), 0.02, dtype=torch.float64), exo.reshape(-1)).reshape(2, T, -1)
    state = plant.initial_state(torch.tensor([1.0, 1.02], dtype=torch.float64), 0.0, 0.02)
    with torch.no_grad():
        rec = torchelbow.rollout(plant, state, ctrl)
    ref = mj.rollout(state, ctrl)
    assert not bool(rec.left_joint_range.any()) and not bool(ref.left_joint_range.any())
    for s in wrap_switches:  # every switch is crossed, by each rollout
        assert (rec.q.min(1).values < s["below"]).all() and (rec.q.max(1).values > s["above"]).all()
    errors = _rollout_errors(rec, ref, slice(None))
    print("switch-crossing rollout: " + ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    _assert_within(errors, TOL_ROLLOUT, "switch-crossing rollout")


# --------------------------------------------------------------------------- closed loop
class SinePD:
    """Exo PD tracking q_ref(t) = 1.1 + 0.6 sin(2π 0.5 t) with light co-contraction: a plain
    ``f(obs) -> ctrl`` written with torch ops (the same callable drives both backends)."""

    def __init__(self, plant, kp=60.0, kd=3.0, excitation=0.05):
        self.plant, self.kp, self.kd, self.excitation = plant, kp, kd, excitation

    def __call__(self, obs):
        w = 2 * math.pi * 0.5
        q_ref = 1.1 + 0.6 * torch.sin(w * obs.time)
        qdot_ref = 0.6 * w * torch.cos(w * obs.time)
        torque = self.kp * (q_ref - obs.q) + self.kd * (qdot_ref - obs.qdot)
        gear = float(self.plant.motor_gear[0])
        excitation = torch.full_like(obs.act, self.excitation)
        return self.plant.make_ctrl(excitation, torque / gear)


@pytest.mark.parametrize("gravity", [False, True])
def test_closed_loop_pd(plants, mujocos, gravity):
    plant, mj = plants[gravity], mujocos[gravity]
    controller = SinePD(plant)
    state = plant.initial_state(torch.tensor([0.9, 1.3], dtype=torch.float64), 0.0, 0.05)
    with torch.no_grad():
        rec = torchelbow.rollout(plant, state, controller=controller, n_steps=1000)
    ref = mj.rollout(state, controller=controller, n_steps=1000)
    assert not bool(rec.left_joint_range.any()) and not bool(ref.left_joint_range.any())
    q_ref = 1.1 + 0.6 * torch.sin(2 * math.pi * 0.5 * rec.time)
    assert float((rec.q - q_ref)[:, 250:].abs().max()) < 0.1  # it tracks (after the transient)
    errors = {
        "q": _max_err(torch.cat([rec.q, rec.final_state.q[:, None]], 1), torch.cat([ref.q, ref.final_state.q[:, None]], 1)),
        "qdot": _max_err(rec.qdot, ref.qdot),
        "ctrl": _max_err(rec.ctrl, ref.ctrl),
        "muscle_force": _max_err(rec.muscle_force, ref.muscle_force),
        "joint_torque": _max_err(rec.joint_torque, ref.joint_torque),
    }
    print(f"closed loop (gravity={gravity}): " + ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    _assert_within(errors, TOL_CLOSED, "closed-loop PD")


# --------------------------------------------------------------------------- the sweep
def test_parity_sweep_smoke():
    details: dict = {}
    out = run_parity(n_states=8, n_rollouts=2, n_steps=100, seed=3, details=details)
    assert list(out) == list(PARITY_KEYS) + list(VERSION_KEYS)
    for k in PARITY_KEYS:
        assert isinstance(out[k], float) and math.isfinite(out[k]) and out[k] >= 0.0, k
    assert isinstance(out["mujoco_version"], str) and isinstance(out["torch_version"], str)
    assert out["tendon_length_m"] < 1e-12 and out["rollout_q_rad"] < 1e-11 and out["actuator_force_n"] < 1e-8
    assert set(details) >= {"gravity_off", "gravity_on"}
    # fixed and seeded: the same numbers again
    assert run_parity(n_states=8, n_rollouts=2, n_steps=100, seed=3) == out


def test_rollout_inputs_are_regenerated_not_dropped(plant, mujocos):
    """Candidates leaving the joint range are replaced deterministically by later draws."""
    from validate.parity import in_range_rollout_inputs

    rng = np.random.default_rng(0)
    # strong muscles and a big exo: many candidates leave the range
    state, ctrl, rejected = in_range_rollout_inputs(plant, mujocos[False], 4, 300, rng, muscle_max=0.5, exo_amp=3.0)
    assert state.q.shape == (4,) and ctrl.shape == (4, 300, plant.n_actuators)
    assert rejected > 0
    assert not bool(mujocos[False].rollout(state, ctrl).left_joint_range.any())
    state2, ctrl2, rejected2 = in_range_rollout_inputs(plant, mujocos[False], 4, 300, np.random.default_rng(0),
                                                       muscle_max=0.5, exo_amp=3.0)
    assert torch.equal(ctrl, ctrl2) and torch.equal(state.q, state2.q) and rejected == rejected2


def test_validate_cli_writes_exact_keys(tmp_path, capsys):
    import json

    from validate.__main__ import main

    path = tmp_path / "out" / "parity.json"
    assert main(["parity", "--states", "4", "--rollouts", "2", "--steps", "20", "--seed", "1", "--json", str(path)]) == 0
    data = json.loads(path.read_text())
    assert list(data) == list(PARITY_KEYS) + list(VERSION_KEYS)
    assert all(isinstance(data[k], float) for k in PARITY_KEYS)
    printed = capsys.readouterr().out
    assert all(k in printed for k in PARITY_KEYS) and "max |torch - mujoco|" in printed


# --------------------------------------------------------------------------- closed-loop stretches
# Whole trials (holds included) of the stretch experiment, every model in one batch, torch vs the
# MuJoCo backend, over random protocols. Velocities of 10, 20, 40, 50, 80 °/s over 10–80° spans put
# the ramp's end exactly on the 2 ms grid, where a clock that drifts by one ulp ends the ramp one
# step late (issue 11: 4.05 N·m at step 1400 of the 40 °/s default stretch).
# Measured max over the examples below (mujoco 4.0.1, torch 2.13.0+cpu): torque 6.5e-13 N·m, q 6.7e-16 rad,
# excitation 1.8e-14 (published 75.5 °/s, smooth ramp); 133 s for the 12 examples on 2 busy cores.
TOL_STRETCH = {"torque_nm": 1e-9, "q_rad": 1e-11, "excitation": 1e-9}
STRETCH_MODELS = [("none", 0.0, None), ("length", 2.0, None), ("velocity", 2.0, None), ("force", 3.0, None),
                  ("hybrid", 2.0, 0.35)]
GRID_VELOCITIES = [10.0, 20.0, 40.0, 50.0, 80.0]


@st.composite
def stretch_protocols(draw):
    """(protocol, velocity, recorded): a custom protocol (step ramp, or the same ramp as a recording
    when ``recorded``), the physiological profile (smooth ramp) or the published one (the shipped
    90 °/s recording, or the smooth ramp at a velocity without one; feed-forward on, 20 ms hold),
    with random angles, holds, delays and update periods."""
    from torchelbow.control.reflex import ReflexConfig
    from torchelbow.experiment.protocol import StretchProtocol

    profile = draw(st.sampled_from(["custom", "custom", "physiological", "published"]))
    if profile == "published":
        velocity = draw(st.sampled_from([90.0, 75.5]))
        hold_after = draw(st.floats(0.0, 0.1, **finite))
        return StretchProtocol.published(hold_before_s=0.1, hold_after_s=hold_after), velocity, False
    velocity = draw(st.sampled_from(GRID_VELOCITIES) | st.floats(5.0, 120.0, **finite))
    spans = [s for s in (10.0, 20.0, 40.0, 80.0) if s / velocity <= 0.8] or [0.8 * velocity]
    span = draw(st.sampled_from(spans))
    start = draw(st.sampled_from([80.0, 90.0]) | st.floats(70.0, 100.0, **finite))
    hold_before = draw(st.sampled_from([0.0, 0.1, 0.2]) | st.floats(0.0, 0.25, **finite))
    hold_after = draw(st.sampled_from([0.0, 0.1]) | st.floats(0.0, 0.15, **finite))
    delay = draw(st.sampled_from([0.0, 0.03]) | st.floats(0.0, 0.05, **finite))
    ramp_steps = int(span / velocity / 0.002)
    period_steps = draw(st.sampled_from([None, min(10, ramp_steps)]) | st.integers(1, min(12, ramp_steps)))
    reflex = ReflexConfig(delay_s=delay, period_s=None if period_steps is None else period_steps * 0.002)
    geometry = dict(start_deg=start, end_deg=start + span, hold_before_s=hold_before, hold_after_s=hold_after,
                    reflex=reflex)
    if profile == "physiological":
        accel = draw(st.none() | st.floats(0.01, span / velocity, **finite))
        return StretchProtocol.physiological(**geometry, accel_time_s=accel), velocity, False
    # the step ramp: its corners on the 2 ms grid are what this case checks (and _recorded_ramp copies it)
    return StretchProtocol(**geometry, ramp="step"), velocity, draw(st.booleans())


def _recorded_ramp(protocol, velocity):
    """The protocol's ramp as a recording sampled every 2 ms (times printed with 4 decimals, as in the
    shipped robot recordings): the ramp's corners then fall on grid times parsed from text."""
    from torchelbow.control.trajectory import RecordedTrajectory

    duration = protocol.hold_before_s + (protocol.end_deg - protocol.start_deg) / velocity + protocol.hold_after_s
    times = [float(f"{k * 0.002:.4f}") for k in range(int(duration / 0.002) + 2)]
    ramp_start = protocol.hold_before_s
    angles = [protocol.start_deg + velocity * min(max(t - ramp_start, 0.0), (protocol.end_deg - protocol.start_deg)
                                                 / velocity) for t in times]
    return RecordedTrajectory(tuple(times), tuple(angles))


def _grid_case(hold_before, span, velocity, recorded, **reflex):
    from torchelbow.control.reflex import ReflexConfig
    from torchelbow.experiment.protocol import StretchProtocol

    return (StretchProtocol(start_deg=80.0, end_deg=80.0 + span, hold_before_s=hold_before, hold_after_s=0.1,
                            reflex=ReflexConfig(**reflex), ramp="step"), velocity, recorded)


@settings(max_examples=10, deadline=None, derandomize=True, print_blob=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(case=stretch_protocols())
# ramp ends at 0.3 s and 0.6 s = steps 150 and 300, where MuJoCo's accumulated clock (d.time += h)
# is one ulp early: the old clock failed both by 5.06 N·m (robot torque, step 150 / 300)
@example(case=_grid_case(0.1, 10.0, 50.0, False))
@example(case=_grid_case(0.2, 20.0, 50.0, False, delay_s=0.0, period_s=0.02))
def test_closed_loop_stretch_whole_trials_agree(plant, mujocos, case):
    from torchelbow.control.reflex import spasticity_preset
    from torchelbow.experiment.protocol import Trial, run_stretch

    protocol, velocity, recorded = case
    trials = [Trial(spasticity_preset(m, g, lam), velocity) for m, g, lam in STRETCH_MODELS]
    trajectory = _recorded_ramp(protocol, velocity) if recorded else None
    with torch.no_grad():
        a = run_stretch(trials, protocol, plant=plant, trajectory=trajectory)
    b = run_stretch(trials, protocol, plant=plant, trajectory=trajectory, backend="mujoco")
    assert torch.equal(a.n_steps, b.n_steps) and torch.equal(a.time_s, b.time_s)  # one clock
    keep = ~(a.record.left_joint_range | b.record.left_joint_range)
    assert bool(keep[0])  # the reflexes-off trial always stays in range
    valid = a.valid & keep.unsqueeze(1)
    errors = {"torque_nm": max(_max_err(a.resistance_torque_nm[valid], b.resistance_torque_nm[valid]),
                               _max_err(a.feedback_torque_nm[valid], b.feedback_torque_nm[valid])),
              "q_rad": _max_err(a.record.q[valid], b.record.q[valid]),
              "excitation": _max_err(a.excitation[valid], b.excitation[valid])}
    print(f"closed-loop stretch {protocol.profile} {velocity:g} deg/s ({a.trajectory_source[0]}): "
          + ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    _assert_within(errors, TOL_STRETCH, f"closed-loop stretch at {velocity} deg/s ({protocol})")


@pytest.mark.parametrize("period_s", [None, 0.006])
def test_closed_loop_stretch_with_per_muscle_delays_agrees(plant, period_s):
    """A (B, R) reflex delay (one per trial and reflex muscle, fractional ones included): the same
    torch controller on the torch plant and on MuJoCo, every spasticity model, whole trials within
    TOL_STRETCH (the random-protocol test's tolerances). Measured (mujoco 4.0.1, torch 2.13.0+cpu):
    torque 9.9e-14 N·m, q 2.2e-16 rad, excitation 2.0e-15; 4 s for both cases."""
    from torchelbow.control.reflex import ReflexConfig, spasticity_preset
    from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch

    delays = torch.tensor([[0.0, 0.005, 0.030], [0.013, 0.0, 0.0071], [0.0238, 0.04, 0.002],
                           [0.03, 0.0155, 0.0], [0.0091, 0.027, 0.0183]], dtype=torch.float64)
    protocol = StretchProtocol(start_deg=80.0, end_deg=100.0, hold_before_s=0.1, hold_after_s=0.1, ramp="step",
                               reflex=ReflexConfig(delay_s=delays, period_s=period_s))
    trials = [Trial(spasticity_preset(m, g, lam), 50.0) for m, g, lam in STRETCH_MODELS]
    with torch.no_grad():
        a = run_stretch(trials, protocol, plant=plant)
    b = run_stretch(trials, protocol, plant=plant, backend="mujoco")
    assert torch.equal(a.n_steps, b.n_steps)
    assert not bool((a.record.left_joint_range | b.record.left_joint_range).any())
    valid = a.valid
    errors = {"torque_nm": max(_max_err(a.resistance_torque_nm[valid], b.resistance_torque_nm[valid]),
                               _max_err(a.feedback_torque_nm[valid], b.feedback_torque_nm[valid])),
              "q_rad": _max_err(a.record.q[valid], b.record.q[valid]),
              "excitation": _max_err(a.excitation[valid], b.excitation[valid])}
    print("closed-loop stretch, per-muscle delays: " + ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    assert float(a.excitation[1:].abs().max()) > 0.01  # the reflexes are on
    _assert_within(errors, TOL_STRETCH, f"closed-loop stretch with per-muscle delays (period_s={period_s})")
