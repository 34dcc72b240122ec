"""Closed-loop gradients (robot + reflex + plant, the fit's rollouts) against central finite differences.

Every parameter type a fit can move — the length, velocity and force gains and thresholds shared
by the reflex muscles, per-muscle values of each kind, and the reflex delay — is perturbed by
``±ε`` (ε = 1e-6 of its value) in float64, all perturbed copies and the centre in **one batch** of
closed-loop stretches (they are independent trials, so the batch is exact), and the autograd
gradient at the centre is compared with ``(J(θ+ε) - J(θ-ε)) / 2ε`` for two scalar functions:

* ``J_series``: the resistance torque of the whole trial (every step, holds included) weighted by
  fixed random weights — a gradient error anywhere in the time series shows;
* ``J_loss``: the fit's loss, :class:`~torchelbow.experiment.fitting.StretchLoss`'s RMSE at
  reference angles (interpolation on the ramp, inertial, viscous and elastic terms).

The parameters sit where every feedback fires inside the stretch (low thresholds), no excitation
clips and the robot does not saturate (checked), the delay at 12.55 steps (between grid points:
the fractional delay is linear between steps). Measured agreement ≤ 5e-8 relative (round-off of
the difference quotient, ≈ 1e-16 |J| / ε, plus its O(ε²) truncation); the test allows 1e-6, far
below what a wrong term (a missing chain-rule factor, a detached path, a stale delay-line sample)
produces.

The second case is the published profile's loop timing: the reflex updated every 20 ms with a
zero-order hold and no delay. Cost: two eager batches of 28 and 8 stretches of 218 and 163 steps
(80°→110° and 80°→100° at 90 °/s), each one forward and one backward (the centre appears twice, so one
backward gives both gradients), plus one reflexes-off run per case.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from torchelbow.control.reflex import ReflexConfig, ReflexParams
from torchelbow.experiment.fitting import FitParameter, ReferenceCurve, StretchLoss
from torchelbow.experiment.protocol import StretchProtocol

SHORT = StretchProtocol(start_deg=80.0, end_deg=110.0, hold_before_s=0.05, hold_after_s=0.05)
BASE = ReflexParams(gain_length=1.0, gain_velocity=1.0, gain_force=1.0, threshold_length=0.1,
                    threshold_velocity=0.05, threshold_force=0.02)
REL_TOL = 1e-6


def _shared(field: str, value: float) -> tuple[FitParameter, float]:
    hi = 10.0 if field.startswith("gain") else 1.0
    return FitParameter(field, (field,), 0.0, hi, value), value


def _muscle(field: str, muscle: int, value: float) -> tuple[FitParameter, float]:
    hi = 10.0 if field.startswith("gain") else 1.0
    return FitParameter(f"{field}[{muscle}]", (field,), 0.0, hi, value, muscle=muscle), value


ALL_TYPES = [
    _shared("gain_length", 1.5), _shared("gain_velocity", 1.2), _shared("gain_force", 1.0),
    _shared("threshold_length", 0.12), _shared("threshold_velocity", 0.06), _shared("threshold_force", 0.03),
    _muscle("gain_length", 2, 2.0), _muscle("threshold_length", 1, 0.15), _muscle("gain_velocity", 0, 0.8),
    _muscle("threshold_velocity", 0, 0.08), _muscle("gain_force", 1, 1.3), _muscle("threshold_force", 0, 0.04),
    (FitParameter("delay_s", ("delay_s",), 0.0, 0.1, 0.03), 0.0251),
]
PUBLISHED_TIMING = [_shared("gain_length", 1.5), _shared("threshold_velocity", 0.06), _muscle("gain_force", 0, 1.3)]


def _check(params_values, protocol: StretchProtocol, plant, angles=(90.0, 100.0, 105.0)) -> None:
    params = [p for p, _ in params_values]
    centre = [v for _, v in params_values]
    P = len(params)
    # the loss at three reference angles on the ramp, v_0 = the stretch's velocity (one reflexes-off run)
    loss = StretchLoss([ReferenceCurve(90.0, np.array(angles), np.array([0.5, 1.5, 2.0]))],
                       params, BASE, protocol, plant=plant, baseline_velocity_deg_s=90.0)
    eps = torch.tensor([1e-6 * abs(v) for v in centre], dtype=torch.float64)
    # rows: centre, (θ_j + ε, θ_j - ε) for each j, and the centre again (its gradient is J_loss's)
    X = torch.tensor([centre] * (2 + 2 * P), dtype=torch.float64)
    for j in range(P):
        X[1 + 2 * j, j] += eps[j]
        X[2 + 2 * j, j] -= eps[j]
    X.requires_grad_(True)
    res = loss.simulate(X)
    assert not bool(res.saturated.any())
    torque = res.resistance_torque_nm
    w = torch.rand(torque.shape[1], generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    j_series = (torque * w * res.valid).sum(1)
    j_loss = loss.rmse_from(res)
    # one backward for both: the trials are independent, so row 0 receives dJ_series and the last
    # row (the same centre) dJ_loss, and every other row nothing
    (grad,) = torch.autograd.grad(j_series[0] + j_loss[-1], X)
    assert bool((grad[1:-1] == 0).all())  # no cross-talk between the trials of the batch
    for name, J, g_row in (("series", j_series, grad[0]), ("loss", j_loss, grad[-1])):
        fd = (J[1:-1:2] - J[2:-1:2]).detach() / (2 * eps)
        for j, p in enumerate(params):
            assert abs(float(fd[j])) > 1e-3, (name, p.name, "insensitive: the test point is wrong")
            assert float(g_row[j]) == pytest.approx(float(fd[j]), rel=REL_TOL), (name, p.name, float(g_row[j]),
                                                                                 float(fd[j]))


def test_every_parameter_type_matches_central_differences(plant):
    _check(ALL_TYPES, SHORT, plant)


def test_zero_order_hold_reflex_matches_central_differences(plant):
    """The published loop timing: reflex every 20 ms (10 plant steps), no delay (a float delay:
    the delay line's scalar path)."""
    protocol = StretchProtocol(start_deg=80.0, end_deg=100.0, hold_before_s=0.05, hold_after_s=0.05,
                               reflex=ReflexConfig(delay_s=0.0, period_s=0.02))
    _check(PUBLISHED_TIMING, protocol, plant, angles=(88.0, 94.0, 98.0))


def test_per_muscle_delay_matches_central_differences(plant):
    """A (B, R) delay, one per trial and reflex muscle (the delay line's per-(muscle, trial) gather):
    each muscle's delay perturbed by ±ε in its own trial of one batch; the autograd gradient of the
    weighted resistance torque series at the centre vs central differences. Delays at 12.55, 9.35
    and 15.65 steps (fractional), every feedback type on (BASE). Measured agreement ≤ 1.7e-7
    relative (torch 2.13.0+cpu); the test allows REL_TOL. One eager batch of 7 stretches of 218 steps."""
    from torchelbow.experiment.protocol import Trial, run_stretch

    centre = torch.tensor([0.0251, 0.0187, 0.0313], dtype=torch.float64)
    R = centre.numel()
    eps = 1e-6 * centre
    rows = [centre.clone()]
    for r in range(R):
        for sign in (1.0, -1.0):
            row = centre.clone()
            row[r] += sign * eps[r]
            rows.append(row)
    delay = torch.stack(rows).requires_grad_(True)  # (1 + 2R, R)
    trials = [Trial(BASE, 90.0)] * delay.shape[0]
    res = run_stretch(trials, replace(SHORT, reflex=ReflexConfig(delay_s=delay)), plant=plant,
                      record=("q", "qdot", "motor_torque", "qacc"))
    assert not bool(res.saturated.any())
    torque = res.resistance_torque_nm
    w = torch.rand(torque.shape[1], generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    j_series = (torque * w * res.valid).sum(1)
    (grad,) = torch.autograd.grad(j_series[0], delay)
    assert bool((grad[1:] == 0).all())  # no cross-talk between the trials of the batch
    fd = (j_series[1::2] - j_series[2::2]).detach() / (2 * eps)
    for r in range(R):
        assert abs(float(fd[r])) > 1e-3, (r, "insensitive: the test point is wrong")
        assert float(grad[0, r]) == pytest.approx(float(fd[r]), rel=REL_TOL), (r, float(grad[0, r]), float(fd[r]))


def test_a_fit_refuses_a_per_trial_or_per_muscle_protocol_delay(plant):
    """The loss builds its own batch: a (B,) or (B, R) protocol delay is refused by name."""
    for delay in (torch.full((1,), 0.03), torch.full((1, 3), 0.03)):
        with pytest.raises(ValueError, match=r"protocol.reflex.delay_s must be one delay .*\(--fit-delay\)"):
            StretchLoss([ReferenceCurve(90.0, np.array([90.0, 100.0, 105.0]), np.array([0.5, 1.5, 2.0]))],
                        [_shared("gain_length", 1.5)[0]], BASE, replace(SHORT, reflex=ReflexConfig(delay_s=delay)),
                        plant=plant, baseline_velocity_deg_s=90.0)
