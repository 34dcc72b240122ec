"""Fitting reflex parameters (``torchelbow.experiment.fitting``, ``torchelbow fit``).

* **Identifiability** (property-based): curves that torchelbow itself generates with known
  parameters are fitted from a different start, and the parameters come back.
* The fitting API pieces: parameter subsets, reparameterisation, restarts as one batch, both
  optimisers, tolerance, the delay as a parameter.
* An end-to-end ``torchelbow fit`` run, bad input (exit status 2 and a message naming the problem),
  and divergence (``FitDivergedError`` with the last good parameters; the CLI exits 1 and writes
  no ``fit.json``).

Cost. Everything runs on a short protocol (80°→130°, 0.1 s holds; 518 steps at 60 °/s, of which a
loss' rollouts run the 468 up to the first step after the ramp) with two
velocities (60, 90 °/s) and one parameter set per evaluation, i.e. a batch of 2 trials. The
rollouts are compiled (``compile=True``): one compilation per session (≈ 40–60 s on a 2-core CPU,
shared with the end-to-end CLI test; batch sizes are dynamic),
after which a loss + gradient evaluation takes ≈ 0.5–0.9 s instead of ≈ 7.5 s eagerly. A fit of
one example needs ≈ 15–25 evaluations, so compiling is ≈ 4× cheaper overall already for the
handful of examples here (measured: 4 examples ≈ 60 s + 4 × 12 s compiled, ≈ 4 × 150 s eager).
"""

from __future__ import annotations

import json
import logging
import math
import os
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, Phase, assume, example, given, settings
from hypothesis import strategies as st

from torchelbow.experiment import fitting
from torchelbow.app.cli import main
from torchelbow.experiment.fitting import (
    FitConfig,
    FitDivergedError,
    FitParameter,
    ReferenceCurve,
    ReferenceCurveError,
    StretchLoss,
    default_fit_parameters,
    fit_reflex,
    load_reference_csv,
    safe_sqrt,
)
from torchelbow.experiment.protocol import StretchProtocol
from torchelbow.sim.rollout import AotFallbackWarning
from torchelbow.experiment.reference import read_angle_torque_csv
from torchelbow.control.reflex import spasticity_preset

# the step ramp: the step counts and the measured tolerances below were taken on it
SHORT = StretchProtocol(start_deg=80.0, end_deg=130.0, hold_before_s=0.1, hold_after_s=0.1, ramp="step")
#: the CLI's fit runs the physiological profile by default; with the step ramp it is SHORT's settings
SHORT_ARGS = ["--start-angle", "80", "--end-angle", "130", "--hold-before-s", "0.1", "--hold-after-s", "0.1",
              "--ramp", "step", "--no-progress"]
#: the protocol the CLI runs with SHORT_ARGS
CLI_PROTOCOL = StretchProtocol.physiological(start_deg=80.0, end_deg=130.0, hold_before_s=0.1, hold_after_s=0.1,
                                             ramp="step")
VELOCITIES = (60.0, 90.0)
ANGLES = np.arange(84.0, 129.0, 2.0)  # 23 reference angles inside the stretch
MCPHERSON = Path(__file__).resolve().parents[1] / "assets" / "mcpherson2019_reflex_torque.csv"
FIELDS6 = ["gain_length", "gain_velocity", "gain_force", "threshold_length", "threshold_velocity", "threshold_force"]


def _curves(torque: np.ndarray | None = None) -> list[ReferenceCurve]:
    """Reference curves at ANGLES for VELOCITIES (torque (C, J), default zero)."""
    return [ReferenceCurve(v, ANGLES.copy(), np.zeros_like(ANGLES) if torque is None else np.asarray(torque[i]))
            for i, v in enumerate(VELOCITIES)]


@pytest.fixture(scope="module")
def generator(plant) -> StretchLoss:
    """A compiled length-model loss on the short protocol whose ``predict`` generates references.

    ``v_0`` (the baseline velocity of ``T_e``) is 60 °/s, the lowest velocity fitted here, to keep
    the reflexes-off runs short; generated and fitted curves use the same passive terms, so the
    choice does not matter for recovery."""
    return StretchLoss(_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0), SHORT,
                       plant=plant, compile=True, baseline_velocity_deg_s=60.0)


def _generate(generator: StretchLoss, values: list[float]) -> np.ndarray:
    """``T_s`` (C, J) at ANGLES for one parameter set, extracted exactly as the loss does.

    The values require grad so that the compiled (training) graph of this batch size is reused: a
    no-grad call would compile a second graph."""
    x = torch.tensor([values], dtype=torch.float64, requires_grad=True)
    return generator.predict(x)[0].detach().numpy()


# ---------------------------------------------------------------------------------------------- identifiability
# Which parameters the reflex torque T_s can identify at all (so that the test asks nothing impossible):
#
# * A gain hides behind a threshold that is never crossed: with lambda_l near 1 (length threshold
#   at the end of the stretch), lambda_v above the peak lengthening velocity / v_max, or
#   lambda_f above the muscle's peak tension / f_max, that feedback never fires, T_s does not
#   depend on its gain (zero gradient) and any gain fits. Likewise a threshold is unidentifiable
#   when its gain is 0.
# * Force feedback of BICshort and BRA: in a relaxed stretch their passive tension stays far below
#   lambda_f * f_max for any lambda_f above a few per cent, so their force gains and thresholds are
#   not identifiable (BIClong's force feedback is only where its tension crosses the threshold).
# * Trade-offs: at a single velocity, length and velocity feedback both grow during a constant-
#   velocity ramp (R_v is a constant once crossed, R_l a ramp), and gain vs threshold trade off
#   along a valley (a larger gain with a later threshold gives a similar curve: the McPherson
#   landscape in validate/fit_bench.py shows it). Per muscle, the three reflex muscles' gains trade
#   off against each other (only their moment-weighted sum reaches the torque). Several
#   velocities separate the velocity term (its size changes with the velocity) from the length
#   term (it does not, apart from the delay).
# * Saturation: when E = G R clips at 1 (large gains), T_s stops depending on G.
#
# The test therefore uses the *length* model (gain G_l and threshold lambda_l shared by the reflex
# muscles, Table I: G 1–3; lambda from the hybrid range 0.1–0.4, widened to 0.05–0.45) at two
# velocities. It is identifiable when the threshold is crossed well inside the stretch and the
# reflex is large enough to see, measured on the generated curves by `assume` below: peak T_s ≥
# 0.5 N·m on every curve and reflex onset (first angle with T_s ≥ 10 % of the peak) ≥ 10° before
# the last reference angle. The velocity and hybrid models are not used here: with the 30 ms delay
# they oscillate (clonus-like), which makes the loss rugged (local minima along the gain–threshold
# valley, see the McPherson case) and recovery from an arbitrary start a matter of restarts, not
# of identifiability. The length model is smooth in its parameters.
#
# Tolerance (measured with these settings — short protocol, 60/90 °/s, 20 L-BFGS iterations, one
# restart, the Wolfe line search — on 8 corners of the ranges (e.g. truth G=1, lambda=0.45, the
# weakest, latest reflex, peak 2.9 N·m, from G=3, lambda=0.05), the example below and 20 random
# truth/start pairs): every fit reached the truth to |dG| ≤ 2e-11,
# |dlambda| ≤ 6e-12 in 11–20 iterations except that corner (|dG| = 3.1e-4, |dlambda| = 1.4e-4,
# RMSE 3.8e-4 N·m, still converging at iteration 20); the optimiser minimises the MSE, so on
# exactly fittable curves L-BFGS converges superlinearly. The test allows |dG| ≤ 0.01,
# |dlambda| ≤ 0.005 and RMSE ≤ 0.01 N·m: ≈ 30× the worst measured error (room for other CPUs'
# round-off, which changes the path of a 20-iteration fit), yet 100× below the spacing of the
# Table I grid (dG = 1, dlambda = 0.1), so a wrong minimum or a broken gradient cannot pass.
GAIN_TOL, THRESHOLD_TOL, RMSE_TOL = 0.01, 0.005, 0.01


