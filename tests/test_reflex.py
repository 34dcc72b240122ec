"""Stretch-reflex controller (docs/physics.md §3): normalisers, equations E5–E9, delay line, ZOH, gradients."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchelbow import ElbowPlant
from torchelbow.control.reflex import (
    PAPER_NORMALIZERS,
    EquationReflex,
    ReflexConfig,
    ReflexLaw,
    ReflexLoop,
    ReflexParams,
    bind_reflex_law,
    derive_normalizers,
    memoryless,
    spasticity_preset,
)
from torchelbow.control.neural import NeuralReflex, NeuralReflexConfig
from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch
from torchelbow.sim.state import Observation


@pytest.fixture(scope="module")
def plant() -> ElbowPlant:
    return ElbowPlant(gravity=False)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small ops: one intra-op thread is fastest (and much faster on a shared 2-core machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_derived_normalizers_match_paper_table_within_5_percent(plant):
    derived = derive_normalizers(plant, start_deg=80.0, end_deg=160.0)
    for key in ("l_0", "l_r", "v_max", "f_max"):
        for muscle, ours, paper in zip(PAPER_NORMALIZERS.muscles, getattr(derived, key), getattr(PAPER_NORMALIZERS, key)):
            assert abs(ours - paper) <= 0.05 * paper, f"{muscle} {key}: derived {ours:.4g} vs paper {paper}"
    # docs/physics.md: BIClong's v_max derives to 0.174 m/s where the paper wrote 0.18
    assert derived.v_max[0] == pytest.approx(0.174, abs=5e-4)


def test_derived_normalizers_of_every_muscle_equal_mujocos_own_values(plant):
    """Every reflex muscle, every normaliser, against values computed by MuJoCo itself from the shipped
    model (independent of the torch geometry and MJCF parser): l_0 and l_r from MuJoCo's
    actuator_length at 80° and 160°, v_max = 1.5 L0 with L0 = lengthrange span / range span, f_max =
    1.2 F0 with F0 MuJoCo's compiled force (gainprm[2])."""
    import mujoco

    from torchelbow.assets import default_model_path

    m = mujoco.MjModel.from_xml_path(str(default_model_path()))
    d = mujoco.MjData(m)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name) for name in PAPER_NORMALIZERS.muscles]

    def lengths(theta_deg):
        d.qpos[0] = math.radians(180.0 - theta_deg)
        mujoco.mj_forward(m, d)
        return d.actuator_length[ids].copy()

    at_start, at_end = lengths(80.0), lengths(160.0)
    span = m.actuator_lengthrange[ids, 1] - m.actuator_lengthrange[ids, 0]
    expected = {"l_0": at_start, "l_r": abs(at_end - at_start),
                "v_max": 1.5 * span / (m.actuator_gainprm[ids, 1] - m.actuator_gainprm[ids, 0]),
                "f_max": 1.2 * m.actuator_gainprm[ids, 2]}
    derived = derive_normalizers(plant, start_deg=80.0, end_deg=160.0)
    for key, values in expected.items():
        for r, muscle in enumerate(PAPER_NORMALIZERS.muscles):
            assert getattr(derived, key)[r] == pytest.approx(float(values[r]), rel=1e-12), f"{muscle} {key}"


def test_normalizers_follow_the_protocol_angles(plant):
    wide = derive_normalizers(plant, start_deg=70.0, end_deg=170.0)
    narrow = derive_normalizers(plant, start_deg=90.0, end_deg=150.0)
    assert all(w > n for w, n in zip(wide.l_r, narrow.l_r))  # flexors lengthen monotonically on extension
    batched = derive_normalizers(plant, start_deg=torch.tensor([70.0, 90.0]), end_deg=torch.tensor([170.0, 150.0]))
    assert torch.allclose(batched.l_r[0], torch.tensor(wide.l_r, dtype=torch.float64))
    assert torch.allclose(batched.l_r[1], torch.tensor(narrow.l_r, dtype=torch.float64))


