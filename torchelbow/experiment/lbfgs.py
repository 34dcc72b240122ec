"""A batched L-BFGS: S independent minimisations of P variables that share every function evaluation.

Made for fits whose evaluations are batched simulations (all restarts of a reflex fit run as one
batch of rollouts, :func:`torchelbow.experiment.fitting.fit_reflex`): the objective is called with
all S points at once, ``evaluate(x (S, P)) -> (f (S,), g (S, P))``, and the S problems never mix.
Each restart keeps its own curvature history (``history_size`` pairs) and its own step length,
found by a bracketing line search for the weak Wolfe conditions (Nocedal & Wright, *Numerical
Optimization*, 2nd ed., Alg. 7.4 two-loop recursion, §3.1 conditions (3.6), bracketing as in §3.5)
whose trial points of all restarts are evaluated together: one evaluation per iteration when every
full step is accepted, at most ``max_line_search``.

* A trial that fails sufficient decrease (Armijo, ``c1``) is shortened: by quadratic interpolation
  while nothing has been accepted, by bisection once a shorter acceptable step is known.
* A trial that decreases enough but along which the loss still falls steeply (``gᵀd < c2 g₀ᵀd``,
  the curvature condition) is kept as the fallback and *lengthened* ×4 (bisected once a too-long
  step is known). Why: with Armijo backtracking alone, a quasi-Newton step in a valley of
  negative curvature (the gain–threshold valley of a reflex fit) is always accepted at its full,
  too short length, its curvature pair has ``sᵀy < 0`` and is rejected, and the old pairs keep the
  steps short: measured, a length-model fit crept ≈ 0.007 N·m RMSE per iteration for 50
  iterations. A step that meets the curvature condition has ``sᵀy > 0``, so its pair is kept.
* When the budget ends, the last step that decreased enough is taken.

* The first step of a restart without curvature information is steepest descent scaled to unit
  ℓ1 length (as ``torch.optim.LBFGS``); later ones are scaled by ``γ = sᵀy / yᵀy``.
* ``max_step`` bounds every trial step in the ∞-norm (useful for reparameterised variables, whose
  flat tails a quasi-Newton step can otherwise reach); a step lengthened to that bound is taken.
* A curvature pair with ``sᵀy ≤ 1e-10 |s||y|`` is not stored (the update would not stay
  positive definite).
* A restart whose line search fails restarts its history from steepest descent; if that fails too,
  or its predicted decrease is at round-off level, it is *frozen*: it stays in the batch at its point
  (the batch size never changes, so a compiled objective is not rebuilt). The run ends when all
  restarts are frozen, after ``max_iterations`` iterations, or when ``callback`` says stop.

Because every per-restart quantity is computed row by row, a restart's iterates do not depend on
the other restarts in the batch (tests/test_lbfgs.py checks it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

__all__ = ["LBFGSResult", "batched_lbfgs"]

Objective = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


@dataclass
class LBFGSResult:
    """Final accepted points ``x`` (S, P), values ``f`` (S,) and gradients ``g`` (S, P);
    ``iterations`` done, ``evaluations`` of the objective (including the one at ``x0`` when it
    was not given), ``frozen`` (S,) restarts that stopped by themselves (see the module docstring)."""

    x: torch.Tensor
    f: torch.Tensor
    g: torch.Tensor
    iterations: int
    evaluations: int
    frozen: torch.Tensor


def _direction(g: torch.Tensor, pairs: list, gamma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two-loop recursion per row: ``-H g`` (S, P), and which rows had no curvature yet (S,).

    A row without a valid pair at some slot has zeros there (``rho = 0``), which leaves its
    recursion untouched."""
    q = g.clone()
    alphas = []
    for s_k, y_k, rho_k in reversed(pairs):
        a = rho_k * (s_k * q).sum(1)
        q = q - a.unsqueeze(1) * y_k
        alphas.append(a)
    fresh = gamma <= 0
    scale = torch.where(fresh, 1.0 / g.abs().sum(1).clamp(min=1.0), gamma)
    r = q * scale.unsqueeze(1)
    for (s_k, y_k, rho_k), a in zip(pairs, reversed(alphas)):
        b = rho_k * (y_k * r).sum(1)
        r = r + (a - b).unsqueeze(1) * s_k
    d = -r
    bad = ~((g * d).sum(1) < 0)  # not a descent direction (round-off): steepest descent
    if bool(bad.any()):
        d = torch.where(bad.unsqueeze(1), -g * scale.unsqueeze(1), d)
    return d, fresh | bad