@settings(max_examples=4, deadline=None, database=None, phases=(Phase.explicit, Phase.generate),
          suppress_health_check=[HealthCheck.too_slow])
@given(gain=st.floats(1.0, 3.0), threshold=st.floats(0.05, 0.45),
       start_gain=st.floats(1.0, 3.0), start_threshold=st.floats(0.05, 0.45))
# found by this test in CI: a strong late reflex from a weak early start. The path runs along the
# gain–threshold valley, where the loss has negative curvature; with Armijo backtracking alone
# L-BFGS crept along it (RMSE 1.44 N·m after 20 iterations, converged only after ≈ 58); the
# Wolfe line search (torchelbow/experiment/lbfgs.py) reaches the truth in 15 iterations
@example(gain=2.9795915590839384, threshold=0.31951230262223773, start_gain=1.1621064070345595,
         start_threshold=0.0672554732586515)
def test_fit_recovers_known_parameters(generator, gain, threshold, start_gain, start_threshold):
    # (no shrinking phase: each example costs ≈ 10–15 s; a failure is reported with its example as is)
    assume(abs(gain - start_gain) >= 0.3 or abs(threshold - start_threshold) >= 0.1)  # a *different* start
    reference = _generate(generator, [gain, threshold])
    peaks = reference.max(axis=1)
    assume(bool((peaks >= 0.5).all()))  # a visible reflex at every velocity
    for curve, peak in zip(reference, peaks):
        onset = ANGLES[np.argmax(curve >= 0.1 * peak)]
        assume(onset <= ANGLES[-1] - 10.0)  # threshold crossed well inside the stretch

    loss = StretchLoss(_curves(reference), generator.parameters, generator.base, SHORT, plant=generator.plant,
                       compile=True, passive=generator.passive)
    truth = torch.tensor([[gain, threshold]], dtype=torch.float64, requires_grad=True)  # (grad: same graph)
    assert float(loss(truth).detach()) < 1e-9  # the generated curves are extracted exactly as the loss does
    result = fit_reflex(loss, FitConfig(optimizer="lbfgs", iterations=20, restarts=1, tolerance=0.0, progress=False,
                                              report_grid=False),
                        initial={"gain": start_gain, "threshold": start_threshold})
    msg = f"true G={gain:.4f} λ={threshold:.4f}, start {start_gain:.3f}/{start_threshold:.3f}: {result.params}"
    assert result.rmse_nm <= RMSE_TOL, msg
    assert result.rmse_nm < result.initial_rmse_nm, msg
    assert abs(result.params["gain"] - gain) <= GAIN_TOL, msg
    assert abs(result.params["threshold"] - threshold) <= THRESHOLD_TOL, msg


def test_an_exact_fit_has_a_zero_gradient_not_nan(generator):
    # found by test_fit_recovers_known_parameters: L-BFGS reached the generating parameters bit for bit
    # (iteration 17), the RMSE was exactly 0, and the gradient of RMSE² through sqrt was 0 · inf = NaN,
    # so a converged fit ended as "diverged"
    values = [1.5012688427049818, 0.054202231278230074]
    reference = _generate(generator, values)
    loss = StretchLoss(_curves(reference), generator.parameters, generator.base, SHORT, plant=generator.plant,
                       compile=True, passive=generator.passive)
    truth = torch.tensor([values], dtype=torch.float64, requires_grad=True)
    rmse = loss(truth)
    assert float(rmse.detach()) == 0.0
    (grad,) = torch.autograd.grad(rmse.pow(2).sum(), truth)
    assert torch.equal(grad, torch.zeros_like(grad))


def test_safe_sqrt_is_sqrt_with_a_zero_gradient_at_zero():
    x = torch.tensor([0.0, 1e-300, 2e-12, 0.25, 3.0], dtype=torch.float64, requires_grad=True)
    y = safe_sqrt(x)
    ref = torch.sqrt(x.detach())
    assert torch.equal(y.detach(), ref)
    (g,) = torch.autograd.grad(y.sum(), x)
    assert g[0] == 0.0 and torch.equal(g[1:], 0.5 / ref[1:])
    assert torch.autograd.gradcheck(safe_sqrt, (torch.tensor([0.3, 2.0, 7.5], dtype=torch.float64, requires_grad=True),))


# ---------------------------------------------------------------------------------------------- API pieces
def test_default_fit_parameters_subsets():
    hybrid = default_fit_parameters("hybrid")
    assert [(p.name, p.fields, p.muscle) for p in hybrid] == [
        ("gain", ("gain_length", "gain_velocity"), None), ("threshold", ("threshold_length", "threshold_velocity"), None)]
    per = default_fit_parameters("force", per_muscle=True, fit_delay=True)
    assert [p.name for p in per] == ["gain[BIClong]", "gain[BICshort]", "gain[BRA]", "threshold[BIClong]",
                                     "threshold[BICshort]", "threshold[BRA]", "delay_s"]
    assert per[1].fields == ("gain_force",) and per[1].muscle == 1 and per[-1].fields == ("delay_s",)
    many = default_fit_parameters("hybrid", per_muscle=True, fields=FIELDS6)
    assert len(many) == 18 and len({p.name for p in many}) == 18
    assert all((p.lower, p.upper) == ((0.0, 10.0) if p.name.startswith("gain") else (0.0, 1.0)) for p in many)
    assert all(p.restart_bounds == ((0.5, 3.0) if p.name.startswith("gain") else (0.05, 0.5)) for p in many)
    assert per[-1].restart_bounds == (0.01, 0.06)
    with pytest.raises(ValueError, match="restart_range"):
        FitParameter("g", ("gain_length",), 0.0, 1.0, 0.5, restart_range=(0.5, 2.0))
    with pytest.raises(ValueError, match="unknown reflex parameter"):
        default_fit_parameters("hybrid", fields=["gain_lenght"])
    with pytest.raises(ValueError, match="model must be one of"):
        default_fit_parameters("spastic")
    with pytest.raises(ValueError, match="initial value"):
        FitParameter("g", ("gain_length",), 0.0, 1.0, 2.0)