def test_unknown_muscle_name_is_an_error(plant):
    with pytest.raises(KeyError, match="unknown muscle 'BRD'.*BIClong"):
        derive_normalizers(plant, muscles=("BIClong", "BRD"))
    with pytest.raises(KeyError, match="unknown muscle"):
        ReflexLoop(plant, memoryless(lambda l, v, f: l), ReflexConfig(muscles=("biceps",)))


@pytest.mark.parametrize("name, value, match", [
    ("gain_length", -0.1, r"gain_length must be ≥ 0"),
    ("gain_force", float("nan"), r"gain_force must be finite"),
    ("threshold_velocity", 1.2, r"threshold_velocity must lie in \[0, 1\]"),
    ("threshold_length", -0.01, r"threshold_length must lie in \[0, 1\]"),
])
def test_bad_reflex_parameters(name, value, match):
    with pytest.raises(ValueError, match=match):
        ReflexParams(**{name: value})


@pytest.mark.parametrize("kwargs, match", [
    (dict(delay_s=-0.01), "delay_s must lie in"),
    (dict(delay_s=float("inf")), "delay_s must lie in"),
    (dict(period_s=0.0), "period_s must be > 0"),
])
def test_bad_reflex_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ReflexConfig(**kwargs)


def test_period_must_be_multiple_of_timestep(plant):
    with pytest.raises(ValueError, match="multiple of the plant timestep"):
        ReflexLoop(plant, memoryless(lambda l, v, f: l), ReflexConfig(period_s=0.003))


def test_presets_table_one():
    assert spasticity_preset("length", 2).as_dict() == dict(
        model="length", gain_length=2.0, gain_velocity=0.0, gain_force=0.0,
        threshold_length=0.1, threshold_velocity=0.0, threshold_force=0.0)
    hyb = spasticity_preset("hybrid", 2, 0.35)
    assert (hyb.gain_length, hyb.gain_velocity, hyb.threshold_length, hyb.threshold_velocity) == (2, 2, 0.35, 0.35)
    with pytest.raises(ValueError, match="unknown spasticity model"):
        spasticity_preset("spring", 1)


@pytest.mark.parametrize("kwargs, match", [
    (dict(gain=3), r"'none' \(reflexes off\) takes no gain or threshold, got gain=3"),
    (dict(threshold=0.2), r"takes no gain or threshold, got threshold=0.2"),
    (dict(gain=1.0, threshold=0.35), r"got gain=1.0, threshold=0.35"),
])
def test_reflexes_off_refuses_a_gain_instead_of_ignoring_it(kwargs, match):
    with pytest.raises(ValueError, match=match):
        spasticity_preset("none", **kwargs)
    assert spasticity_preset("none").as_dict()["gain_length"] == 0.0  # without one it is the reflex-off set


@settings(max_examples=60, deadline=None)
@given(l=st.floats(0.2, 0.5), v=st.floats(-0.5, 0.5), f=st.floats(0.0, 1500.0),
       g=st.tuples(st.floats(0, 3), st.floats(0, 3), st.floats(0, 3)),
       lam=st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)))
def test_equation_reflex_matches_scalar_equations(l, v, f, g, lam):
    """E5–E9 written out with Python floats for every reflex muscle with the paper's table constants."""
    params = ReflexParams(*g, *lam)
    law = EquationReflex(params, PAPER_NORMALIZERS)
    t = lambda x: torch.full((1, 3), x, dtype=torch.float64)  # noqa: E731
    out = law(t(l), t(v), t(f), None)[0][0].tolist()
    table = {"BIClong": (0.36, 0.054, 0.18, 729.0), "BICshort": (0.28, 0.054, 0.20, 508.0),
             "BRA": (0.12, 0.024, 0.13, 1171.0)}  # docs/physics.md §3, typed in from the paper
    for r, muscle in enumerate(PAPER_NORMALIZERS.muscles):
        l0, lr, vmax, fmax = table[muscle]
        A = 3 * lr / (l0 + lr)
        lt, vt, ft = l0 + lam[0] * lr, lam[1] * vmax, lam[2] * fmax
        r_l = (l - lt) / (l0 + lr) if l >= lt else 0.0
        r_v = A * (v - vt) / vmax if v >= vt else 0.0
        r_f = A * (f - ft) / fmax if f >= ft else 0.0
        assert out[r] == pytest.approx(g[0] * r_l + g[1] * r_v + g[2] * r_f, rel=1e-12, abs=1e-12), muscle