def _wolfe_line_search(evaluate: Objective, x: torch.Tensor, f: torch.Tensor, g: torch.Tensor, d: torch.Tensor,
                       slope: torch.Tensor, frozen: torch.Tensor, max_step: float | None, max_line_search: int,
                       c1: float, c2: float
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """One line search per row along ``d`` (S, P) from ``x`` (S, P) (see the module docstring).

    Returns the accepted points, values and gradients (rows that found no acceptable step, and
    ``frozen`` rows, keep ``x``), which rows found a step (S,), and the evaluations spent."""
    evaluations = 0
    t = torch.ones_like(f)
    t_max = torch.full_like(f, math.inf)  # the longest step max_step allows
    if max_step is not None:
        t_max = max_step / d.abs().amax(1).clamp(min=1e-300)
        t = t.minimum(t_max)
    lo, hi = torch.zeros_like(f), torch.full_like(f, math.inf)  # bracket of the Wolfe step
    done = frozen.clone()
    found = torch.zeros_like(done)  # an Armijo step is known (x_new holds it)
    x_new, f_new, g_new = x.clone(), f.clone(), g.clone()
    for _ in range(max_line_search):
        trial = torch.where(done.unsqueeze(1), x_new, x + t.unsqueeze(1) * d)
        f_t, g_t = evaluate(trial)
        evaluations += 1
        f_t, g_t = f_t.detach(), g_t.detach()
        armijo = ~done & (f_t <= f + c1 * t * slope)  # sufficient decrease (3.6a)
        steep = armijo & ((g_t * d).sum(1) < c2 * slope)  # curvature condition (3.6b) not met
        x_new = torch.where(armijo.unsqueeze(1), trial, x_new)
        f_new = torch.where(armijo, f_t, f_new)
        g_new = torch.where(armijo.unsqueeze(1), g_t, g_new)
        found = found | armijo
        at_bound = t >= t_max * (1 - 1e-12)
        done = done | (armijo & ~steep) | (steep & at_bound & hi.isinf())
        if bool(done.all()):
            break
        too_long = ~done & ~armijo
        lo = torch.where(steep, t, lo)
        hi = torch.where(too_long, t, hi)
        # too long, nothing accepted yet: minimiser of the quadratic through f, slope and f_t,
        # kept within [0.1, 0.5] of the step
        denom = 2 * (f_t - f - t * slope)
        t_q = -slope * t * t / torch.where(denom > 0, denom, torch.ones_like(denom))
        t_q = torch.where(torch.isfinite(t_q), t_q, 0.1 * t)
        t_back = torch.minimum(torch.maximum(t_q, 0.1 * t), 0.5 * t)
        t_next = torch.where(hi.isinf(), torch.minimum(4 * t, t_max),  # still steep: lengthen
                             torch.where(lo > 0, 0.5 * (lo + hi), t_back))
        t = torch.where(done, t, t_next)
    done = done | found  # budget spent: the last step that decreased enough
    return x_new, f_new, g_new, done, evaluations


def batched_lbfgs(evaluate: Objective, x0: torch.Tensor, *, f0: torch.Tensor | None = None,
                  g0: torch.Tensor | None = None, max_iterations: int = 100, history_size: int = 10,
                  max_line_search: int = 8, max_step: float | None = None, c1: float = 1e-4,
                  c2: float = 0.9, callback: Callable[[int, torch.Tensor, torch.Tensor], bool] | None = None) -> LBFGSResult:
    """Minimise S independent objectives from ``x0`` (S, P) (see the module docstring).

    Args:
        evaluate: ``x (S, P) -> (f (S,), g (S, P))``, the values and gradients of all S problems.
        f0, g0: ``evaluate(x0)`` if already known (saves one evaluation).
        max_iterations: iterations at most (≥ 0).
        history_size: curvature pairs kept per restart (≥ 1).
        max_line_search: evaluations per line search at most (≥ 1).
        max_step: bound on every trial step's largest component (``None``: no bound).
        c1: Armijo constant, in (0, 1).
        c2: curvature constant, in (c1, 1) (0.9, the usual value for quasi-Newton methods).
        callback: ``callback(iteration, x, f)`` after each iteration (1, 2, ...) with the accepted
            points; returning True stops the run.
    """
    if x0.ndim != 2:
        raise ValueError(f"x0 must be (S, P), got shape {tuple(x0.shape)}")
    if max_iterations < 0 or history_size < 1 or max_line_search < 1:
        raise ValueError(f"max_iterations must be ≥ 0, history_size ≥ 1 and max_line_search ≥ 1; got "
                         f"{max_iterations}, {history_size}, {max_line_search}")
    if not 0 < c1 < 1:
        raise ValueError(f"c1 must lie in (0, 1), got {c1}")
    if not c1 < c2 < 1:
        raise ValueError(f"c2 must lie in (c1, 1) = ({c1}, 1), got {c2}")
    if max_step is not None and not max_step > 0:
        raise ValueError(f"max_step must be > 0 or None, got {max_step}")
    evaluations = 0
    x = x0.detach().clone()
    if f0 is None or g0 is None:
        f0, g0 = evaluate(x)
        evaluations += 1
    f, g = f0.detach().clone(), g0.detach().clone()
    S = x.shape[0]
    pairs: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []  # (s (S,P), y (S,P), rho (S,))
    gamma = torch.zeros(S, dtype=x.dtype, device=x.device)  # inverse-Hessian scale; 0 = no curvature yet
    frozen = torch.zeros(S, dtype=torch.bool, device=x.device)
    iterations = 0
    while iterations < max_iterations:
        d, fresh = _direction(g, pairs, gamma)
        slope = (g * d).sum(1)
        # nothing to gain: zero gradient or a predicted decrease at round-off level
        frozen = frozen | ~(-slope > 1e-12 * f.abs().clamp(min=1e-12))
        if bool(frozen.all()):
            break
        x_new, f_new, g_new, done, n_eval = _wolfe_line_search(evaluate, x, f, g, d, slope, frozen, max_step,
                                                               max_line_search, c1, c2)
        evaluations += n_eval
        moved = done & ~frozen
        failed = ~done
        iterations += 1
        # a failed line search: start over from steepest descent; failed from there too: freeze
        frozen = frozen | (failed & fresh)
        s_k = torch.where(moved.unsqueeze(1), x_new - x, torch.zeros_like(x))
        y_k = torch.where(moved.unsqueeze(1), g_new - g, torch.zeros_like(g))
        sy = (s_k * y_k).sum(1)
        valid = moved & (sy > 1e-10 * (s_k.norm(dim=1) * y_k.norm(dim=1)).clamp(min=1e-300))
        one = torch.ones_like(sy)
        rho = torch.where(valid, 1.0 / torch.where(valid, sy, one), torch.zeros_like(sy))
        pairs.append((torch.where(valid.unsqueeze(1), s_k, 0.0), torch.where(valid.unsqueeze(1), y_k, 0.0), rho))
        pairs = pairs[-history_size:]
        yy = (y_k * y_k).sum(1)
        gamma = torch.where(valid, sy / torch.where(valid, yy, one), gamma)
        if bool(failed.any()):
            pairs = [(torch.where(failed.unsqueeze(1), 0.0, a), torch.where(failed.unsqueeze(1), 0.0, b),
                      torch.where(failed, 0.0, c)) for a, b, c in pairs]
            gamma = torch.where(failed, torch.zeros_like(gamma), gamma)
        x, f, g = x_new, f_new, g_new
        if callback is not None and callback(iterations, x, f):
            break
    return LBFGSResult(x, f, g, iterations, evaluations, frozen)