def test_reflex_params_mapping(generator):
    """Shared, tied, per-muscle and delay parameters land in the right ReflexParams fields."""
    params = [*default_fit_parameters("hybrid"), FitParameter("gain_force[BRA]", ("gain_force",), 0, 10, 1, muscle=2),
              FitParameter("delay_s", ("delay_s",), 0.0, 0.1, 0.03)]
    loss = StretchLoss(_curves(), params, spasticity_preset("hybrid", 0.0), SHORT, plant=generator.plant,
                       passive=generator.passive)
    values = torch.tensor([[2.0, 0.35, 4.0, 0.02], [1.0, 0.1, 0.5, 0.05]], dtype=torch.float64)
    rp, delay = loss.reflex_params(values)
    assert rp.gain_length.tolist() == [[2.0] * 3, [1.0] * 3] and rp.gain_velocity.tolist() == rp.gain_length.tolist()
    assert rp.threshold_velocity.tolist() == [[0.35] * 3, [0.1] * 3]
    assert rp.gain_force.tolist() == [[0.0, 0.0, 4.0], [0.0, 0.0, 0.5]] and rp.threshold_force.tolist() == [[0.0] * 3] * 2
    assert delay.tolist() == [0.02, 0.05]
    with pytest.raises(ValueError, match="lack reflexes-off runs"):
        StretchLoss([ReferenceCurve(30.0, ANGLES, ANGLES * 0)], params, spasticity_preset("hybrid", 0.0), SHORT,
                    plant=generator.plant, passive=generator.passive)


def test_reparameterisation_stays_inside_bounds():
    lo, hi = torch.tensor([0.0, 0.2]), torch.tensor([10.0, 0.4])
    raw = torch.tensor([[-1e3, 1e3], [0.0, 0.0], [40.0, -40.0]])
    v = fitting._from_raw(raw, lo, hi)
    assert bool(((v >= lo) & (v <= hi)).all()) and v[1].tolist() == pytest.approx([5.0, 0.3])
    p = FitParameter("g", ("gain_length",), 0.0, 10.0, 2.0)
    assert float(fitting._from_raw(torch.tensor(fitting._to_raw(2.0, p)), lo[0], hi[0])) == pytest.approx(2.0)
    # a start on a bound sits just inside it (finite raw value, gradient not zero)
    assert math.isfinite(fitting._to_raw(10.0, p)) and math.isfinite(fitting._to_raw(0.0, p))


class _FakeLoss:
    """A cheap stand-in for StretchLoss with a known minimum (records the batches it is given)."""

    def __init__(self, parameters, target, nan_at: int | None = None, error_at: int | None = None):
        self.parameters = list(parameters)
        self.plant = types.SimpleNamespace(dtype=torch.float64, device=torch.device("cpu"))
        self.target = torch.tensor(target, dtype=torch.float64)
        self.n_used, self.n_excluded, self.calls, self.batches = 10, 0, 0, []
        self.nan_at, self.error_at = nan_at, error_at

    def __call__(self, values):
        self.calls += 1
        self.batches.append(values.detach().clone())
        if self.error_at == self.calls:
            raise ValueError("the controller returned NaN/inf at step 12")
        d = values - self.target
        out = torch.sqrt((d**2).sum(1) + 3 * (d[:, 0] * d[:, -1]) ** 2 + 1e-3)
        return out * float("nan") if self.nan_at == self.calls else out

    def reflex_params(self, values):
        return None, None


@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_optimisers_restarts_as_one_batch(optimizer):
    params = default_fit_parameters("hybrid", per_muscle=True, fields=FIELDS6)
    target = [3.0 if p.name.startswith("gain") else 0.3 for p in params]
    loss = _FakeLoss(params, target)
    cfg = FitConfig(optimizer=optimizer, iterations=150, restarts=5, seed=3, tolerance=1e-9, patience=20,
                    learning_rate=0.05, progress=False)
    initial = {"gain_length[BIClong]": 2.0, "threshold_force[BRA]": 0.5}
    res = fit_reflex(loss, cfg, initial)
    assert all(b.shape == (5, 18) for b in loss.batches)  # every evaluation: all restarts in one batch
    first = loss.batches[0]
    assert first[0, 0] == pytest.approx(2.0, abs=1e-3) and first[0, -1] == pytest.approx(0.5, abs=1e-3)
    assert first[0, 1] == pytest.approx(1.0, abs=1e-3)  # default initial gain
    assert len({tuple(r.tolist()) for r in first}) == 5  # distinct random restarts, in their restart ranges
    rlo, rhi = (torch.tensor([p.restart_bounds[i] for p in params], dtype=torch.float64) for i in (0, 1))
    assert bool(((first[1:] >= rlo - 1e-9) & (first[1:] <= rhi + 1e-9)).all())
    assert res.n_evaluations == loss.calls and res.iterations <= 150 and len(res.restart_rmse_nm) == 5
    assert res.rmse_nm == min(res.restart_rmse_nm) and res.history == sorted(res.history, reverse=True)
    assert res.rmse_nm < (0.04 if optimizer == "lbfgs" else 0.1) and res.rmse_nm <= res.initial_rmse_nm
    assert max(abs(res.params[p.name] - t) for p, t in zip(params, target)) < 0.1
    doc = res.to_json()
    assert {"params", "rmse_nm", "initial_rmse_nm", "iterations", "wall_s"} <= set(doc)
    json.dumps(doc)


def test_tolerance_and_zero_iterations():
    params = default_fit_parameters("length")
    flat = _FakeLoss(params, [1.0, 0.2])
    res = fit_reflex(flat, FitConfig(optimizer="adam", iterations=100, patience=3, tolerance=0.5, progress=False))
    assert res.iterations == 3  # no 50 % improvement over 3 iterations: stop
    res0 = fit_reflex(_FakeLoss(params, [1.0, 0.2]), FitConfig(iterations=0, restarts=1, progress=False),
                      {"gain": 2.0, "threshold": 0.35})
    assert res0.iterations == 0 and res0.params == pytest.approx({"gain": 2.0, "threshold": 0.35})
    assert res0.rmse_nm == res0.initial_rmse_nm
    with pytest.raises(ValueError, match="unknown parameter"):
        fit_reflex(flat, FitConfig(progress=False), {"gian": 1.0})
    with pytest.raises(ValueError, match="must lie in"):
        fit_reflex(flat, FitConfig(progress=False), {"gain": 11.0})
    with pytest.raises(ValueError, match="optimizer"):
        FitConfig(optimizer="sgd")


# (the delay's closed-loop gradient, like every other parameter type's, is checked against central
# finite differences in tests/test_closed_loop_gradients.py)


def _no_simulation(*args, **kwargs):
    raise AssertionError("simulated before the options were checked")