def _obs_sequence(plant, values):
    """Observations whose reflex-muscle lengths equal ``values[k]`` at step k (other fields zero)."""
    M = plant.n_muscles
    z = torch.zeros(1, dtype=torch.float64)
    out = []
    for k, x in enumerate(values):
        length = torch.full((1, M), float(x), dtype=torch.float64)
        zm = torch.zeros(1, M, dtype=torch.float64)
        out.append(Observation(z + k * plant.timestep, z, z, zm, length, zm, zm, zm, zm, z))
    return out


@pytest.mark.parametrize("delay_s, expected_lag", [(0.0, 0.0), (0.030, 15.0), (0.005, 2.5)])
def test_delay_line_is_a_true_delay(plant, delay_s, expected_lag):
    """The law sees the length ``delay`` seconds ago; fractional delays interpolate linearly; the
    samples before t0 are the plant at t0."""
    law = memoryless(lambda l, v, f: l * 1e-3)  # excitation = length/1000, stays inside [0, 1]
    loop = ReflexLoop(plant, law, ReflexConfig(delay_s=delay_s))
    state = loop.initial_state(1, torch.float64, "cpu")
    lengths = [100.0 + k for k in range(40)]
    seen = []
    for obs in _obs_sequence(plant, lengths):
        exc, state = loop(obs, state)
        seen.append(exc[0, 3].item() * 1e3)  # BIClong
    for k in range(40):
        assert seen[k] == pytest.approx(max(100.0, 100.0 + k - expected_lag), abs=1e-9)


def _random_obs_sequence(plant, n_steps: int, batch: int, seed: int = 0) -> list[Observation]:
    """Observations with random lengths, velocities and forces of every muscle, trial and step."""
    g = torch.Generator().manual_seed(seed)
    M = plant.n_muscles
    z = torch.zeros(batch, dtype=torch.float64)
    zm = torch.zeros(batch, M, dtype=torch.float64)

    def rand(lo, hi):
        return lo + (hi - lo) * torch.rand(batch, M, generator=g, dtype=torch.float64)

    return [Observation(z + k * plant.timestep, z, z, zm, rand(0.1, 0.4), rand(-0.3, 0.3), zm,
                        rand(-900.0, 0.0), zm, z) for k in range(n_steps)]


# per (trial, reflex muscle) delays: whole steps, fractional ones (2.5, 6.5, 3.55, 11.9 steps), zero
PER_MUSCLE_DELAYS = ((0.0, 0.005, 0.030), (0.013, 0.0, 0.0071), (0.0238, 0.0238, 0.002))


@pytest.mark.parametrize("period_s", [None, 0.006])
def test_per_muscle_delay_equals_a_shared_delay_per_muscle(plant, period_s):
    """A (B, R) delay: muscle r of trial b sees, step by step, what it sees in a loop whose one
    delay is d[b, r] (an independent run of the scalar path), and that is the prescribed signal
    d[b, r] seconds ago, linearly interpolated, the samples before t0 the plant at t0."""
    steps = 40
    obs = _random_obs_sequence(plant, steps, batch=3)
    # excitation = a mix of length, velocity and tension of each muscle, inside (0, 1): no clip
    law = memoryless(lambda l, v, f: 0.5 + 0.5 * l + 0.2 * v + 1e-4 * f)
    delays = torch.tensor(PER_MUSCLE_DELAYS, dtype=torch.float64)

    def run(delay_s):
        loop = ReflexLoop(plant, law, ReflexConfig(delay_s=delay_s, period_s=period_s))
        state = loop.initial_state(3, torch.float64, "cpu")
        out = []
        for o in obs:
            exc, state = loop(o, state)
            out.append(exc)
        return torch.stack(out, dim=1)  # (B, T, M)

    per_muscle = run(delays)
    ids = [plant.model.muscles.index(m) for m in ReflexConfig().muscles]
    length = torch.stack([o.muscle_length for o in obs], dim=1)  # (B, T, M)
    velocity = torch.stack([o.muscle_velocity for o in obs], dim=1)
    tension = -torch.stack([o.muscle_force for o in obs], dim=1)
    period = 1 if period_s is None else round(period_s / plant.timestep)
    for b in range(3):
        for r, m in enumerate(ids):
            d = float(delays[b, r])
            shared = run(d)  # the scalar path (index_select) with this one delay
            torch.testing.assert_close(per_muscle[b, :, m], shared[b, :, m], rtol=0, atol=1e-15)
            # the signal itself: x(t_k - d), linear between samples, x(t < 0) = x(0)
            lag = d / plant.timestep
            k = torch.arange(steps, dtype=torch.float64)
            t = (k - lag).clamp(min=0.0)
            lo = t.floor().long()
            hi = (lo + 1).clamp(max=steps - 1)
            w = t - lo

            def at(x):
                return x[b, lo, m] * (1 - w) + x[b, hi, m] * w

            expected = 0.5 + 0.5 * at(length) + 0.2 * at(velocity) + 1e-4 * at(tension)
            held = torch.arange(steps) // period * period  # ZOH: the value of the last update step
            torch.testing.assert_close(per_muscle[b, :, m], expected[held], rtol=0, atol=1e-12)
    # the muscles without a reflex get nothing (no drive)
    others = [m for m in range(plant.n_muscles) if m not in ids]
    assert bool((per_muscle[:, :, others] == 0).all())


