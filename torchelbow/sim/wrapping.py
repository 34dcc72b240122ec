"""Differentiable tendon wrapping around spheres and cylinders, as MuJoCo does it (E1).

A batched re-derivation of MuJoCo's ``mju_wrap`` / ``wrap_circle`` (engine_util_misc.c): the
two sites are mapped into the wrap geom's frame, reduced to a 2-D circle problem (the plane
through both sites and the centre for a sphere, the cross-section for a cylinder), the two
tangent solutions are built, the side site (or, without one, the shorter path) picks one, and a
cylinder's helix is unrolled. Written by hand because no library implements MuJoCo's exact
side-site semantics; every discrete choice (wrap or not, which side) is a ``torch.where``
so the result is piecewise smooth in the site positions and differentiable inside each piece.

The geometry is written on *components*: a vector is a tuple of tensors ``(x, y[, z])`` of any
broadcastable shape, so that every operation is elementwise (``torch.compile`` fuses the whole
wrap into one vectorised loop over the batch, whatever the batch's position in the shape).
:func:`wrap` is the tensor interface, ``(..., 3)`` / ``(...)`` tensors that broadcast together.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
from torchelbow.conventions import MJ_MINVAL


__all__ = ["WrapResult", "wrap", "wrap_local"]

Vec = tuple  # tuple of component tensors


class WrapResult(NamedTuple):
    """Result of wrapping one segment; where ``wrapped`` is False the other fields are unused."""

    length: torch.Tensor  # (...) length of the path on the geom surface, m
    point0: torch.Tensor  # (..., 3) tangent point after site 0, world frame
    point1: torch.Tensor  # (..., 3) tangent point before site 1, world frame
    wrapped: torch.Tensor  # (...) bool


def _dot(a: Vec, b: Vec) -> torch.Tensor:
    out = a[0] * b[0]
    for x, y in zip(a[1:], b[1:]):
        out = out + x * y
    return out


def _norm(a: Vec) -> torch.Tensor:
    return torch.sqrt(_dot(a, a))


def _sub(a: Vec, b: Vec) -> Vec:
    return tuple(x - y for x, y in zip(a, b))


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _safe(x: torch.Tensor, ok: torch.Tensor, fill: float = 1.0) -> torch.Tensor:
    """x where ok, else a harmless constant: keeps NaN/inf out of gradients of unused branches."""
    return torch.where(ok, x, torch.full_like(x, fill))


def _normalize(v: Vec) -> Vec:
    """MuJoCo's ``mju_normalize``: v / |v|, or the first unit vector where |v| < mjMINVAL."""
    n = _norm(v)
    ok = n >= MJ_MINVAL
    ns = _safe(n, ok)
    return tuple(torch.where(ok, c / ns, torch.full_like(c, 1.0 if i == 0 else 0.0)) for i, c in enumerate(v))


# Segments closer to parallel than this (|sin| of the angle between them) count as not crossing.
# MuJoCo's is_intersect only skips |det| < mjMINVAL; next to a wrap switch the two tangent segments
# of the right solution become collinear, their crossing parameters a, b -> 1 are decided by
# round-off (relative error ~eps/sin), and the right tangent solution was rejected at random in a
# band of ~1e-8 rad of joint angle below the switch, giving 2.7 cm length jumps that MuJoCo's own
# evaluation does not show (tests/test_paths.py). Nearly parallel tangent segments can only be the
# near-tangent case, where "not crossing" is the right answer.
PARALLEL_SIN = 1e-6


def _segments_intersect(p1: Vec, p2: Vec, p3: Vec, p4: Vec) -> torch.Tensor:
    """2-D segments p1–p2 and p3–p4 cross (MuJoCo's ``is_intersect``, nearly parallel segments
    excepted, see :data:`PARALLEL_SIN`)."""
    d21x, d21y = p2[0] - p1[0], p2[1] - p1[1]
    d43x, d43y = p4[0] - p3[0], p4[1] - p3[1]
    d13x, d13y = p1[0] - p3[0], p1[1] - p3[1]
    det = d43y * d21x - d43x * d21y
    scale = torch.sqrt(d21x * d21x + d21y * d21y) * torch.sqrt(d43x * d43x + d43y * d43y)
    ok = (det.abs() >= MJ_MINVAL) & (det.abs() >= PARALLEL_SIN * scale)
    det = _safe(det, ok)
    a = (d43x * d13y - d43y * d13x) / det
    b = (d21x * d13y - d21y * d13x) / det
    return ok & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)


