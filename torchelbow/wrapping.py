"""Differentiable tendon wrapping around spheres and cylinders, as MuJoCo does it (E1).

A batched re-derivation of MuJoCo's ``mju_wrap`` / ``wrap_circle`` (engine_util_misc.c): the
two sites are mapped into the wrap geom's frame, reduced to a 2-D circle problem (the plane
through both sites and the centre for a sphere, the cross-section for a cylinder), the two
tangent solutions are built, the side site (or, without one, the shorter path) picks one, and a
cylinder's helix is unrolled. Written by hand because no library implements MuJoCo's exact
side-site semantics; every discrete choice (wrap or not, which side) is a ``torch.where``
so the result is piecewise smooth in the site positions and differentiable inside each piece.

All functions take tensors shaped ``(..., 3)`` / ``(...)`` that broadcast together.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch

MJ_MINVAL = 1e-15  # MuJoCo's mjMINVAL

__all__ = ["WrapResult", "wrap"]


class WrapResult(NamedTuple):
    """Result of wrapping one segment; where ``wrapped`` is False the other fields are unused."""

    length: torch.Tensor  # (...) length of the path on the geom surface, m
    point0: torch.Tensor  # (..., 3) tangent point after site 0, world frame
    point1: torch.Tensor  # (..., 3) tangent point before site 1, world frame
    wrapped: torch.Tensor  # (...) bool


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def _safe(x: torch.Tensor, ok: torch.Tensor, fill: float = 1.0) -> torch.Tensor:
    """x where ok, else a harmless constant: keeps NaN/inf out of gradients of unused branches."""
    return torch.where(ok, x, torch.full_like(x, fill))


def _normalize(v: torch.Tensor) -> torch.Tensor:
    """MuJoCo's ``mju_normalize``: v / |v|, or the first unit vector where |v| < mjMINVAL."""
    n = v.norm(dim=-1, keepdim=True)
    ok = n >= MJ_MINVAL
    e0 = torch.zeros_like(v)
    e0[..., 0] = 1.0
    return torch.where(ok, v / _safe(n, ok), e0)


# Segments closer to parallel than this (|sin| of the angle between them) count as not crossing.
# MuJoCo's is_intersect only skips |det| < mjMINVAL; next to a wrap switch the two tangent segments
# of the right solution become collinear, their crossing parameters a, b -> 1 are decided by
# round-off (relative error ~eps/sin), and the right tangent solution was rejected at random in a
# band of ~1e-8 rad of joint angle below the switch, giving 2.7 cm length jumps that MuJoCo's own
# evaluation does not show (tests/test_paths.py). Nearly parallel tangent segments can only be the
# near-tangent case, where "not crossing" is the right answer.
PARALLEL_SIN = 1e-6


def _segments_intersect(p1: torch.Tensor, p2: torch.Tensor, p3: torch.Tensor, p4: torch.Tensor) -> torch.Tensor:
    """2-D segments p1–p2 and p3–p4 cross (MuJoCo's ``is_intersect``, nearly parallel segments
    excepted, see :data:`PARALLEL_SIN`); shapes (..., 2) → (...) bool."""
    det = (p4[..., 1] - p3[..., 1]) * (p2[..., 0] - p1[..., 0]) - (p4[..., 0] - p3[..., 0]) * (p2[..., 1] - p1[..., 1])
    scale = (p2 - p1).norm(dim=-1) * (p4 - p3).norm(dim=-1)
    ok = (det.abs() >= MJ_MINVAL) & (det.abs() >= PARALLEL_SIN * scale)
    det = _safe(det, ok)
    a = ((p4[..., 0] - p3[..., 0]) * (p1[..., 1] - p3[..., 1]) - (p4[..., 1] - p3[..., 1]) * (p1[..., 0] - p3[..., 0])) / det
    b = ((p2[..., 0] - p1[..., 0]) * (p1[..., 1] - p3[..., 1]) - (p2[..., 1] - p1[..., 1]) * (p1[..., 0] - p3[..., 0])) / det
    return ok & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)


