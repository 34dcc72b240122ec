"""Gradients of the torch plant: ``torch.autograd.gradcheck`` (float64) and a rollout-loss gradient
checked against a central finite difference computed on the MuJoCo path.

States are chosen away from the plant's non-smooth points, where finite differences are not
valid: wrap switches (q = 0.78 and 1.24 rad), the FL/FP piece boundaries (normalised lengths
lmin, (lmin+1)/2, 1, (1+lmax)/2, lmax; >= 0.036 from every boundary here), the FV boundary
V = 0 (|V| >= 0.003; FV is C1 there anyway), the activation rate's switch between the activation
and deactivation time constants at u = act (|u - act| >= 0.007 over the horizon) and the control
clamp at [0.001, 1] (see ``test_inputs_are_away_from_kinks``).

Muscle parameters are buffers of the plant (``plant.force``, ``plant.fpmax``, ...). To
differentiate with respect to one, assign a tensor that requires grad (a buffer may hold one) or
an ``nn.Parameter`` (it then becomes a parameter of the module); derived quantities follow
because the plant derives them on every use (``plant.optimal_length`` from ``lengthrange`` and
``range_``).

Results recorded (mujoco 4.0.1, torch 2.13, x86-64): every gradcheck passes with the default
tolerances (atol 1e-5, rtol 1e-3); the rollout-loss gradient agrees with MuJoCo's central
difference (h = 1e-5) to 6.0e-10 relative (gravity off: 5.0e-11 exo, 6.0e-10 excitation; on:
5.7e-11, 1.0e-10).
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

import torchelbow
from torchelbow.sim.muscle import normalized_length, normalized_velocity

F64 = torch.float64
N_STEPS = 20  # rollout gradchecks
LOSS_STEPS = 150  # 0.3 s for the loss gradient
RTOL_LOSS_FD = 1e-8  # autograd vs central difference of the loss, measured 6.0e-10 (relative)


def T(x):
    return torch.tensor(x, dtype=F64)


@pytest.fixture(scope="module")
def gplant(model):
    """A plant of this module's own (tests here replace its buffers)."""
    return torchelbow.ElbowPlant(model, gravity=True, dtype=F64)


def _inputs(plant):
    q = T([1.0, 1.6])
    qdot = T([0.3, -0.4])
    act = T([[0.2, 0.3, 0.4, 0.5, 0.35, 0.25], [0.6, 0.5, 0.3, 0.2, 0.45, 0.55]])
    excitation = T([[0.5, 0.1, 0.7, 0.9, 0.05, 0.6], [0.2, 0.8, 0.6, 0.5, 0.9, 0.1]])
    ctrl = plant.make_ctrl(excitation, T([0.4, -0.7]))
    return q, qdot, act, ctrl


def test_inputs_are_away_from_kinks(gplant, wrap_switches):
    """Along the whole 20-step rollouts used below (and so at the one-step inputs too)."""
    q, qdot, act, ctrl = _inputs(gplant)
    with torch.no_grad():
        rec = torchelbow.rollout(gplant, torchelbow.PlantState(q, qdot, act), ctrl[:, None].expand(2, N_STEPS, -1))
        L = normalized_length(rec.muscle_length, gplant.lengthrange, gplant.range_, gplant.optimal_length)
        V = normalized_velocity(rec.muscle_velocity, gplant.optimal_length, gplant.vmax)
    for s in wrap_switches:
        assert float((rec.q - s["below"]).abs().min()) > 0.1  # measured 0.148
    lmin, lmax = gplant.lmin, gplant.lmax
    dist_L = min(float((L - b).abs().min()) for b in (lmin, 0.5 * (lmin + 1), torch.ones_like(lmin), 0.5 * (1 + lmax), lmax))
    gap = (rec.ctrl[:, :, gplant.muscle_ctrl_index] - rec.act).abs()
    print(f"min distance of L to a piece boundary {dist_L:.3f}, min |V| {float(V.abs().min()):.2e}, "
          f"min |u - act| {float(gap.min()):.3f}")
    assert dist_L > 0.02  # measured 0.036
    assert float(V.abs().min()) > 1e-4 and float((V + 1).abs().min()) > 0.5  # measured |V| >= 3e-3
    assert float(gap.min()) >= 0.005  # measured 0.007; finite differences use steps of ~1e-6
    assert float(rec.ctrl[:, :, gplant.muscle_ctrl_index].min()) > 0.001  # clamp inactive


def test_gradcheck_one_step(gplant):
    q, qdot, act, ctrl = (x.clone().requires_grad_() for x in _inputs(gplant))

    def step(q, qdot, act, ctrl):
        r = gplant.step(torchelbow.PlantState(q, qdot, act), ctrl)
        s = r.next_state
        return torch.cat([s.q[:, None], s.qdot[:, None], s.act, r.actuator_force, r.qacc[:, None],
                          r.observation.muscle_length, r.observation.muscle_moment], 1)

    assert gradcheck(step, (q, qdot, act, ctrl))


def _final(rec):
    """The state after the last step and the muscle forces at the last step (B, 14): few outputs
    keep gradcheck's analytical Jacobian (one backward pass per output) cheap."""
    s = rec.final_state
    return torch.cat([s.q[:, None], s.qdot[:, None], s.act, rec.muscle_force[:, -1]], 1)