@pytest.mark.parametrize("make, message", [
    (lambda: fit_reflex(StretchLoss(_curves(np.ones((2, len(ANGLES)))), default_fit_parameters("hybrid"),
                                    spasticity_preset("hybrid", 0.0), SHORT), FitConfig(progress=False),
                        {"gain": 50.0}), "initial value of gain = 50.0 must lie in [0, 10]"),
    (lambda: fit_reflex(StretchLoss(_curves(np.ones((2, len(ANGLES)))), default_fit_parameters("hybrid"),
                                    spasticity_preset("hybrid", 0.0), SHORT), FitConfig(progress=False),
                        {"lambda": 0.3}), "unknown parameter(s) ['lambda']"),
    (lambda: StretchLoss(_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0), SHORT,
                         checkpoint_every=0), "checkpoint_every must be a whole number of plant steps ≥ 1"),
    (lambda: StretchLoss(_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0), SHORT,
                         compile="aot", checkpoint_every=50), "compile='aot' computes them by forward mode or through a build pair"),
    (lambda: StretchLoss(_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0),
                         StretchProtocol(start_deg=160.0, end_deg=80.0)), "start_deg (160.0) must be smaller than end_deg"),
    (lambda: StretchLoss(_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0),
                         StretchProtocol(end_deg=200.0)), "end_deg=200.0 must lie in the joint range"),
    (lambda: FitConfig(restarts=0), "restarts must be a whole number ≥ 1, got 0"),
    (lambda: FitConfig(iterations=-1), "iterations must be a whole number ≥ 0, got -1"),
    (lambda: FitConfig(iterations=2.5), "iterations must be a whole number ≥ 0, got 2.5"),
    (lambda: FitConfig(tolerance=-1.0), "tolerance must be ≥ 0"),
    (lambda: FitConfig(learning_rate=0.0), "learning_rate must be > 0"),
])
def test_options_are_checked_before_any_simulation(monkeypatch, make, message):
    """Each bad option is refused with its own name and range, before anything is simulated
    (the rollouts are replaced by a function that fails the test)."""
    monkeypatch.setattr(fitting, "run_stretch", _no_simulation)
    with pytest.raises(ValueError) as info:
        make()
    assert message in str(info.value), str(info.value)
    assert "patience" not in str(info.value) or "patience" in message


def test_compiled_and_checkpointed_losses_match_eager(generator):
    """The loss and its gradient are the same numbers whether the rollout runs eagerly, as one
    compiled scan (``compile=True``, the generator's graph), or under gradient checkpointing
    (``checkpoint_every``), eager or compiled (two compiled chunks, 259 + 209 of the loss' 468 steps, which
    backward recomputes through the compiled chunk): float64 round-off of a different operation
    order, measured ≤ 1e-12 N·m."""
    ref = _generate(generator, [1.8, 0.25])
    x0 = torch.tensor([[2.2, 0.2]], dtype=torch.float64)
    out = {}
    for key, compile, ck in (("eager", False, None), ("compiled", True, None), ("checkpointed", False, 97),
                             ("compiled_checkpointed", True, 259)):
        loss = StretchLoss(_curves(ref), generator.parameters, generator.base, SHORT, plant=generator.plant,
                           compile=compile, checkpoint_every=ck, passive=generator.passive)
        x = x0.clone().requires_grad_(True)
        value = loss(x)
        (grad,) = torch.autograd.grad(value.sum(), x)
        out[key] = (float(value.detach()), grad[0].tolist())
    value, grad = out["eager"]
    assert value > 0.1 and all(abs(g) > 1e-3 for g in grad)  # a real residual with a gradient in both parameters
    for key in ("compiled", "checkpointed", "compiled_checkpointed"):
        assert out[key][0] == pytest.approx(value, rel=1e-9, abs=1e-12), key
        assert out[key][1] == pytest.approx(grad, rel=1e-9, abs=1e-12), key


@pytest.fixture(scope="module")
def fit_cache(tmp_path_factory) -> Path:
    """One compile cache for the forward-mode test and the CLI's fit below: both run the CLI test's
    configuration, so the two builds it needs are made once."""
    return tmp_path_factory.mktemp("fit_cache")


def _cli_curves() -> list[ReferenceCurve]:
    """The references of :func:`test_cli_fit_end_to_end`, in its order."""
    return [load_reference_csv(MCPHERSON, 90), load_reference_csv(MCPHERSON, 60)]


def _value_and_grad(loss, values) -> tuple[torch.Tensor, torch.Tensor]:
    """``loss`` at ``values`` (S, P) and its gradient, each set's RMSE summed."""
    x = torch.tensor(values, dtype=torch.float64, requires_grad=True)
    value = loss(x)
    (grad,) = torch.autograd.grad(value.sum(), x)
    return value.detach(), grad