def test_per_muscle_delay_with_equal_columns_is_the_per_trial_delay(plant):
    """(B, R) with every column equal gives exactly the (B,) delay's excitation (one gather path)."""
    obs = _random_obs_sequence(plant, 30, batch=3, seed=1)
    law = memoryless(lambda l, v, f: 0.5 + 0.5 * l + 0.2 * v + 1e-4 * f)
    per_trial = torch.tensor([0.0071, 0.0, 0.030], dtype=torch.float64)
    outs = []
    for delay in (per_trial, per_trial.unsqueeze(1).expand(3, 3)):
        loop = ReflexLoop(plant, law, ReflexConfig(delay_s=delay))
        state = loop.initial_state(3, torch.float64, "cpu")
        seen = []
        for o in obs:
            exc, state = loop(o, state)
            seen.append(exc)
        outs.append(torch.stack(seen))
    assert torch.equal(outs[0], outs[1])


@pytest.mark.parametrize("delay, match", [
    (torch.zeros(2, 2), r"delay_s must be a float, a \(B,\) tensor .* a \(B, R\) tensor .* R = len\(muscles\) = 3"
                        r".*got shape \(2, 2\)"),
    (torch.zeros(2, 3, 1), r"delay_s must be a float.*\(B, R\).*got shape \(2, 3, 1\)"),
    (torch.tensor([[0.01, 0.03, 0.25]]), r"delay_s must lie in \[0, 0.2\] s"),
    (torch.tensor([[0.01, -0.001, 0.02]]), r"delay_s must lie in \[0, 0.2\] s"),
    (torch.tensor([[0.01, float("nan"), 0.02]]), r"delay_s must lie in \[0, 0.2\] s"),
])
def test_bad_per_muscle_delays_are_refused(delay, match):
    with pytest.raises(ValueError, match=match):
        ReflexConfig(delay_s=delay)


def test_per_trial_delay_must_match_the_batch(plant):
    loop = ReflexLoop(plant, memoryless(lambda l, v, f: l), ReflexConfig(delay_s=torch.full((2, 3), 0.01)))
    with pytest.raises(ValueError, match=r"delay_s is given for 2 trials .* the batch has 3"):
        loop.initial_state(3, torch.float64, "cpu")