def _wrap_circle(d0: torch.Tensor, d1: torch.Tensor, side: torch.Tensor | None, radius: torch.Tensor):
    """Tangent points of the shortest/side-selected path from d0 to d1 around a circle at the origin.

    Shapes: d0, d1, side (..., 2); radius (...). Returns (t0, t1, arc_length, wrapped).
    """
    sq0, sq1 = _dot(d0, d0), _dot(d1, d1)
    sqr = radius * radius
    dif = d1 - d0
    dd = _dot(dif, dif)
    wrapped = (sq0 >= sqr) & (sq1 >= sqr) & (radius >= MJ_MINVAL) & (dd >= MJ_MINVAL)

    # nearest point of the segment to the centre: no wrap if it misses the circle on the side-site side
    a = (-_dot(dif, d0) / _safe(dd, dd >= MJ_MINVAL)).clamp(0.0, 1.0)
    nearest = a.unsqueeze(-1) * dif + d0
    misses = _dot(nearest, nearest) > sqr
    if side is not None:
        misses = misses & (_dot(side, nearest) >= 0)
    wrapped = wrapped & ~misses

    # the two candidate tangent pairs (sign +1 / -1)
    root0 = torch.sqrt(_safe(sq0 - sqr, wrapped))
    root1 = torch.sqrt(_safe(sq1 - sqr, wrapped))
    sq0s, sq1s = _safe(sq0, wrapped), _safe(sq1, wrapped)
    perp0 = torch.stack([d0[..., 1], -d0[..., 0]], -1)
    perp1 = torch.stack([-d1[..., 1], d1[..., 0]], -1)
    r = radius.unsqueeze(-1)
    cands = []
    for sgn in (1.0, -1.0):
        s0 = (d0 * sqr.unsqueeze(-1) + sgn * r * perp0 * root0.unsqueeze(-1)) / sq0s.unsqueeze(-1)
        s1 = (d1 * sqr.unsqueeze(-1) + sgn * r * perp1 * root1.unsqueeze(-1)) / sq1s.unsqueeze(-1)
        if side is not None:
            good = _dot(_normalize(s0 + s1), side)
        else:
            diff = s0 - s1
            good = -_dot(diff, diff)
        good = torch.where(_segments_intersect(d0, s0, d1, s1), torch.full_like(good, -10000.0), good)
        cands.append((s0, s1, good))
    first = cands[0][2] > cands[1][2]
    pick = first.unsqueeze(-1)
    t0 = torch.where(pick, cands[0][0], cands[1][0])
    t1 = torch.where(pick, cands[0][1], cands[1][1])
    wrapped = wrapped & ~_segments_intersect(d0, t0, d1, t1)

    # arc length; MuJoCo's mju_acos clamps to [-1, 1]: acos(1) = 0, acos(-1) = pi (the clamped ends
    # are filled in explicitly so that acos's infinite derivative there never reaches autograd)
    cos_angle = _dot(_normalize(t0), _normalize(t1)).clamp(-1.0, 1.0)
    angle = torch.acos(_safe(cos_angle, wrapped & (cos_angle.abs() < 1.0), 0.0))
    angle = torch.where(wrapped & (cos_angle >= 1.0), torch.zeros_like(angle), angle)
    angle = torch.where(wrapped & (cos_angle <= -1.0), torch.full_like(angle, math.pi), angle)
    cross = t0[..., 1] * t1[..., 0] - t0[..., 0] * t1[..., 1]
    flip = torch.where(first, cross < 0, cross > 0)
    angle = torch.where(flip, 2 * math.pi - angle, angle)
    return t0, t1, radius * angle, wrapped