def test_a_forward_mode_aot_loss_gives_the_autograd_gradient(fit_cache, monkeypatch, caplog):
    """``compile="aot"``: the gradient by forward mode through an ahead-of-time build of the step's
    tangent (``torchelbow.sim.aot_jvp``; the parameters' replicas in one batch) is autograd's through
    the eager rollouts, to float64 round-off, for two parameter sets and again for other values from
    the same build (the parameters are the build's inputs, not its constants). The build was checked
    with random tangents of the state and the parameters as well as the rollout's own. The loss'
    reflexes-off runs go through a plain build of their own, and its rollouts without gradient
    (``grid_rmse``, ``reflex_curves``; here three sets, more than the build's two: two groups, the
    last padded) through the forward-mode build: both equal to the eager loss' to round-off, and
    no third build. The cache starts empty, so the reflexes-off runs' build is made by a child
    process while this one builds the forward-mode step: this process builds only the latter.
    (The configuration is the CLI test's, whose fit then loads both builds.)"""
    from torchelbow.sim import aot as sim_aot, aot_jvp

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(fit_cache))
    built = []  # the builds made in this process, by module

    def counted(module):
        original = module.build

        def build(*args, **kwargs):
            built.append(module.__name__)
            return original(*args, **kwargs)

        monkeypatch.setattr(module, "build", build)

    counted(sim_aot)
    counted(aot_jvp)
    caplog.set_level(logging.INFO, logger="torchelbow")
    args = (_cli_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0), CLI_PROTOCOL)
    eager, aot = StretchLoss(*args), StretchLoss(*args, compile="aot")

    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="compile='aot'")  # no fallback to eager
        for i, values in enumerate(([[2.2, 0.2], [1.4, 0.3]], [[1.9, 0.28], [2.5, 0.15]])):
            v_ref, g_ref = _value_and_grad(eager, values)
            v_aot, g_aot = _value_and_grad(aot, values)
            assert bool((v_ref > 0.1).all()) and bool((g_ref.abs() > 1e-3).all())
            torch.testing.assert_close(v_aot, v_ref, rtol=1e-10, atol=1e-12)
            torch.testing.assert_close(g_aot, g_ref, rtol=1e-9, atol=1e-12)
            if i == 0:  # the first evaluation: the forward-mode build here, the other one beside it
                assert built == ["torchelbow.sim.aot_jvp"], built
                children = [r for r in caplog.records if "in a second process" in r.getMessage()]
                assert len(children) == 1 and aot._passive_build is None and aot._passive is not None
        sets = torch.tensor([[1.8, 0.25], [2.0, 0.35], [3.0, 0.1]], dtype=torch.float64)
        grid, curves = aot.grid_rmse(sets), aot.reflex_curves(sets)
    assert built == ["torchelbow.sim.aot_jvp"], built  # nothing more built here
    mine, theirs = aot.passive.terms.baseline, eager.passive.terms.baseline
    np.testing.assert_allclose(mine.torque_nm, theirs.torque_nm, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(mine.angle_deg.shape, theirs.angle_deg.shape)
    for name in ("viscous_damping_nm_s_per_rad", "effective_inertia_kg_m2"):
        assert getattr(aot.passive.terms, name) == pytest.approx(getattr(eager.passive.terms, name), rel=1e-9)
    grid_ref = eager.grid_rmse(sets)
    assert bool((grid_ref > 0.05).all()) and len(set(grid_ref.tolist())) == 3, grid_ref  # three different fits
    torch.testing.assert_close(grid, grid_ref, rtol=1e-9, atol=1e-9)
    curves_ref = eager.reflex_curves(sets)
    assert len(curves) == len(curves_ref) == 3 * 2
    for (a, t), (a_ref, t_ref) in zip(curves, curves_ref):
        assert a.size > 100
        np.testing.assert_allclose(a, a_ref, rtol=1e-12)
        np.testing.assert_allclose(t, t_ref, rtol=1e-9, atol=1e-9)
    builds = [json.loads(f.read_text()) for f in sorted((fit_cache / "torchelbow-aot").glob("*.json"))]
    assert sorted(bool(b.get("forward_mode")) for b in builds) == [False, True], builds  # no refusal either
    (info,) = [b for b in builds if b.get("forward_mode")]
    assert info["slots"] > 0 and info["batch"] == 2 * 2 * 2  # parameters × sets × curves
    assert info["verified_steps"] > 0 and info["verified_random_tangent_steps"] == info["verified_steps"]
    assert info["stack_bytes"] > 0


def test_a_reverse_mode_aot_loss_gives_the_autograd_gradient(fit_cache, tmp_path, monkeypatch):
    """``compile="aot"`` with more parameters than ``FORWARD_MODE_MAX_PARAMETERS`` (lowered here to 1):
    the gradient by reverse mode through the build pair with gradients (``torchelbow.sim.aot_vjp``:
    each rollout one autograd node, its backward the adjoint build) is autograd's through the eager
    rollouts, to float64 round-off, for two value sets and again for other values from the same pair
    (the parameters are its inputs). A no-grad evaluation and the rollouts without gradient
    (``grid_rmse``: three sets, two groups) run the pair's forward step: equal to eager to round-off,
    and nothing else is built. The pair's record says both builds were checked. (The module's cache
    copied: its reflexes-off build is reused, and the CLI test's count of its builds is kept.)"""
    import shutil

    from torchelbow.sim import aot as sim_aot, aot_jvp, aot_vjp

    cache = tmp_path / "cache"
    shutil.copytree(fit_cache, cache)
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(cache))
    monkeypatch.setattr(fitting, "FORWARD_MODE_MAX_PARAMETERS", 1)
    built = []  # the builds made in this process, by module

    for module in (sim_aot, aot_jvp, aot_vjp):
        def build(*args, _original=module.build, _name=module.__name__, **kwargs):
            built.append(_name)
            return _original(*args, **kwargs)

        monkeypatch.setattr(module, "build", build)
    args = (_cli_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0), CLI_PROTOCOL)
    eager, aot = StretchLoss(*args), StretchLoss(*args, compile="aot")

    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="compile='aot'")  # no fallback to eager
        for values in ([[2.2, 0.2], [1.4, 0.3]], [[1.9, 0.28], [2.5, 0.15]]):
            v_ref, g_ref = _value_and_grad(eager, values)
            v_aot, g_aot = _value_and_grad(aot, values)
            assert bool((v_ref > 0.1).all()) and bool((g_ref.abs() > 1e-3).all())
            torch.testing.assert_close(v_aot, v_ref, rtol=1e-10, atol=1e-12)
            torch.testing.assert_close(g_aot, g_ref, rtol=1e-9, atol=1e-12)
        x = torch.tensor([[1.7, 0.22], [2.1, 0.33]], dtype=torch.float64)
        with torch.no_grad():
            v_plain = aot(x)
            v_ref = eager(x)
        assert not v_plain.requires_grad
        torch.testing.assert_close(v_plain, v_ref, rtol=1e-10, atol=1e-12)
        sets = torch.tensor([[1.8, 0.25], [2.0, 0.35], [3.0, 0.1]], dtype=torch.float64)
        grid = aot.grid_rmse(sets)
    assert built.count("torchelbow.sim.aot_vjp") == 1 and "torchelbow.sim.aot_jvp" not in built, built
    grid_ref = eager.grid_rmse(sets)
    assert bool((grid_ref > 0.05).all()) and len(set(grid_ref.tolist())) == 3, grid_ref
    torch.testing.assert_close(grid, grid_ref, rtol=1e-9, atol=1e-9)
    builds = [json.loads(f.read_text()) for f in sorted((cache / "torchelbow-aot").glob("*.json"))]
    (info,) = [b for b in builds if b.get("reverse_mode")]
    assert info["slots"] > 0 and info["batch"] == 2 * 2  # sets × curves: the values are not replicated
    assert info["verified_steps"] > 0 and 0 <= info["max_abs_diff"] < 1e-9
    assert info["adjoint_in_child"] == ((os.cpu_count() or 1) > 1)  # compiled beside the forward step
    assert info["stack_bytes"] > 0 and info["adjoint_stack_bytes"] > 0  # a small batch's buffers on the stack
    assert len(list((cache / "torchelbow-aot").glob("*.adjoint.pt2"))) == 1


