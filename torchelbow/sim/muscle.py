"""MuJoCo's ``muscle`` model: force–length–velocity, passive force (E2) and activation (E3).

Elementwise functions of tensors shaped ``(batch, n_muscles)`` with per-muscle parameters
shaped ``(n_muscles,)``; they follow ``mju_muscleGain``, ``mju_muscleBias`` and
``mju_muscleDynamics`` (engine_util_misc.c), branch for branch.

The plant's step uses the same equations split in two: :func:`muscle_constants` /
:func:`activation_constants` evaluate every term that depends on the parameters only (once per
parameter change, not once per step: the eager step is dominated by the number of ops), and
:func:`muscle_force_from` / :func:`activation_rate_from` the terms that depend on the state, with
the same operations in the same order as :func:`muscle_force` / :func:`activation_rate` (bitwise
the same results).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torchelbow.conventions import MJ_MINVAL


__all__ = [
    "normalized_length",
    "normalized_velocity",
    "active_force_length",
    "force_velocity",
    "passive_force_length",
    "muscle_force",
    "activation_rate",
    "MuscleConstants",
    "muscle_constants",
    "muscle_force_from",
    "ActivationConstants",
    "activation_constants",
    "activation_rate_from",
]


def normalized_length(length: torch.Tensor, lengthrange: torch.Tensor, range_: torch.Tensor,
                      optimal_length: torch.Tensor) -> torch.Tensor:
    """E2: ``L = range0 + (L_mt - LR0) / L0`` (dimensionless)."""
    return range_[..., 0] + (length - lengthrange[..., 0]) / optimal_length


def normalized_velocity(velocity: torch.Tensor, optimal_length: torch.Tensor, vmax: torch.Tensor) -> torch.Tensor:
    """E2: ``V = v_mt / (L0 * vmax)`` (dimensionless)."""
    return velocity / torch.clamp(optimal_length * vmax, min=MJ_MINVAL)


def active_force_length(L: torch.Tensor, lmin: torch.Tensor, lmax: torch.Tensor) -> torch.Tensor:
    """E2 FL: four quadratic pieces on [lmin, lmax], peak 1 at L = 1, zero outside."""
    a = 0.5 * (lmin + 1)
    b = 0.5 * (1 + lmax)
    x1 = (L - lmin) / torch.clamp(a - lmin, min=MJ_MINVAL)
    x2 = (1 - L) / torch.clamp(1 - a, min=MJ_MINVAL)
    x3 = (L - 1) / torch.clamp(b - 1, min=MJ_MINVAL)
    x4 = (lmax - L) / torch.clamp(lmax - b, min=MJ_MINVAL)
    fl = torch.where(L <= a, 0.5 * x1 * x1,
         torch.where(L <= 1, 1 - 0.5 * x2 * x2,
         torch.where(L <= b, 1 - 0.5 * x3 * x3, 0.5 * x4 * x4)))
    return torch.where((L >= lmin) & (L <= lmax), fl, torch.zeros_like(fl))


def force_velocity(V: torch.Tensor, fvmax: torch.Tensor) -> torch.Tensor:
    """E2 FV: 0 below -1, ``(V+1)^2`` on (-1, 0], ``fvmax - (y-V)^2/y`` on (0, y], ``fvmax`` above."""
    y = fvmax - 1
    fv = torch.where(V <= 0, (V + 1) ** 2, fvmax - (y - V) ** 2 / torch.clamp(y, min=MJ_MINVAL))
    fv = torch.where(V <= -1, torch.zeros_like(fv), fv)
    return torch.where(V > y, fvmax.expand_as(fv), fv)


def passive_force_length(L: torch.Tensor, lmax: torch.Tensor) -> torch.Tensor:
    """E2 FP (per unit ``fpmax``): 0 for L ≤ 1, half-quadratic up to b = (1+lmax)/2, linear beyond."""
    b = 0.5 * (1 + lmax)
    width = torch.clamp(b - 1, min=MJ_MINVAL)
    x_quad = (L - 1) / width
    x_lin = (L - b) / width
    fp = torch.where(L <= b, 0.5 * x_quad * x_quad, 0.5 + x_lin)
    return torch.where(L <= 1, torch.zeros_like(fp), fp)


def muscle_force(length: torch.Tensor, velocity: torch.Tensor, act: torch.Tensor, *, lengthrange: torch.Tensor,
                 range_: torch.Tensor, optimal_length: torch.Tensor, force: torch.Tensor, lmin: torch.Tensor,
                 lmax: torch.Tensor, vmax: torch.Tensor, fpmax: torch.Tensor, fvmax: torch.Tensor) -> torch.Tensor:
    """E2: ``actuator_force = -F0*FL*FV*act - F0*fpmax*FP`` in N (negative = pulling)."""
    L = normalized_length(length, lengthrange, range_, optimal_length)
    V = normalized_velocity(velocity, optimal_length, vmax)
    gain = -force * active_force_length(L, lmin, lmax) * force_velocity(V, fvmax)
    bias = -force * fpmax * passive_force_length(L, lmax)
    return gain * act + bias


def _smoothstep(x: torch.Tensor) -> torch.Tensor:
    """MuJoCo's ``mju_sigmoid``: quintic smoothstep on [0, 1]."""
    xc = x.clamp(0.0, 1.0)
    return xc ** 3 * (3 * xc * (2 * xc - 5) + 10)