def test_closed_loop_per_muscle_delay_with_equal_columns_is_the_per_trial_delay(plant):
    """run_stretch with a (B, R) delay whose columns are equal gives exactly the (B,) delay's
    stretch; a delay given for another batch is refused before any simulation, naming delay_s."""
    protocol = StretchProtocol(start_deg=80.0, end_deg=90.0, hold_before_s=0.02, hold_after_s=0.02,
                               normalizers=PAPER_NORMALIZERS)
    trials = [Trial(spasticity_preset("hybrid", 2.0, 0.05), 90.0), Trial(spasticity_preset("length", 2.0, 0.0), 60.0),
              Trial(spasticity_preset("force", 3.0, 0.0), 90.0)]
    per_trial = torch.tensor([0.0071, 0.030, 0.013], dtype=torch.float64)
    with torch.no_grad():
        a, b = (run_stretch(trials, replace(protocol, reflex=ReflexConfig(delay_s=d)),
                            plant=plant) for d in (per_trial, per_trial.unsqueeze(1).expand(3, 3).contiguous()))
    assert float(a.excitation.abs().max()) > 0.01  # the reflex is on
    for name in ("q", "qdot", "motor_torque", "ctrl", "act"):
        assert torch.equal(getattr(a.record, name), getattr(b.record, name)), name
    # a conditioned (neural) law gets the per-muscle delayed feedback from the same loop
    torch.manual_seed(0)
    net = NeuralReflex(NeuralReflexConfig(hidden=4, layers=1), PAPER_NORMALIZERS)
    with torch.no_grad():
        net.head.bias.add_(0.2)
        c, d = (run_stretch(trials, replace(protocol, reflex=ReflexConfig(delay_s=x)), plant=plant, law=net)
                for x in (per_trial, per_trial.unsqueeze(1).expand(3, 3).contiguous()))
        e = run_stretch(trials, replace(protocol, reflex=ReflexConfig(delay_s=torch.tensor(PER_MUSCLE_DELAYS))),
                        plant=plant, law=net)
    assert float(c.excitation.abs().max()) > 0.01 and torch.equal(c.record.ctrl, d.record.ctrl)
    assert not torch.equal(c.record.ctrl, e.record.ctrl)
    bad = replace(protocol, reflex=ReflexConfig(delay_s=torch.full((2, 3), 0.01)))
    with pytest.raises(ValueError, match=r"reflex.delay_s has shape \(2, 3\).*B = len\(trials\) = 3"):
        run_stretch(trials, bad, plant=plant)