def test_without_its_forward_mode_build_the_loss_takes_autograd_gradients(generator, tmp_path, monkeypatch):
    """``compile="aot"`` where the forward-mode step cannot be built (here: a build that fails, as
    without a C++ compiler): the loss says so once and takes its gradients by autograd through eager
    rollouts — the eager loss' numbers bit for bit — instead of running forward mode eagerly (≈ 20×
    the cost per evaluation); the runs after a fit stay eager too."""
    from torchelbow.sim import aot, aot_jvp

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))

    def no_compiler(*args, **kwargs):
        raise aot.AotUnavailable("the forward-mode step could not be compiled ahead of time (test: no compiler)")

    monkeypatch.setattr(aot_jvp, "build", no_compiler)
    ref = _generate(generator, [1.8, 0.25])
    make = lambda compile: StretchLoss(_curves(ref), generator.parameters, generator.base, SHORT,  # noqa: E731
                                       plant=generator.plant, compile=compile, passive=generator.passive)
    eager, loss = make(False), make("aot")

    values = [[2.2, 0.2], [1.4, 0.3]]
    with pytest.warns(AotFallbackWarning, match=r"test: no compiler.*by autograd through eager rollouts"):
        v, g = _value_and_grad(loss, values)
    v_ref, g_ref = _value_and_grad(eager, values)
    assert torch.equal(v, v_ref) and torch.equal(g, g_ref) and bool((g_ref.abs() > 1e-3).all())
    with warnings.catch_warnings():
        warnings.simplefilter("error", AotFallbackWarning)  # said once: the loss does not try again
        v2, g2 = _value_and_grad(loss, values)
        assert torch.equal(v2, v_ref) and torch.equal(g2, g_ref)
        assert torch.equal(loss.grid_rmse(torch.tensor(values, dtype=torch.float64)),
                           eager.grid_rmse(torch.tensor(values, dtype=torch.float64)))


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_rollouts_without_gradient_whose_build_is_gone_run_eagerly_saying_why(generator, tmp_path, monkeypatch,
                                                                               mode):
    """After an ``"aot"`` fit (here: a loss that records a build of 2 sets, forward mode or the
    reverse-mode pair), the rollouts without gradient (``grid_rmse``) go through that build; where
    it cannot be loaded or made any more (its cache cleared and no compiler), they say so and run
    once eagerly without gradient — the eager loss' numbers bit for bit — instead of raising."""
    from torchelbow.sim import aot, aot_jvp, aot_vjp

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))

    def no_compiler(*args, **kwargs):
        raise aot.AotUnavailable("the step could not be compiled ahead of time (test: no compiler)")

    for module in (aot, aot_jvp, aot_vjp):
        monkeypatch.setattr(module, "build", no_compiler)
    ref = _generate(generator, [1.8, 0.25])
    make = lambda compile: StretchLoss(_curves(ref), generator.parameters, generator.base, SHORT,  # noqa: E731
                                       plant=generator.plant, compile=compile, passive=generator.passive)
    eager, loss = make(False), make("aot")
    setattr(loss, f"_{mode}_mode_sets", 2)  # as an evaluation through the build leaves it
    sets = torch.tensor([[2.2, 0.2], [1.4, 0.3], [1.9, 0.28]], dtype=torch.float64)
    with pytest.warns(AotFallbackWarning, match=r"test: no compiler.*rollouts without gradient run eagerly"):
        grid = loss.grid_rmse(sets)
    grid_ref = eager.grid_rmse(sets)
    assert len(set(grid_ref.tolist())) == 3 and torch.equal(grid, grid_ref), (grid, grid_ref)


def test_a_child_build_that_fails_or_cannot_start_leaves_the_work_to_the_parent(caplog):
    """The child that builds a loss' reflexes-off runs is best effort: one that fails is reported
    at DEBUG with its error, one that cannot be started (an unpicklable loss) is not started, and
    neither leaves files behind; the loss then runs them itself (``StretchLoss.passive``)."""
    from torchelbow.sim.child import ChildProcess

    caplog.set_level(logging.DEBUG, logger="torchelbow")
    # pickles, but is no loss: the child fails on it
    child = ChildProcess.start(fitting._passive_child, types.SimpleNamespace(_baseline_velocity_deg_s=10.0), "test")
    assert child is not None and child._folder.is_dir()
    assert child.wait() is False
    assert child.returncode != 0 and not child._folder.exists()
    (failed,) = [r.getMessage() for r in caplog.records if "ended with status" in r.getMessage()]
    assert "_passive_terms" in failed  # the child's own error, from its stderr
    assert ChildProcess.start(fitting._passive_child, types.SimpleNamespace(f=lambda: 0), "test") is None
    assert any("no child process" in r.getMessage() for r in caplog.records)


def test_the_loss_rollouts_stop_after_the_ramps_with_the_same_numbers(generator):
    """The loss' rollouts end at the first step after the last ramp (``run_stretch(stop_after_ramp=
    True)``): the hold after it is not simulated, and the loss and its gradient are bit for bit
    those of the whole stretch (every step before the cut is the same; the loss reads the ramps only)."""
    ref = _generate(generator, [1.8, 0.25])
    loss = StretchLoss(_curves(ref), generator.parameters, generator.base, SHORT, plant=generator.plant,
                       passive=generator.passive)
    x = torch.tensor([[2.2, 0.2], [1.4, 0.3]], dtype=torch.float64, requires_grad=True)
    out = {}
    for whole in (False, True):
        res = loss.simulate(x, whole=whole)
        value = loss.rmse_from(res)
        (grad,) = torch.autograd.grad(value.sum(), x)
        out[whole] = res, value.detach(), grad
    (cut, v_cut, g_cut), (full, v_full, g_full) = out[False], out[True]
    T = cut.record.q.shape[1]
    assert T < full.record.q.shape[1]
    on_ramp = full.on_ramp
    last = int(on_ramp.any(dim=0).nonzero().max())
    assert T == last + 2  # the ramps and the one sample after them, off every ramp
    assert bool(on_ramp[:, :T].eq(cut.on_ramp).all()) and not bool(cut.on_ramp[:, -1].any())
    assert torch.equal(cut.record.q, full.record.q[:, :T])
    assert torch.equal(cut.record.motor_torque, full.record.motor_torque[:, :T])
    assert int(cut.n_steps.max()) == T
    assert torch.equal(v_cut, v_full) and v_cut.min() > 0.1
    assert torch.equal(g_cut, g_full) and bool((g_cut.abs() > 1e-3).all())


def test_grid_rmse_against_numpy(generator):
    """``grid_rmse`` (fit.json's ``rmse_grid_nm``): the simulated T_s on the ramp (``reflex_curves``)
    and the reference, both interpolated with numpy at the grid angles inside the reference's and
    the stretch's range; ``hand_picked_values`` gives G = 2, λ = 0.35."""
    ref = [ReferenceCurve(90.0, np.array([120.0, 85.0, 100.0, 110.0]), np.array([2.0, 0.1, 0.6, 1.2]))]
    ref = [ReferenceCurve(90.0, np.sort(ref[0].angle_deg), ref[0].torque_nm[np.argsort(ref[0].angle_deg)])]
    loss = StretchLoss(ref, generator.parameters, generator.base, SHORT, plant=generator.plant,
                       passive=generator.passive)
    hand = fitting.hand_picked_values(loss.parameters, SHORT)
    assert hand.tolist() == [[2.0, 0.35]]
    values = torch.cat([torch.tensor([[1.5, 0.2]], dtype=torch.float64), hand])
    grid = loss.grid_rmse(values).numpy()
    g = fitting.RMSE_GRID_DEG
    assert g.size == 100 and g[0] == 81.0 and g[-1] == 148.0
    inside = g[(g >= 85.0) & (g <= 120.0)]  # the reference's range (inside the stretch 80–130)
    expected = []
    for a, ts in loss.reflex_curves(values):
        assert bool(np.all(np.diff(a) > 0))  # a monotonic ramp: np.interp applies
        err = np.interp(inside, a, ts) - np.interp(inside, ref[0].angle_deg, ref[0].torque_nm)
        expected.append(np.sqrt(np.mean(err**2)))
    assert grid == pytest.approx(expected, rel=1e-9)