def activation_rate(ctrl: torch.Tensor, act: torch.Tensor, tau_act: torch.Tensor, tau_deact: torch.Tensor,
                    tau_smooth: torch.Tensor) -> torch.Tensor:
    """E3: ``act_dot = (clip(u,0,1) - act) / tau``, ``tau = t_act(0.5+1.5a)`` rising,
    ``t_deact/(0.5+1.5a)`` falling, ``a = clip(act,0,1)``; optional smooth switch (dynprm[2])."""
    u = ctrl.clamp(0.0, 1.0)
    a = act.clamp(0.0, 1.0)
    t_act = tau_act * (0.5 + 1.5 * a)
    t_deact = tau_deact / (0.5 + 1.5 * a)
    dctrl = u - act
    hard = torch.where(dctrl > 0, t_act, t_deact)
    smooth = t_deact + (t_act - t_deact) * _smoothstep(dctrl / torch.clamp(tau_smooth, min=MJ_MINVAL) + 0.5)
    tau = torch.where(tau_smooth < MJ_MINVAL, hard, smooth)
    return dctrl / torch.clamp(tau, min=MJ_MINVAL)


# ----------------------------------------------------------------------------- step form
class MuscleConstants(NamedTuple):
    """The parameter-only terms of E2, each broadcasting against the (…) shape of the lengths
    (e.g. (M, 1) columns against batch-last (M, B) lengths, or (M, B) with per-trial scales), and
    0-d tensors for the scalars (an eager op with a Python scalar costs ~0.7 µs more)."""

    range0: torch.Tensor  # range[0]
    lr0: torch.Tensor  # lengthrange[0]
    optimal_length: torch.Tensor  # L0
    velocity_scale: torch.Tensor  # max(mjMINVAL, L0 vmax)
    lmin: torch.Tensor
    lmax: torch.Tensor
    fl_a: torch.Tensor  # (lmin + 1) / 2
    fl_b: torch.Tensor  # (1 + lmax) / 2, also FP's b
    fl_sign: torch.Tensor  # (4, 1, ...) +1, -1, +1, -1: FL's numerators are sign * L + offset
    fl_offset: torch.Tensor  # (4, ...) -lmin, 1, -1, lmax
    fl_width: torch.Tensor  # (4, ...) max(mjMINVAL, ·) of a - lmin, 1 - a, b - 1, lmax - b
    fl_piece_sign: torch.Tensor  # (4, 1, ...) +1, -1, -1, +1: FL's pieces are piece_sign * x²/2 + piece_offset
    fl_piece_offset: torch.Tensor  # (4, 1, ...) 0, 1, 1, 0
    fvmax: torch.Tensor
    fv_y: torch.Tensor  # fvmax - 1
    fv_y_safe: torch.Tensor  # max(mjMINVAL, fvmax - 1)
    neg_force: torch.Tensor  # -F0
    neg_force_fpmax: torch.Tensor  # -F0 fpmax
    zero: torch.Tensor  # 0-d
    half: torch.Tensor
    one: torch.Tensor
    minus_one: torch.Tensor


def _constants(values: tuple[float, ...], like: torch.Tensor) -> list[torch.Tensor]:
    """0-d tensors of ``values`` in ``like``'s dtype/device, made by ops (``torch.full``), not
    from a Python list: inside a compiled step a ``torch.tensor([...])`` becomes a lifted
    constant, which Inductor's scan (while-loop) code in torch 2.13 cannot take."""
    return [torch.full((), v, dtype=like.dtype, device=like.device) for v in values]


def muscle_constants(*, lengthrange: torch.Tensor, range_: torch.Tensor, optimal_length: torch.Tensor,
                     force: torch.Tensor, lmin: torch.Tensor, lmax: torch.Tensor, vmax: torch.Tensor,
                     fpmax: torch.Tensor, fvmax: torch.Tensor) -> MuscleConstants:
    """The parameter-only terms of :func:`muscle_force` (same arguments, same broadcasting)."""
    a = 0.5 * (lmin + 1)
    b = 0.5 * (1 + lmax)
    width = torch.stack([torch.clamp(a - lmin, min=MJ_MINVAL), torch.clamp(1 - a, min=MJ_MINVAL),
                         torch.clamp(b - 1, min=MJ_MINVAL), torch.clamp(lmax - b, min=MJ_MINVAL)])
    ones = torch.ones_like(lmin)
    offset = torch.stack([-lmin, ones, -ones, lmax])
    y = fvmax - 1
    neg_force = -force
    zero, half, one, minus_one = _constants((0.0, 0.5, 1.0, -1.0), lmin)
    column = (4,) + (1,) * (width.ndim - 1)
    fl_sign = torch.stack([one, minus_one, one, minus_one]).view(column)
    piece_sign = torch.stack([one, minus_one, minus_one, one]).view(column)
    piece_offset = torch.stack([zero, one, one, zero]).view(column)
    return MuscleConstants(range_[..., 0], lengthrange[..., 0], optimal_length,
                           torch.clamp(optimal_length * vmax, min=MJ_MINVAL), lmin, lmax, a, b, fl_sign, offset, width,
                           piece_sign, piece_offset, fvmax, y, torch.clamp(y, min=MJ_MINVAL), neg_force,
                           neg_force * fpmax, zero, half, one, minus_one)