def test_update_period_holds_between_updates(plant):
    law = memoryless(lambda l, v, f: l * 1e-3)
    loop = ReflexLoop(plant, law, ReflexConfig(delay_s=0.0, period_s=0.020))
    state = loop.initial_state(1, torch.float64, "cpu")
    seen = []
    for obs in _obs_sequence(plant, [float(k) for k in range(35)]):
        exc, state = loop(obs, state)
        seen.append(round(exc[0, 3].item() * 1e3, 9))
    assert seen == [float(10 * (k // 10)) for k in range(35)]


def test_excitation_is_clipped_and_only_reflex_muscles_get_reflex(plant):
    loop = ReflexLoop(plant, memoryless(lambda l, v, f: l), ReflexConfig(delay_s=0.0),
                      drive=lambda obs: torch.full_like(obs.act, 0.2))
    state = loop.initial_state(1, torch.float64, "cpu")
    exc, _ = loop(_obs_sequence(plant, [5.0])[0], state)
    assert exc[0].tolist() == [0.2, 0.2, 0.2, 1.0, 1.0, 1.0]


def test_gradcheck_equation_reflex():
    g = torch.tensor([1.5, 0.7, 2.0], dtype=torch.float64, requires_grad=True)
    lam = torch.tensor([0.3, 0.2, 0.25], dtype=torch.float64, requires_grad=True)
    l = torch.tensor([[0.40, 0.33, 0.14]], dtype=torch.float64)
    v = torch.tensor([[0.10, 0.12, 0.05]], dtype=torch.float64)
    f = torch.tensor([[400.0, 300.0, 600.0]], dtype=torch.float64)

    def fn(g, lam):
        law = EquationReflex(ReflexParams(g[0], g[1], g[2], lam[0], lam[1], lam[2]), PAPER_NORMALIZERS)
        return law(l, v, f, None)[0]

    assert torch.autograd.gradcheck(fn, (g, lam))
    assert math.isfinite(fn(g, lam).sum().item())


# ----------------------------------------------------------------------------- the reflex-law contract
def test_reflex_law_contract_errors(plant):
    with pytest.raises(TypeError, match=r"law must be a ReflexLaw.*memoryless\(f\)"):
        ReflexLoop(plant, lambda l, v, f: l)  # a plain f(l, v, f) must be wrapped: memoryless(f)
    net = NeuralReflex(NeuralReflexConfig(hidden=4, layers=1), PAPER_NORMALIZERS)
    with pytest.raises(TypeError, match="bind the NeuralReflex to the trials first"):
        ReflexLoop(plant, net)
    law = EquationReflex(spasticity_preset("length", 1.0), PAPER_NORMALIZERS)
    assert isinstance(law, ReflexLaw) and bind_reflex_law(law, [spasticity_preset("velocity", 2.0)]) is law
    bound = bind_reflex_law(net, [spasticity_preset("length", 1.0), spasticity_preset("length", 2.0)])
    assert isinstance(bound, ReflexLaw) and bound.condition.shape == (2, 3, 6)
    with pytest.raises(TypeError, match="got int"):
        bind_reflex_law(3, [])


class _CountingDrive:
    """A stateful drive (a plant-level Controller): C = 0.01 × (steps taken so far) on every muscle."""

    def initial_state(self, batch_size, dtype, device):
        return torch.zeros(batch_size, dtype=dtype, device=device)

    def __call__(self, obs, state):
        return 0.01 * state.unsqueeze(1).expand_as(obs.act), state + 1


def test_drive_is_a_controller_whose_state_travels_in_the_loop_state(plant):
    loop = ReflexLoop(plant, memoryless(lambda l, v, f: 0 * l), ReflexConfig(delay_s=0.0), drive=_CountingDrive())
    state = loop.initial_state(2, torch.float64, "cpu")
    seen = []
    for obs in _obs_sequence(plant, [0.0] * 4):
        obs = Observation(*(x.expand(2, *x.shape[1:]) for x in obs))
        exc, state = loop(obs, state)
        seen.append(exc[:, 0].tolist())
    assert seen == [[0.0, 0.0], [0.01, 0.01], [0.02, 0.02], [0.03, 0.03]]
    assert state.drive.tolist() == [4.0, 4.0]


def _gru_stretch_grads(plant, net, trials, protocol, checkpoint_every):
    net.zero_grad()
    result = run_stretch(trials, protocol, plant=plant, law=net, checkpoint_every=checkpoint_every)
    loss = (result.resistance_torque_nm ** 2).mean()
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in net.parameters()]


def test_gru_law_with_checkpointing_gives_the_same_gradients(plant):
    """The GRU's hidden state travels in the loop state: a checkpointed rollout recomputes each chunk
    from its saved state, and its gradients equal the plain rollout's."""
    protocol = StretchProtocol(start_deg=80.0, end_deg=84.0, hold_before_s=0.01, hold_after_s=0.01,
                               normalizers=PAPER_NORMALIZERS, reflex=ReflexConfig(delay_s=0.004))
    torch.manual_seed(0)
    net = NeuralReflex(NeuralReflexConfig(arch="gru", hidden=8, layers=1, gru_hidden=4), PAPER_NORMALIZERS)
    with torch.no_grad():
        net.head.bias.add_(0.2)  # an active reflex, so that the torque depends on the network
    trials = [Trial(spasticity_preset("hybrid", 2.0), 90.0), Trial(spasticity_preset("length", 1.0), 60.0)]
    loss, grads = _gru_stretch_grads(plant, net, trials, protocol, None)
    loss_ck, grads_ck = _gru_stretch_grads(plant, net, trials, protocol, 8)
    assert float(loss) > 0 and torch.equal(loss, loss_ck)
    assert all(float(g.abs().max()) > 0 for g in grads[-2:])  # the head's gradient is live
    for g, g_ck in zip(grads, grads_ck):
        torch.testing.assert_close(g_ck, g, rtol=1e-12, atol=1e-15)
    # the same bound law runs a second rollout from a zero hidden state: identical torque
    law = net.bind(trials)
    with torch.no_grad():
        first, second = (run_stretch(trials, protocol, plant=plant, law=law).resistance_torque_nm for _ in range(2))
    assert torch.equal(first, second)