# ---------------------------------------------------------------------------------------------- divergence
@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_fit_diverged_names_last_good_parameters(optimizer):
    params = default_fit_parameters("hybrid")
    loss = _FakeLoss(params, [3.0, 0.3], nan_at=3)
    with pytest.raises(FitDivergedError, match="non-finite at iteration") as info:
        fit_reflex(loss, FitConfig(optimizer=optimizer, iterations=10, progress=False), {"gain": 2.0, "threshold": 0.35})
    good = info.value.last_good_params
    assert set(good) == {"gain", "threshold"} and all(math.isfinite(v) for v in good.values())
    assert "last good parameters" in str(info.value)
    # the best point of any restart (4, the default) in the two finite evaluations
    finite = torch.cat(loss.batches[:2])
    losses = _FakeLoss(params, [3.0, 0.3])(finite)
    assert finite.shape == (8, 2)
    assert [good["gain"], good["threshold"]] == pytest.approx(finite[int(torch.argmin(losses))].tolist())
    # a simulation that fails on non-finite values mid-fit is a divergence too
    with pytest.raises(FitDivergedError, match="simulation failed"):
        fit_reflex(_FakeLoss(params, [3.0, 0.3], error_at=2), FitConfig(optimizer=optimizer, progress=False))


def test_real_loss_nan_at_iteration_2_raises(generator):
    """A StretchLoss subclass that returns NaN from its second evaluation on (the first is real)."""

    class NaNLoss(StretchLoss):
        calls = 0

        def __call__(self, values):
            NaNLoss.calls += 1
            out = super().__call__(values)
            return out * float("nan") if NaNLoss.calls >= 2 else out

    loss = NaNLoss(_curves(_generate(generator, [2.0, 0.2])), generator.parameters, generator.base, SHORT,
                   plant=generator.plant, compile=True, passive=generator.passive)
    with pytest.raises(FitDivergedError) as info:
        fit_reflex(loss, FitConfig(optimizer="adam", iterations=5, restarts=1, progress=False), {"gain": 1.5, "threshold": 0.3})
    assert info.value.last_good_params == pytest.approx({"gain": 1.5, "threshold": 0.3}, abs=1e-6)