def muscle_force_from(c: MuscleConstants, length: torch.Tensor, velocity: torch.Tensor,
                      act: torch.Tensor) -> torch.Tensor:
    """E2 ``actuator_force = -F0*FL*FV*act - F0*fpmax*FP`` in N from :func:`muscle_constants`;
    the operations of :func:`muscle_force` in its order (``x - y`` as ``x + (-y)`` and ``1 - x``
    as ``(-1) x + 1``: exact, the same numbers)."""
    L = c.range0 + (length - c.lr0) / c.optimal_length
    V = velocity / c.velocity_scale
    # FL: x1..x4 of active_force_length, (L - lmin, 1 - L, L - 1, lmax - L) / width, as one tensor
    x = (L.unsqueeze(0) * c.fl_sign + c.fl_offset) / c.fl_width
    half_sq = c.half * x * x
    p1, p2, p3, p4 = (half_sq * c.fl_piece_sign + c.fl_piece_offset).unbind(0)  # x1²/2, 1 - x2²/2, ...
    fl = torch.where(L <= c.fl_a, p1, torch.where(L <= c.one, p2, torch.where(L <= c.fl_b, p3, p4)))
    fl = torch.where((L >= c.lmin) & (L <= c.lmax), fl, c.zero)
    fv = torch.where(V <= c.zero, (V + c.one) ** 2, c.fvmax - (c.fv_y - V) ** 2 / c.fv_y_safe)
    fv = torch.where(V <= c.minus_one, c.zero, fv)
    fv = torch.where(V > c.fv_y, c.fvmax, fv)
    # FP: its quadratic piece is FL's third x²/2 (same x, same width)
    fp = torch.where(L <= c.fl_b, half_sq[2], c.half + (L - c.fl_b) / c.fl_width[2])
    fp = torch.where(L <= c.one, c.zero, fp)
    return c.neg_force * fl * fv * act + c.neg_force_fpmax * fp


class ActivationConstants(NamedTuple):
    """The parameter-only terms of E3 (:func:`activation_rate`), and its scalars as 0-d tensors."""

    tau_act: torch.Tensor
    tau_deact: torch.Tensor
    tau_smooth_safe: torch.Tensor  # max(mjMINVAL, tau_smooth)
    hard_switch: torch.Tensor  # tau_smooth < mjMINVAL (bool)
    smooth_any: bool  # some muscle has a smooth switch (False: the smooth branch is skipped)
    zero: torch.Tensor  # 0-d
    half: torch.Tensor
    three_halves: torch.Tensor
    minval: torch.Tensor  # mjMINVAL


def activation_constants(tau_act: torch.Tensor, tau_deact: torch.Tensor, tau_smooth: torch.Tensor,
                         smooth_any: bool = True) -> ActivationConstants:
    """The parameter-only terms of :func:`activation_rate`; ``smooth_any=False`` only when no
    muscle has ``tau_smooth >= mjMINVAL`` (the caller knows; a traced step keeps both branches)."""
    return ActivationConstants(tau_act, tau_deact, torch.clamp(tau_smooth, min=MJ_MINVAL), tau_smooth < MJ_MINVAL,
                               smooth_any, *_constants((0.0, 0.5, 1.5, MJ_MINVAL), tau_act))


def activation_rate_from(c: ActivationConstants, ctrl: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """E3 from :func:`activation_constants`; the operations of :func:`activation_rate` in its order."""
    u = ctrl.clamp(0.0, 1.0)
    a = act.clamp(0.0, 1.0)
    speed = c.half + c.three_halves * a
    t_act = c.tau_act * speed
    t_deact = c.tau_deact / speed
    dctrl = u - act
    tau = torch.where(dctrl > c.zero, t_act, t_deact)
    if c.smooth_any:
        smooth = t_deact + (t_act - t_deact) * _smoothstep(dctrl / c.tau_smooth_safe + 0.5)
        tau = torch.where(c.hard_switch, tau, smooth)
    return dctrl / torch.maximum(tau, c.minval)  # = clamp(tau, min=mjMINVAL)