def _wrap_circle(d0: Vec, d1: Vec, side: Vec | None, radius: torch.Tensor):
    """Tangent points of the shortest/side-selected path from d0 to d1 around a circle at the origin.

    2-D component vectors. Returns (t0, t1, arc_length, wrapped).
    """
    sq0, sq1 = _dot(d0, d0), _dot(d1, d1)
    sqr = radius * radius
    dif = _sub(d1, d0)
    dd = _dot(dif, dif)
    wrapped = (sq0 >= sqr) & (sq1 >= sqr) & (radius >= MJ_MINVAL) & (dd >= MJ_MINVAL)

    # nearest point of the segment to the centre: no wrap if it misses the circle on the side-site side
    a = (-_dot(dif, d0) / _safe(dd, dd >= MJ_MINVAL)).clamp(0.0, 1.0)
    nearest = (a * dif[0] + d0[0], a * dif[1] + d0[1])
    misses = _dot(nearest, nearest) > sqr
    if side is not None:
        misses = misses & (_dot(side, nearest) >= 0)
    wrapped = wrapped & ~misses

    # the two candidate tangent pairs (sign +1 / -1)
    root0 = torch.sqrt(_safe(sq0 - sqr, wrapped))
    root1 = torch.sqrt(_safe(sq1 - sqr, wrapped))
    sq0s, sq1s = _safe(sq0, wrapped), _safe(sq1, wrapped)
    perp0 = (d0[1], -d0[0])
    perp1 = (-d1[1], d1[0])
    cands = []
    for sgn in (1.0, -1.0):
        s0 = tuple((d * sqr + sgn * radius * p * root0) / sq0s for d, p in zip(d0, perp0))
        s1 = tuple((d * sqr + sgn * radius * p * root1) / sq1s for d, p in zip(d1, perp1))
        if side is not None:
            good = _dot(_normalize((s0[0] + s1[0], s0[1] + s1[1])), side)
        else:
            diff = _sub(s0, s1)
            good = -_dot(diff, diff)
        good = torch.where(_segments_intersect(d0, s0, d1, s1), torch.full_like(good, -10000.0), good)
        cands.append((s0, s1, good))
    first = cands[0][2] > cands[1][2]
    t0 = tuple(torch.where(first, u, v) for u, v in zip(cands[0][0], cands[1][0]))
    t1 = tuple(torch.where(first, u, v) for u, v in zip(cands[0][1], cands[1][1]))
    wrapped = wrapped & ~_segments_intersect(d0, t0, d1, t1)

    # arc length; MuJoCo's mju_acos clamps to [-1, 1]: acos(1) = 0, acos(-1) = pi (the clamped ends
    # are filled in explicitly so that acos's infinite derivative there never reaches autograd)
    cos_angle = _dot(_normalize(t0), _normalize(t1)).clamp(-1.0, 1.0)
    angle = torch.acos(_safe(cos_angle, wrapped & (cos_angle.abs() < 1.0), 0.0))
    angle = torch.where(wrapped & (cos_angle >= 1.0), torch.zeros_like(angle), angle)
    angle = torch.where(wrapped & (cos_angle <= -1.0), torch.full_like(angle, math.pi), angle)
    cross = t0[1] * t1[0] - t0[0] * t1[1]
    flip = torch.where(first, cross < 0, cross > 0)
    angle = torch.where(flip, 2 * math.pi - angle, angle)
    return t0, t1, radius * angle, wrapped