def test_gradcheck_rollout_initial_state(gplant):
    q, qdot, act, ctrl = _inputs(gplant)
    controls = ctrl[:1, None].expand(1, N_STEPS, -1).clone()
    x = tuple(v[:1].clone().requires_grad_() for v in (q, qdot, act))

    def run(q, qdot, act):
        return _final(torchelbow.rollout(gplant, torchelbow.PlantState(q, qdot, act), controls))

    assert gradcheck(run, x)


def test_gradcheck_rollout_controls(gplant):
    """All 2 x 20 x 7 control inputs; fast mode (random projections v^T J u against finite differences)."""
    q, qdot, act, ctrl = _inputs(gplant)
    t = torch.arange(N_STEPS, dtype=F64) * gplant.timestep
    controls = (ctrl[:, None] * (1 + 0.1 * torch.sin(2 * math.pi * 5 * t))[None, :, None]).clone().requires_grad_()

    def run(controls):
        return _final(torchelbow.rollout(gplant, torchelbow.PlantState(q, qdot, act), controls))

    assert gradcheck(run, (controls,), fast_mode=True)


@pytest.mark.parametrize("name, fast", [("force", False), ("lengthrange", True)])
def test_gradcheck_rollout_muscle_parameter(model, name, fast):
    """A muscle parameter made a leaf tensor that requires grad (the plant's buffer replaced):
    the peak force F0 (full check), and the length range, through the derived optimal length L0
    (fast mode: 12 inputs)."""
    plant = torchelbow.ElbowPlant(model, gravity=True, dtype=F64)
    q, qdot, act, ctrl = (x[:1] for x in _inputs(plant))
    controls = ctrl[:, None].expand(1, N_STEPS, -1).clone()
    original = getattr(plant, name).detach().clone()

    def run(value):
        setattr(plant, name, value)  # a buffer may hold a tensor that requires grad
        try:
            return _final(torchelbow.rollout(plant, torchelbow.PlantState(q, qdot, act), controls))
        finally:
            setattr(plant, name, original)

    assert gradcheck(run, (original.clone().requires_grad_(),), fast_mode=fast)


def test_parameter_replacing_a_buffer_gets_a_grad(model):
    plant = torchelbow.ElbowPlant(model, gravity=False, dtype=F64)
    plant.fpmax = torch.nn.Parameter(plant.fpmax.detach().clone())
    assert "fpmax" in dict(plant.named_parameters())
    q, qdot, act, ctrl = _inputs(plant)
    rec = torchelbow.rollout(plant, torchelbow.PlantState(q, qdot, act), ctrl[:, None].expand(2, N_STEPS, -1))
    (rec.final_state.q ** 2).sum().backward()
    assert plant.fpmax.grad is not None and plant.fpmax.grad.shape == (6,)
    assert bool(torch.isfinite(plant.fpmax.grad).all()) and float(plant.fpmax.grad.abs().max()) > 0
    # optimal_length is derived from lengthrange on every use: its gradient is not lost
    plant2 = torchelbow.ElbowPlant(model, gravity=False, dtype=F64)
    lr = plant2.lengthrange.detach().clone().requires_grad_()
    plant2.lengthrange = lr
    plant2.optimal_length.sum().backward()
    assert torch.equal(lr.grad[:, 1], 1 / (plant2.range_[:, 1] - plant2.range_[:, 0]))


# --------------------------------------------------------------------------- loss gradient vs MuJoCo
def _loss_controls(plant, theta):
    """theta = (exo ctrl, flexor excitation level); flexors oscillate around the level at 3 Hz."""
    t = torch.arange(LOSS_STEPS, dtype=F64) * plant.timestep
    ones = torch.ones(LOSS_STEPS, dtype=F64)
    flexor = theta[1] * (1 + 0.5 * torch.sin(2 * math.pi * 3 * t))
    excitation = torch.stack([0.05 * ones] * 3 + [flexor] * 3, -1)
    return plant.make_ctrl(excitation, theta[0] * ones).unsqueeze(0)


@pytest.mark.parametrize("gravity", [False, True])
def test_rollout_loss_gradient_matches_mujoco_finite_difference(plants, mujocos, gravity):
    """d/dtheta of J = h * sum_k q_k^2 over 0.3 s: autograd on the torch plant vs a central
    difference (h = 1e-5) of the same loss computed with MuJoCo."""
    plant, mj = plants[gravity], mujocos[gravity]
    state = plant.initial_state(T([1.5]), 0.0, 0.05)

    def loss_torch(theta):
        rec = torchelbow.rollout(plant, state, _loss_controls(plant, theta))
        assert not bool(rec.left_joint_range.any())
        return (rec.q ** 2).sum() * plant.timestep

    def loss_mujoco(theta):
        rec = mj.rollout(state, _loss_controls(plant, theta))
        assert not bool(rec.left_joint_range.any())
        return float((rec.q ** 2).sum()) * plant.timestep

    theta = T([-0.1, 0.15]).requires_grad_()
    grad = torch.autograd.grad(loss_torch(theta), theta)[0]
    eps = 1e-5
    fd = []
    for i in range(2):
        e = torch.zeros(2, dtype=F64)
        e[i] = eps
        fd.append((loss_mujoco(theta.detach() + e) - loss_mujoco(theta.detach() - e)) / (2 * eps))
    fd = torch.tensor(fd, dtype=F64)
    rel = ((grad - fd).abs() / fd.abs()).tolist()
    print(f"gravity={gravity}: autograd {grad.tolist()}, MuJoCo central difference {fd.tolist()}, relative error {rel}")
    assert float(grad.abs().min()) > 0.1  # non-trivial
    torch.testing.assert_close(grad, fd, rtol=RTOL_LOSS_FD, atol=0)