def test_cli_diverged_exits_1_without_fit_json(tmp_path, capsys, monkeypatch, generator):
    calls = []

    def nan_from_second(self, values):
        calls.append(1)
        out = (values - 1.0).pow(2).sum(1).add(1.0).sqrt()
        return out * float("nan") if len(calls) >= 2 else out

    monkeypatch.setattr(StretchLoss, "__call__", nan_from_second)
    passive = generator.passive  # (computed before the patch: the generator's own terms are lazy)
    monkeypatch.setattr(StretchLoss, "_passive_terms", lambda self, v: passive)  # skip the reflex-off runs
    out = tmp_path / "fit"
    rc = main(["fit", "--reference", str(MCPHERSON), "--velocity", "90", "--iterations", "5", "--no-compile",
               *SHORT_ARGS, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "fit diverged" in err and "last good parameters" in err and "'gain'" in err
    assert not (out / "fit.json").exists()


# ---------------------------------------------------------------------------------------------- CLI
def test_cli_fit_end_to_end(tmp_path, capsys, fit_cache, monkeypatch):
    """``torchelbow fit`` on the short protocol: two references, two restarts, two L-BFGS
    iterations, the forward-mode default. It needs two builds, the reflexes-off runs' and the
    forward-mode one (loaded when the forward-mode test above made them), and no other: the runs
    after the fit go through the forward-mode build."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(fit_cache))
    out = tmp_path / "fit"
    rc = main(["fit", "--reference", str(MCPHERSON), "--velocity", "90", "--reference", str(MCPHERSON),
               "--velocity", "60", "--model", "length", "--iterations", "2", "--restarts", "2",
               "--initial", "gain=2,threshold=0.2", *SHORT_ARGS, "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "lie outside the stretch range" in captured.out  # McPherson points beyond 130° / before 80°
    builds = sorted(p.name for p in (fit_cache / "torchelbow-aot").glob("*.json"))
    assert len(builds) == 2, builds
    doc = json.loads((out / "fit.json").read_text())
    assert {"params", "rmse_nm", "initial_rmse_nm", "iterations", "wall_s"} <= set(doc)
    assert set(doc["params"]) == {"gain", "threshold"} and doc["iterations"] <= 2
    assert all(math.isfinite(v) for v in doc["params"].values())
    angles = load_reference_csv(MCPHERSON, 90).angle_deg
    assert doc["rmse_nm"] <= doc["initial_rmse_nm"] and doc["n_points_used"] == 2 * int(((angles >= 80) & (angles <= 130)).sum())
    assert (out / "fit.png").stat().st_size > 10_000
    # the reported RMSEs are the loss at the reported parameters and at the start, recomputed here
    # independently (eager rollouts, a fresh loss with its own reflexes-off runs)
    assert doc["profile"] == "physiological"
    check = StretchLoss(_cli_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0), CLI_PROTOCOL)
    with torch.no_grad():
        rmse = check(torch.tensor([[doc["params"]["gain"], doc["params"]["threshold"]], [2.0, 0.2]],
                                  dtype=torch.float64))
    assert float(rmse[0]) == pytest.approx(doc["rmse_nm"], rel=1e-9)
    assert float(rmse[1]) == pytest.approx(doc["initial_rmse_nm"], rel=1e-9)
    # the grid scores (issue 12): the fitted and the hand-picked G = 2, λ = 0.35, recomputed the same way
    grid = check.grid_rmse(torch.tensor([[doc["params"]["gain"], doc["params"]["threshold"]], [2.0, 0.35]],
                                        dtype=torch.float64))
    assert float(grid[0]) == pytest.approx(doc["rmse_grid_nm"], rel=1e-9)
    assert float(grid[1]) == pytest.approx(doc["hand_picked_rmse_grid_nm"], rel=1e-9)


def _write(path, text):
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("content, velocity, message", [
    ("", "90", "empty"),
    ("# only a comment\n", "90", "empty"),
    ("angle_deg,torque_nm\n100,1\n110,abc\n120,3\n", "90", "line 3 is not numeric"),
    ("angle_deg,torque_nm\n100,1\n110,nan\n120,3\n", "90", "NaN or inf"),
    ("angle_deg,torque_nm\n100,1\n110,2\n", "90", "at least 3 points, got 2"),
    ("angle,torque\n100,1\n110,2\n120,3\n", "90", "expected header"),
    ("angle_deg,torque_nm\n20,1\n30,2\n40,3\n170,4\n", "90", "0 reference point(s) lie inside the stretch range"),
    ("angle_deg,torque_nm\n100,1\n110,2\n120,3\n", "0", "velocity must be > 0"),
    ("angle_deg,torque_nm\n100,1\n110,2\n120,3\n", "-30", "velocity must be > 0"),
    ("angle_deg,torque_nm\n100,1\n110,2\n120,3\n", "nan", "velocity must be > 0"),
    ("angle_deg,torque_nm\n100,1\n110,2\n120,3\n", "200", "stretch velocity 200"),
])
def test_cli_bad_reference(tmp_path, capsys, content, velocity, message):
    ref = _write(tmp_path / "ref.csv", content)
    rc = main(["fit", "--reference", ref, "--velocity", velocity, "--no-compile", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("torchelbow: error:") and message in err, err
    assert not (tmp_path / "o").exists()


def test_cli_bad_options(tmp_path, capsys):
    ref = str(MCPHERSON)
    cases = [(["--velocity", "90", "--velocity", "60"], "one --velocity per --reference"),
             (["--velocity", "90", "--initial", "gain=2,lambda=0.3"], "unknown parameter(s) ['lambda']"),
             (["--velocity", "90", "--initial", "gain"], "NAME=VALUE"),
             (["--velocity", "90", "--params", "gain_lenght"], "unknown reflex parameter"),
             (["--velocity", "90", "--compile", "scan"], "argument --no-compile: not allowed with argument --compile")]
    for extra, message in cases:
        rc = main(["fit", "--reference", ref, *extra, "--iterations", "0", "--no-compile", *SHORT_ARGS,
                   "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert rc == 2 and message in err, (extra, err)
    rc = main(["fit", "--reference", str(tmp_path / "missing.csv"), "--velocity", "90"])
    assert rc == 2 and "not found" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- reference files
POINTS = "100,1\n110,2.5\n120,3\n"


def test_reader_accepts_a_byte_order_mark_and_extra_columns(tmp_path):
    """A spreadsheet's "CSV UTF-8" export starts with a BOM; it reads like the plain file."""
    plain = tmp_path / "plain.csv"
    plain.write_text("angle_deg,torque_nm\n" + POINTS)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes().replace(b"\n", b"\r\n"))  # BOM and Windows line ends
    for path in (plain, bom):
        t = read_angle_torque_csv(path)
        assert t.angle_deg.tolist() == [100.0, 110.0, 120.0] and t.torque_nm.tolist() == [1.0, 2.5, 3.0]
        assert t.source == str(path)
    extra = tmp_path / "extra.csv"
    extra.write_text("# note\ntorque_nm,subject,angle_deg\n3,a,120\n1,a,100\n")
    t = read_angle_torque_csv(extra)
    assert t.angle_deg.tolist() == [100.0, 120.0] and t.torque_nm.tolist() == [1.0, 3.0]
    assert load_reference_csv(bom, 90).torque_nm.tolist() == [1.0, 2.5, 3.0]


@pytest.mark.parametrize("data, message", [
    (b"angle_deg;torque_nm\n100;1\n110;2,5\n120;3\n", "separated by semicolons"),
    (b"angle_deg\ttorque_nm\n100\t1\n110\t2\n120\t3\n", "separated by tabs"),
    (b"angle_deg,torque_nm\n100,1\n110,2,5\n120,3\n", "line 3 has 3 fields for the 2 columns"),
    (b'angle_deg,torque_nm\n100,1\n110,"2,5"\n120,3\n', "line 3 is not numeric (decimal commas?"),
    (b"PK\x03\x04\x14\x00\x06\x00\x08\x00\x00\x00!\x00", "not a text file"),  # an .xlsx (zip) header
    (b"angle_deg,torque_nm\n100,1\n110,\xb02\n", "not UTF-8 text"),
])
def test_reader_refuses_spreadsheet_formats_with_the_file_and_a_fix(tmp_path, data, message):
    path = tmp_path / "patient.csv"
    path.write_bytes(data)
    with pytest.raises(ReferenceCurveError) as info:
        read_angle_torque_csv(path)
    text = str(info.value)
    assert message in text and str(path) in text, text
    if "line 3" not in message:  # whole-file problems: say how to re-export
        assert "'.' as the decimal point" in text, text


def test_cli_reads_bom_reference(tmp_path, capsys, monkeypatch, generator):
    """``torchelbow fit`` on a BOM file (zero iterations, passive terms reused): exit 0 and fit.json."""
    passive = generator.passive  # (computed before the patch: the generator's own terms are lazy)
    monkeypatch.setattr(StretchLoss, "_passive_terms", lambda self, v: passive)
    ref = tmp_path / "bom.csv"
    ref.write_bytes(b"\xef\xbb\xbfangle_deg,torque_nm\r\n" + b"".join(f"{a:g},0.5\r\n".encode() for a in ANGLES))
    rc = main(["fit", "--reference", str(ref), "--velocity", "90", "--model", "length", "--iterations", "0",
               "--restarts", "1", "--no-compile", *SHORT_ARGS, "--out", str(tmp_path / "o")])
    assert rc == 0, capsys.readouterr().err
    assert json.loads((tmp_path / "o" / "fit.json").read_text())["n_points_used"] == len(ANGLES)


def test_mcpherson_loader_is_the_reference_reader():
    from torchelbow.experiment.analysis import load_mcpherson_reference

    a, t = load_mcpherson_reference()
    table = read_angle_torque_csv(MCPHERSON)
    assert a.tolist() == table.angle_deg.tolist() and t.tolist() == table.torque_nm.tolist()
    assert bool(np.all(np.diff(a) >= 0)) and len(a) == 27


def test_load_reference_csv_sorts_and_keeps_source():
    c = load_reference_csv(MCPHERSON, 90)
    assert c.velocity_deg_s == 90.0 and len(c.angle_deg) == 27 and bool(np.all(np.diff(c.angle_deg) >= 0))
    assert c.source.endswith("mcpherson2019_reflex_torque.csv")
    with pytest.raises(ReferenceCurveError):
        StretchLoss([], default_fit_parameters("length"), spasticity_preset("length", 0.0), SHORT)


@pytest.mark.parametrize("compile_", [True, False])
def test_fit_bar_says_what_the_first_evaluation_does(capsys, monkeypatch, plant, compile_):
    """Issue 11.10: the bar does not sit silently at 0 % during the first (compiling) evaluation:
    its text says so, and the RMSE replaces it once that evaluation is done."""
    loss = StretchLoss(_curves(), default_fit_parameters("length"), spasticity_preset("length", 0.0), SHORT,
                       plant=plant, compile=compile_, baseline_velocity_deg_s=60.0)
    seen = []

    def fake_rmse(self, values):  # records what the bar shows while the first evaluation runs
        seen.append(capsys.readouterr().err)
        return (values - 1.0).pow(2).sum(1).add(1.0).sqrt()

    monkeypatch.setattr(StretchLoss, "__call__", fake_rmse)
    fit_reflex(loss, FitConfig(iterations=1, restarts=1, progress=True, report_grid=False))
    assert "first loss + gradient evaluation" in seen[0]
    assert ("building the compiled rollouts" in seen[0]) == compile_
    assert "rmse_nm=" in seen[-1] + capsys.readouterr().err