def wrap_local(rel0: Vec, rel1: Vec, radius: torch.Tensor, geom_type: Literal["sphere", "cylinder"],
               side: Vec | None = None, side_planar: Vec | None = None):
    """:func:`wrap` in the wrap geom's frame, on component vectors ``(x, y, z)``.

    ``rel0``, ``rel1``, ``side``: the sites relative to the geom centre in its local axes.
    ``side_planar`` ``(x, y)``: for a cylinder, the side site already projected onto the circle
    (``normalize(side[:2]) * radius``), when it is a constant computed once (the side site moves with
    its geom). Returns ``(length, point0, point1, wrapped)``, the tangent points as component
    vectors in the same local frame.
    """
    ok = (_norm(rel0) >= MJ_MINVAL) & (_norm(rel1) >= MJ_MINVAL)

    sd = None
    if geom_type == "sphere":
        axis0 = _normalize(rel0)
        normal = _cross(rel0, rel1)
        parallel = _norm(normal) < MJ_MINVAL
        # (p0, p1) parallel: MuJoCo builds the plane from p0 and a vector with a 0 at p0's largest
        # entry (the first one of equal magnitudes, as argmax)
        ax, ay, az = (c.abs() for c in axis0)
        is_x = (ax >= ay) & (ax >= az)
        is_y = ~is_x & (ay >= az)
        is_z = ~is_x & ~is_y
        one = torch.ones_like(ax)
        alt = tuple(torch.where(m, torch.zeros_like(one), one) for m in (is_x, is_y, is_z))
        alt_normal = _cross(axis0, alt)
        normal = _normalize(tuple(torch.where(parallel, u, v) for u, v in zip(alt_normal, normal)))
        axis1 = _normalize(_cross(normal, axis0))
        d0 = (_dot(rel0, axis0), _dot(rel0, axis1))
        d1 = (_dot(rel1, axis0), _dot(rel1, axis1))
        if side is not None:
            sd = (_dot(side, axis0), _dot(side, axis1))
    elif geom_type == "cylinder":
        # the plane is the cross-section: (x, y) of the local frame (a dot with e_x, e_y is exact)
        d0, d1 = rel0[:2], rel1[:2]
        if side_planar is not None:
            sd = side_planar
        elif side is not None:
            sd = side[:2]
    else:
        raise ValueError(f"geom_type must be 'sphere' or 'cylinder', got {geom_type!r}")
    if sd is not None and side_planar is None:
        sd = tuple(c * radius for c in _normalize(sd))  # projected onto the circle (outside by parse-time check)

    t0, t1, arc, wrapped = _wrap_circle(d0, d1, sd, radius)
    wrapped = wrapped & ok

    if geom_type == "cylinder":
        # unroll the helix: height varies linearly with planar path length
        len0 = _norm(_sub(d0, t0))
        len1 = _norm(_sub(d1, t1))
        total = _safe(len0 + arc + len1, wrapped)
        dz = rel1[2] - rel0[2]
        z0 = rel0[2] + dz * len0 / total
        z1 = rel0[2] + dz * (len0 + arc) / total
        res0 = (t0[0], t0[1], z0)
        res1 = (t1[0], t1[1], z1)
        height = z1 - z0
        arc = torch.sqrt(_safe(arc * arc + height * height, wrapped))
    else:
        res0 = tuple(u * t0[0] + v * t0[1] for u, v in zip(axis0, axis1))
        res1 = tuple(u * t1[0] + v * t1[1] for u, v in zip(axis0, axis1))
    return arc, res0, res1, wrapped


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
    def local(x: torch.Tensor) -> Vec:
        return torch.einsum("...ji,...j->...i", geom_mat, x - geom_pos).unbind(-1)  # R^T (x - c)

    rel_s = local(side) if side is not None else None
    arc, res0, res1, wrapped = wrap_local(local(x0), local(x1), radius, geom_type, rel_s)
    res0, res1 = torch.stack(torch.broadcast_tensors(*res0), -1), torch.stack(torch.broadcast_tensors(*res1), -1)
    point0 = torch.einsum("...ij,...j->...i", geom_mat, res0) + geom_pos
    point1 = torch.einsum("...ij,...j->...i", geom_mat, res1) + geom_pos
    return WrapResult(arc, point0, point1, wrapped)
