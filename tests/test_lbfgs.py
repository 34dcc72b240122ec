"""The batched L-BFGS (``torchelbow.experiment.lbfgs``) on problems with known minima.

* A batch of Rosenbrock functions ``f(x, y) = (a - x)² + b (y - x²)²`` with different curvature
  (``b`` = 1 … 1000) and minima ``(a, a²)``, one per restart, from different starts: every restart
  reaches its own minimum; a restart's iterates do not depend on the others in the batch.
* Ill-conditioned quadratics (condition number 1e4) in 6 dimensions: the minimum to 1e-8.
* The line search: every accepted point satisfies the Armijo condition (recomputed here from the
  recorded evaluations), ``max_step`` bounds every trial step, a step that overshoots is
  shortened, a step along which the function still falls steeply is lengthened (the curvature
  condition), also in a valley of negative curvature where backtracking alone creeps; a flat
  restart is frozen at once while the others go on; bad arguments are refused.
"""

from __future__ import annotations

import math

import pytest
import torch

from torchelbow.experiment.lbfgs import batched_lbfgs

A = torch.tensor([1.0, -0.5, 2.0, 1.5], dtype=torch.float64)
B = torch.tensor([1.0, 10.0, 100.0, 1000.0], dtype=torch.float64)
X0 = torch.tensor([[-1.2, 1.0], [2.0, -1.0], [0.0, 0.0], [-1.0, 3.0]], dtype=torch.float64)


def rosenbrock(a: torch.Tensor, b: torch.Tensor):
    """Batched Rosenbrock with per-row (a, b): x (S, 2) -> (f (S,), analytic gradient (S, 2))."""

    def evaluate(x):
        u, v = x[:, 0], x[:, 1]
        f = (a - u) ** 2 + b * (v - u**2) ** 2
        gu = -2 * (a - u) - 4 * b * u * (v - u**2)
        gv = 2 * b * (v - u**2)
        return f, torch.stack([gu, gv], dim=1)

    return evaluate


class Recorder:
    """Wraps an objective and records every batch it is given and its values."""

    def __init__(self, fn):
        self.fn, self.xs, self.fs = fn, [], []

    def __call__(self, x):
        f, g = self.fn(x)
        self.xs.append(x.clone())
        self.fs.append(f.clone())
        return f, g


def test_batched_rosenbrock_converges_to_each_minimum():
    obj = Recorder(rosenbrock(A, B))
    res = batched_lbfgs(obj, X0, max_iterations=500, history_size=10, max_line_search=20)
    minima = torch.stack([A, A**2], dim=1)
    assert all(x.shape == (4, 2) for x in obj.xs)  # all restarts in every evaluation
    assert torch.allclose(res.x, minima, atol=1e-6, rtol=0), (res.x, res.iterations)
    assert bool((res.f < 1e-12).all()) and res.evaluations == len(obj.xs)
    # the analytic gradient at the minimum is zero: the run ended by freezing every restart
    assert bool(res.frozen.all()) and res.iterations < 500


def test_restarts_do_not_influence_each_other():
    together = batched_lbfgs(rosenbrock(A, B), X0, max_iterations=25)
    for i in range(4):
        alone = batched_lbfgs(rosenbrock(A[i : i + 1], B[i : i + 1]), X0[i : i + 1], max_iterations=25)
        # a restart that stops early alone is frozen at the same point in the batch
        assert alone.iterations <= together.iterations
        assert torch.allclose(alone.x[0], together.x[i], rtol=0, atol=1e-12), i


def test_ill_conditioned_quadratic():
    torch.manual_seed(0)
    P = 6
    q, _ = torch.linalg.qr(torch.randn(P, P, dtype=torch.float64))
    H = q @ torch.diag(torch.logspace(0, 4, P, dtype=torch.float64)) @ q.T  # condition number 1e4
    xstar = torch.randn(3, P, dtype=torch.float64)

    def evaluate(x):
        d = x - xstar
        return 0.5 * ((d @ H) * d).sum(1), d @ H

    res = batched_lbfgs(evaluate, torch.zeros(3, P, dtype=torch.float64), max_iterations=200)
    assert torch.allclose(res.x, xstar, atol=1e-8, rtol=0), (res.x - xstar).abs().max()


def test_line_search_armijo_and_max_step():
    """Each iteration's accepted point satisfies f(x + t d) ≤ f(x) + c1 t gᵀd, which is checked
    here from the recorded trial points (d = trial - x over t); no trial step of any line search
    moves a coordinate by more than max_step."""
    c1, max_step = 1e-4, 0.25
    fn = rosenbrock(A, B)
    obj = Recorder(fn)
    accepted = [X0.clone()]
    batched_lbfgs(obj, X0, max_iterations=40, c1=c1, max_step=max_step,
                  callback=lambda it, x, f: accepted.append(x.clone()) and False)
    n_calls = len(obj.xs)
    assert n_calls > 41  # some line searches needed more than one evaluation (Rosenbrock's valley)
    # walk through the evaluations: the first after each accepted point is the first trial step
    k = 1
    for prev, new in zip(accepted[:-1], accepted[1:]):
        f_prev, g_prev = fn(prev)
        first = obj.xs[k]
        moving = (first - prev).abs().amax(1) > 0
        step = new - prev
        moved = step.abs().amax(1) > 0
        # Armijo along the search direction: step = t d with gᵀd = gᵀstep / t, so the condition is
        # f(new) ≤ f(prev) + c1 gᵀstep whatever t is
        f_new, _ = fn(new)
        assert bool((f_new[moved] <= f_prev[moved] + c1 * (g_prev * step).sum(1)[moved] + 1e-15).all())
        assert bool(((f_new <= f_prev) | ~moving).all())  # never an increase
        while k < n_calls and not torch.equal(obj.xs[k], new):
            assert bool(((obj.xs[k] - prev).abs().amax(1) <= max_step * (1 + 1e-12)).all())
            k += 1
        k += 1


