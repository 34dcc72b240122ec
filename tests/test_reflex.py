"""Stretch-reflex controller (docs/physics.md §3): normalisers, equations E5–E9, delay line, ZOH, gradients."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchelbow import ElbowPlant
from torchelbow.control.reflex import (
    PAPER_NORMALIZERS,
    EquationReflex,
    ReflexConfig,
    ReflexLoop,
    ReflexParams,
    derive_normalizers,
    spasticity_preset,
)
from torchelbow.sim.state import Observation


@pytest.fixture(scope="module")
def plant() -> ElbowPlant:
    return ElbowPlant(gravity=False)


def test_derived_normalizers_match_paper_table_within_5_percent(plant):
    derived = derive_normalizers(plant, start_deg=80.0, end_deg=160.0)
    for key in ("l_0", "l_r", "v_max", "f_max"):
        for muscle, ours, paper in zip(PAPER_NORMALIZERS.muscles, getattr(derived, key), getattr(PAPER_NORMALIZERS, key)):
            assert abs(ours - paper) <= 0.05 * paper, f"{muscle} {key}: derived {ours:.4g} vs paper {paper}"
    # docs/physics.md: BIClong's v_max derives to 0.174 m/s where the paper wrote 0.18
    assert derived.v_max[0] == pytest.approx(0.174, abs=5e-4)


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
        ReflexLoop(plant, lambda l, v, f: l, ReflexConfig(muscles=("biceps",)))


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
        ReflexLoop(plant, lambda l, v, f: l, ReflexConfig(period_s=0.003))


def test_presets_table_one():
    assert spasticity_preset("length", 2).as_dict() == dict(
        model="length", gain_length=2.0, gain_velocity=0.0, gain_force=0.0,
        threshold_length=0.1, threshold_velocity=0.0, threshold_force=0.0)
    hyb = spasticity_preset("hybrid", 2, 0.35)
    assert (hyb.gain_length, hyb.gain_velocity, hyb.threshold_length, hyb.threshold_velocity) == (2, 2, 0.35, 0.35)
    with pytest.raises(ValueError, match="unknown spasticity model"):
        spasticity_preset("spring", 1)


@settings(max_examples=60, deadline=None)
@given(l=st.floats(0.2, 0.5), v=st.floats(-0.5, 0.5), f=st.floats(0.0, 1500.0),
       g=st.tuples(st.floats(0, 3), st.floats(0, 3), st.floats(0, 3)),
       lam=st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)))
def test_equation_reflex_matches_scalar_equations(l, v, f, g, lam):
    """E5–E9 written out with Python floats for BIClong with the paper constants."""
    params = ReflexParams(*g, *lam)
    law = EquationReflex(params, PAPER_NORMALIZERS)
    t = lambda x: torch.full((1, 3), x, dtype=torch.float64)  # noqa: E731
    out = law(t(l), t(v), t(f))[0, 0].item()
    l0, lr, vmax, fmax = 0.36, 0.054, 0.18, 729.0
    A = 3 * lr / (l0 + lr)
    lt, vt, ft = l0 + lam[0] * lr, lam[1] * vmax, lam[2] * fmax
    r_l = (l - lt) / (l0 + lr) if l >= lt else 0.0
    r_v = A * (v - vt) / vmax if v >= vt else 0.0
    r_f = A * (f - ft) / fmax if f >= ft else 0.0
    assert out == pytest.approx(g[0] * r_l + g[1] * r_v + g[2] * r_f, rel=1e-12, abs=1e-12)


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
    law = lambda l, v, f: l * 1e-3  # noqa: E731  (excitation = length/1000, stays inside [0, 1])
    loop = ReflexLoop(plant, law, ReflexConfig(delay_s=delay_s))
    state = loop.initial_state(1, torch.float64, "cpu")
    lengths = [100.0 + k for k in range(40)]
    seen = []
    for obs in _obs_sequence(plant, lengths):
        exc, state = loop(obs, state)
        seen.append(exc[0, 3].item() * 1e3)  # BIClong
    for k in range(40):
        assert seen[k] == pytest.approx(max(100.0, 100.0 + k - expected_lag), abs=1e-9)


def test_update_period_holds_between_updates(plant):
    law = lambda l, v, f: l * 1e-3  # noqa: E731
    loop = ReflexLoop(plant, law, ReflexConfig(delay_s=0.0, period_s=0.020))
    state = loop.initial_state(1, torch.float64, "cpu")
    seen = []
    for obs in _obs_sequence(plant, [float(k) for k in range(35)]):
        exc, state = loop(obs, state)
        seen.append(round(exc[0, 3].item() * 1e3, 9))
    assert seen == [float(10 * (k // 10)) for k in range(35)]


def test_excitation_is_clipped_and_only_reflex_muscles_get_reflex(plant):
    loop = ReflexLoop(plant, lambda l, v, f: l, ReflexConfig(delay_s=0.0),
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
        return law(l, v, f)

    assert torch.autograd.gradcheck(fn, (g, lam))
    assert math.isfinite(fn(g, lam).sum().item())