def wrap(x0: torch.Tensor, x1: torch.Tensor, geom_pos: torch.Tensor, geom_mat: torch.Tensor,
         radius: torch.Tensor, geom_type: Literal["sphere", "cylinder"],
         side: torch.Tensor | None = None) -> WrapResult:
    """Wrap the segment x0→x1 around a sphere or an (infinite) cylinder, MuJoCo's ``mju_wrap``.

    Args:
        x0, x1: (..., 3) world positions of the sites before and after the geom.
        geom_pos: (..., 3) geom centre; geom_mat: (..., 3, 3) geom orientation (columns = local axes).
        radius: (...) geom radius.
        geom_type: "sphere" or "cylinder" (cylinder axis = local z).
        side: (..., 3) world position of the side site, or None.

    Side sites inside the geom (MuJoCo's "inside wrap") are rejected when the model is parsed.
    """
    rel0 = torch.einsum("...ji,...j->...i", geom_mat, x0 - geom_pos)  # R^T (x - c)
    rel1 = torch.einsum("...ji,...j->...i", geom_mat, x1 - geom_pos)
    n0, n1 = rel0.norm(dim=-1), rel1.norm(dim=-1)
    ok = (n0 >= MJ_MINVAL) & (n1 >= MJ_MINVAL)

    if geom_type == "sphere":
        axis0 = _normalize(rel0)
        normal = torch.linalg.cross(rel0, rel1)
        parallel = normal.norm(dim=-1) < MJ_MINVAL
        # (p0, p1) parallel: MuJoCo builds the plane from p0 and a vector with a 0 at p0's largest entry
        alt = torch.ones_like(axis0).scatter(-1, axis0.abs().argmax(-1, keepdim=True), 0.0)
        normal = _normalize(torch.where(parallel.unsqueeze(-1), torch.linalg.cross(axis0, alt), normal))
        axis1 = _normalize(torch.linalg.cross(normal, axis0))
    elif geom_type == "cylinder":
        axis0 = torch.zeros_like(rel0)
        axis0[..., 0] = 1.0
        axis1 = torch.zeros_like(rel0)
        axis1[..., 1] = 1.0
    else:
        raise ValueError(f"geom_type must be 'sphere' or 'cylinder', got {geom_type!r}")

    d0 = torch.stack([_dot(rel0, axis0), _dot(rel0, axis1)], -1)
    d1 = torch.stack([_dot(rel1, axis0), _dot(rel1, axis1)], -1)
    sd = None
    if side is not None:
        rel_s = torch.einsum("...ji,...j->...i", geom_mat, side - geom_pos)
        sd = torch.stack([_dot(rel_s, axis0), _dot(rel_s, axis1)], -1)
        sd = _normalize(sd) * radius.unsqueeze(-1)  # projected onto the circle (outside by parse-time check)

    t0, t1, arc, wrapped = _wrap_circle(d0, d1, sd, radius)
    wrapped = wrapped & ok
    res0 = axis0 * t0[..., :1] + axis1 * t0[..., 1:]
    res1 = axis0 * t1[..., :1] + axis1 * t1[..., 1:]

    if geom_type == "cylinder":
        # unroll the helix: height varies linearly with planar path length
        len0 = (rel0[..., :2] - res0[..., :2]).norm(dim=-1)
        len1 = (rel1[..., :2] - res1[..., :2]).norm(dim=-1)
        total = _safe(len0 + arc + len1, wrapped)
        dz = rel1[..., 2] - rel0[..., 2]
        z0 = rel0[..., 2] + dz * len0 / total
        z1 = rel0[..., 2] + dz * (len0 + arc) / total
        res0 = torch.cat([res0[..., :2], z0.unsqueeze(-1)], -1)
        res1 = torch.cat([res1[..., :2], z1.unsqueeze(-1)], -1)
        height = z1 - z0
        arc = torch.sqrt(_safe(arc * arc + height * height, wrapped))

    point0 = torch.einsum("...ij,...j->...i", geom_mat, res0) + geom_pos
    point1 = torch.einsum("...ij,...j->...i", geom_mat, res1) + geom_pos
    return WrapResult(arc, point0, point1, wrapped)