def test_steep_step_is_lengthened_to_the_curvature_condition():
    """f = (x - 50)²/2 from 0: the first direction is the unit step, along which f still falls
    steeply (f'(1) = -49 < 0.9 f'(0) = -45); the line search lengthens it ×4 until the curvature
    condition holds, at t = 16 (f'(16) = -34), in 3 evaluations; with max_step = 6 it stops at the
    bound (4, then 6)."""
    def evaluate(x):
        return 0.5 * ((x - 50) ** 2).sum(1), x - 50

    obj = Recorder(evaluate)
    x0 = torch.zeros(1, 1, dtype=torch.float64)
    res = batched_lbfgs(obj, x0, max_iterations=1)
    assert res.x.item() == 16.0 and [x.item() for x in obj.xs] == [0.0, 1.0, 4.0, 16.0]
    obj = Recorder(evaluate)
    res = batched_lbfgs(obj, x0, max_iterations=1, max_step=6.0)
    assert res.x.item() == 6.0 and [x.item() for x in obj.xs] == [0.0, 1.0, 4.0, 6.0]


def test_negative_curvature_valley():
    """f(u, v) = 100 (v - u/20)² + 1 - exp(-((u - 20)/10)²): a straight valley whose floor is a
    Gaussian well, concave for |u - 20| > 7.1 where the three starts lie. A curvature pair taken
    there has sᵀy < 0 and is rejected, so backtracking alone keeps the steep walls' curvature and
    creeps along the floor (measured: u = 0 → 0.0223 after 200 iterations). The Wolfe steps reach
    the minimum (20, 1) within 40 iterations."""
    def evaluate(x):
        u, v = x[:, 0], x[:, 1]
        w, r = (u - 20) / 10, v - u / 20
        bump = torch.exp(-w**2)
        return 100 * r**2 + 1 - bump, torch.stack([-10 * r + bump * w / 5, 200 * r], 1)

    x0 = torch.tensor([[0.0, 0.3], [-5.0, 0.0], [45.0, 3.0]], dtype=torch.float64)
    res = batched_lbfgs(evaluate, x0, max_iterations=40)
    expected = torch.tensor([[20.0, 1.0]] * 3, dtype=torch.float64)
    assert torch.allclose(res.x, expected, atol=1e-6, rtol=0), res.x


def test_overshooting_step_is_shortened():
    """f = sqrt(1 + x²) - 1: its first scaled steepest-descent step from x = 10 is 1 (fine), but a
    Newton-like γ from the flat tail overshoots far past 0; backtracking must keep f decreasing."""
    def evaluate(x):
        r = torch.sqrt(1 + x**2)
        return (r - 1).sum(1), x / r

    fs = []
    res = batched_lbfgs(evaluate, torch.tensor([[10.0], [-30.0]], dtype=torch.float64), max_iterations=60,
                        callback=lambda it, x, f: fs.append(f.clone()) and False)
    assert torch.allclose(res.x, torch.zeros(2, 1, dtype=torch.float64), atol=1e-6, rtol=0)
    values = torch.stack(fs)
    assert bool((values[1:] <= values[:-1]).all())


def test_flat_restart_frozen_others_continue():
    def evaluate(x):
        f = torch.where(torch.arange(2) == 0, (x**2).sum(1), torch.zeros(2, dtype=x.dtype))
        g = torch.where((torch.arange(2) == 0).unsqueeze(1), 2 * x, torch.zeros_like(x))
        return f, g

    x0 = torch.tensor([[3.0, -4.0], [5.0, 5.0]], dtype=torch.float64)
    res = batched_lbfgs(evaluate, x0, max_iterations=50)
    assert torch.equal(res.x[1], x0[1])  # zero gradient: never moved
    assert float(res.x[0].abs().max()) < 1e-8 and bool(res.frozen.all())


def test_callback_stops_and_given_f0_saves_an_evaluation():
    fn = rosenbrock(A, B)
    obj = Recorder(fn)
    f0, g0 = fn(X0)
    res = batched_lbfgs(obj, X0, f0=f0, g0=g0, max_iterations=100, callback=lambda it, x, f: it == 3)
    assert res.iterations == 3 and res.evaluations == len(obj.xs) and not torch.equal(obj.xs[0], X0)
    res0 = batched_lbfgs(obj, X0, max_iterations=0)
    assert res0.iterations == 0 and res0.evaluations == 1 and torch.equal(res0.x, X0)


@pytest.mark.parametrize("kwargs, message", [
    (dict(max_iterations=-1), "max_iterations"), (dict(history_size=0), "history_size"),
    (dict(max_line_search=0), "max_line_search"), (dict(c1=1.0), "c1"), (dict(max_step=0.0), "max_step"),
    (dict(c1=0.5, c2=0.4), "c2"), (dict(c2=1.0), "c2"),
])
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        batched_lbfgs(rosenbrock(A, B), X0, **kwargs)
    with pytest.raises(ValueError, match=r"\(S, P\)"):
        batched_lbfgs(rosenbrock(A, B), X0[0])


def test_float32():
    res = batched_lbfgs(rosenbrock(A.float(), B.float()), X0.float(), max_iterations=500, max_line_search=20)
    assert res.x.dtype == torch.float32
    assert torch.allclose(res.x, torch.stack([A, A**2], dim=1).float(), atol=2e-3, rtol=0) and math.isfinite(
        float(res.f.max()))
