"""Differentiable tendon wrapping around spheres and cylinders, as MuJoCo does it (docs/physics.md E1).

A batched re-derivation of MuJoCo's ``mju_wrap`` / ``wrap_circle`` (engine_util_misc.c): the
two sites are mapped into the wrap geom's frame, reduced to a 2-D circle problem (the plane
through both sites and the centre for a sphere, the cross-section for a cylinder), the two
tangent solutions are built, the side site (or, without one, the shorter path) picks one, and a
cylinder's helix is unrolled. Written by hand because no library implements MuJoCo's exact
side-site semantics; every discrete choice (wrap or not, which side) is a ``torch.where``
so the result is piecewise smooth in the site positions and differentiable inside each piece.

Representation (eager): a vector is one tensor whose **first** dimension holds its components (3
in the geom frame, 2 in the wrap plane), ``(C, *lead, *batch)``; a dot product is ``(a * b).sum(0)``. The
two sites of a span share a "point" dimension, and the two candidate tangent solutions a "sign"
dimension, so that each step of the algorithm is one tensor op over all of them: e.g. the four
tangent-point candidates of every span are ``(2 comp, 2 sign, 2 point, S, B)`` and built by five
ops. Eager, an op costs ~2 µs of dispatch whatever its size at these sizes, so the count of ops
is the cost.

The operations and their order are those of MuJoCo's C code term by term (the component sums run
over the first dimension in order x, y, z).

:func:`wrap_local` evaluates many spans at once, spheres and cylinders through one circle
problem (:func:`wrap_circle`), with per-span side-site masks; :func:`wrap` is the tensor
interface, ``(..., 3)`` / ``(...)`` tensors that broadcast together.

:func:`wrap_local_components` is the same algorithm on component tuples ``(x, y, z)`` of
(S, B) tensors, for traced code (``torch.compile``): Inductor fuses a step whose tensors all have
one shape into a few loops, while the stacked form's broadcasts split it into ~3x more loops that
re-evaluate their inlined inputs. Both forms run the same operations in the same order and give
bitwise the same results (tests/test_paths.py).
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
from torchelbow.conventions import MJ_MINVAL


__all__ = ["WrapResult", "WrapConstants", "wrap_constants", "wrap", "wrap_local", "wrap_circle",
           "wrap_local_components", "PARALLEL_SIN", "TIP_MARGIN_EPS", "TURN_EPS"]


class WrapResult(NamedTuple):
    """Result of wrapping one segment; where ``wrapped`` is False the other fields are unused."""

    length: torch.Tensor  # (...) length of the path on the geom surface, m
    point0: torch.Tensor  # (..., 3) tangent point after site 0, world frame
    point1: torch.Tensor  # (..., 3) tangent point before site 1, world frame
    wrapped: torch.Tensor  # (...) bool


# Segments closer to parallel than this (|sin| of the angle between them) count as not crossing.
# MuJoCo's is_intersect only skips |det| < mjMINVAL; next to a wrap switch the two tangent segments
# of the right solution become collinear, their crossing parameters a, b -> 1 are decided by
# round-off (relative error ~eps/sin), and the right tangent solution was rejected at random in a
# band of ~1e-8 rad of joint angle below the switch, giving 2.7 cm length jumps that MuJoCo's own
# evaluation does not show (tests/test_paths.py). Nearly parallel tangent segments can only be the
# near-tangent case, where "not crossing" is the right answer.
PARALLEL_SIN = 1e-6

# The same round-off at a finite angle: the crossing parameters carry a relative error of about
# eps / sin (float32: 1e-4 at sin 2e-4, BRA 0.0001 rad below its switch), so a right solution with
# a, b = 1.00001 computed as 0.99993 was rejected and the path jumped 2.7 cm (float32 only). A pair
# counts as crossing only where a and b lie below 1 by more than TIP_MARGIN_EPS x eps / sin: a
# crossing within round-off of both tangent points is the near-tangent case again (float64: a
# margin of ~1e-11 at that angle, far below any parity test's resolution).
TIP_MARGIN_EPS = 8.0

# And where the chosen tangent points coincide to round-off (the path grazes the geom: wrapped or
# not is decided by round-off there, the arc is ~0), the sign of their turn is noise too, and
# MuJoCo's "go the long way" (2 pi - angle) made a full 2 pi r loop (float32: 10 cm at 4e-8 rad
# from BRA's switch). A turn counts only above TURN_EPS x eps x r^2 (|t0| = |t1| = r).
TURN_EPS = 8.0

#: the values of :class:`WrapConstants`' scalars, in field order, then ``unit`` (for a module buffer)
WRAP_SCALAR_VALUES = (0.0, 1.0, MJ_MINVAL, PARALLEL_SIN, -10000.0, math.pi, 2 * math.pi, 1.0, 0.0, 0.0)


class WrapConstants(NamedTuple):
    """Constants of the wrap computation, made once: 0-d tensors for its scalars (an eager op with
    a Python scalar operand costs ~0.7 µs more than with a tensor: the scalar is wrapped each
    time), and the terms that depend on the radii only. Build with :func:`wrap_constants`."""

    zero: torch.Tensor
    one: torch.Tensor
    minval: torch.Tensor  # mjMINVAL
    parallel_sin: torch.Tensor  # PARALLEL_SIN
    rejected: torch.Tensor  # -10000: MuJoCo's score of a tangent solution whose segments cross
    pi: torch.Tensor
    two_pi: torch.Tensor
    unit: torch.Tensor  # (3,) (1, 0, 0): mju_normalize's fallback direction
    sqr: torch.Tensor  # (S, ...) radius²
    signed_radius: torch.Tensor  # (2 sign, 2 point, S, ...) [[r, -r], [-r, r]] (see wrap_circle)
    radius_ok: torch.Tensor | None  # (S, ...) radius >= mjMINVAL; None: every radius is


def wrap_constants(radius: torch.Tensor, scalars: torch.Tensor | None = None,
                   radius_ok: torch.Tensor | None | bool = True) -> WrapConstants:
    """:class:`WrapConstants` for spans of radii ``radius`` (S, ...) in its dtype/device.

    ``scalars``: a tensor holding :data:`WRAP_SCALAR_VALUES` (e.g. a module buffer; made here if ``None``).
    ``radius_ok``: ``True`` computes ``radius >= mjMINVAL`` here, ``None`` states that every
    radius passes (a caller that checked once), or the mask itself.
    """
    if scalars is None:  # by ops, not from a list: no lifted constant when traced (see muscle._constants)
        scalars = torch.stack([torch.full((), v, dtype=radius.dtype, device=radius.device)
                               for v in WRAP_SCALAR_VALUES])
    signed = torch.stack([radius, -radius])
    if radius_ok is True:
        radius_ok = radius >= MJ_MINVAL
    return WrapConstants(*scalars.unbind(0)[:7], scalars[7:], radius * radius, torch.stack([signed, -signed], 1),
                         radius_ok)


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Dot product over the component dimension 0: (C, ...) · (C, ...) → (...)."""
    return (a * b).sum(0)


def norm(a: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the component dimension 0."""
    return torch.sqrt(dot(a, a))


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """3-D cross product over dimension 0, MuJoCo's ``mju_cross`` term order (a1 b2 - a2 b1, ...).

    By index rotation rather than ``torch.linalg.cross``, whose kernel rounds differently.
    """
    return a.roll(-1, 0) * b.roll(1, 0) - a.roll(1, 0) * b.roll(-1, 0)


def normalize(v: torch.Tensor, c: WrapConstants) -> torch.Tensor:
    """MuJoCo's ``mju_normalize`` over dimension 0: v / |v|, or the first unit vector where
    |v| < mjMINVAL."""
    n = norm(v)
    ok = n >= c.minval
    e0 = c.unit[: v.shape[0]].view((-1,) + (1,) * (v.ndim - 1))
    return torch.where(ok, v / torch.where(ok, n, c.one), e0)  # the inner where keeps 1/0 out of gradients


def _segments_intersect(base: torch.Tensor, tip: torch.Tensor, c: WrapConstants) -> torch.Tensor:
    """MuJoCo's ``is_intersect(p1, p2, p3, p4)`` (nearly parallel segments and crossings within
    round-off of the tips excepted, see :data:`PARALLEL_SIN`, :data:`TIP_MARGIN_EPS`) for many
    segment pairs at once.

    ``base`` (2, ..., 2, *rest): p1 and p3 along the point dimension (-3 from the batch: dim 2
    here), ``tip`` the same shape (or broadcasting): p2 and p4. Returns (..., *rest) bool.
    """
    e = tip - base  # point 0: d21 = p2 - p1, point 1: d43 = p4 - p3
    e21, e43 = e.unbind(2)
    b0, b1 = base.unbind(2)
    d13 = b0 - b1  # p1 - p3
    t0, t1 = (e43.flip(0) * e21).unbind(0)  # d43y d21x, d43x d21y
    det = t0 - t1
    scale = norm(e).prod(1)  # |d21| |d43|
    adet = det.abs()
    ok = (adet >= c.minval) & (adet >= c.parallel_sin * scale)
    det = torch.where(ok, det, c.one)
    top = c.one - TIP_MARGIN_EPS * torch.finfo(det.dtype).eps * scale / torch.where(ok, adet, c.one)
    m0, m1 = (e * d13.flip(0).unsqueeze(2)).unbind(0)  # point 1: d43x d13y, d43y d13x; point 0: with d21
    ab = (m0 - m1) / det.unsqueeze(1)  # (b, a): MuJoCo's a on d43, b on d21
    return ok & ((ab >= c.zero) & (ab <= top.unsqueeze(1))).all(1)


def wrap_circle(d: torch.Tensor, side: torch.Tensor | None, radius: torch.Tensor, c: WrapConstants,
                no_side: torch.Tensor | None = None):
    """Tangent points of the side-selected (or shortest) path around a circle at the origin (E1).

    Args:
        d: (2, 2, S, ...) the two end points (dim 1) in the circle's plane.
        side: (2, S, ...) the side site projected onto the circle, or ``None`` (shortest path).
        radius: (S, ...) broadcasting against the trailing dims.
        c: :func:`wrap_constants` of ``radius``.
        no_side: (S, ...) bool, spans that have no side site although ``side`` is given (their
            ``side`` entries are ignored), or ``None``.

    Returns ``(t, arc_length, wrapped)``: ``t`` (2, 2, S, ...) tangent points after site 0 and
    before site 1, the arc (S, ...), ``wrapped`` (S, ...) bool.
    """
    sqr = c.sqr
    sq = dot(d, d)  # (2, S, ...) squared distances of both points
    d0, d1 = d.unbind(1)
    dif = d1 - d0
    dd = dot(dif, dif)
    dd_ok = dd >= c.minval
    wrapped = (sq.amin(0) >= sqr) & dd_ok
    if c.radius_ok is not None:
        wrapped = wrapped & c.radius_ok

    # nearest point of the segment to the centre: no wrap if it misses the circle on the side-site side
    a = (-dot(dif, d0) / torch.where(dd_ok, dd, c.one)).clamp(0.0, 1.0)
    nearest = a * dif + d0
    misses = dot(nearest, nearest) > sqr
    if side is not None:
        toward_side = dot(side, nearest) >= c.zero
        misses = misses & (toward_side if no_side is None else toward_side | no_side)
    wrapped = wrapped & ~misses

    # the two candidate tangent pairs, sign +1 / -1 along dim 1: (2, 2 sign, 2 point, S, ...)
    root = torch.sqrt(torch.where(wrapped, sq - sqr, c.one))
    sqs = torch.where(wrapped, sq, c.one)
    # MuJoCo: s = (d sqr ± r perp root) / sq with perp = (d0y, -d0x) at point 0, (-d1y, d1x) at
    # point 1; here perp = (dy, -dx) at both and point 1's sign is in the radius (negation is exact)
    x, y = d.unbind(0)
    perp = torch.stack([y, -x]).unsqueeze(1)  # (2, 1, 2 point, S, ...)
    d_ = d.unsqueeze(1)
    cand = (d_ * sqr + c.signed_radius * perp * root) / sqs  # signed_radius: [[r, -r], [-r, r]]
    s0, s1 = cand.unbind(2)  # (2, 2 sign, S, ...)
    good = None
    if side is not None:
        good = dot(normalize(s0 + s1, c), side.unsqueeze(1))
    if side is None or no_side is not None:
        diff = s0 - s1
        shortest = -dot(diff, diff)
        good = shortest if good is None else torch.where(no_side, shortest, good)
    crossing = _segments_intersect(d_, cand, c)  # (2 sign, S, ...)
    good0, good1 = torch.where(crossing, c.rejected, good).unbind(0)
    first = good0 > good1
    cand0, cand1 = cand.unbind(1)
    t = torch.where(first, cand0, cand1)
    cross0, cross1 = crossing.unbind(0)
    wrapped = wrapped & ~torch.where(first, cross0, cross1)  # is_intersect of the chosen pair

    # arc length; MuJoCo's mju_acos clamps to [-1, 1]: acos(1) = 0, acos(-1) = pi (the clamped ends
    # are filled in explicitly so that acos's infinite derivative there never reaches autograd)
    # (where not wrapped the angle is unused; only its gradient must stay finite)
    u0, u1 = normalize(t, c).unbind(1)
    cos_angle = dot(u0, u1).clamp(-1.0, 1.0)
    inside = cos_angle.abs() < c.one
    angle = torch.where(inside, torch.acos(torch.where(inside, cos_angle, c.zero)),
                        torch.where(cos_angle >= c.one, c.zero, c.pi))
    t0, t1 = t.unbind(1)
    p0, p1 = (t0 * t1.flip(0)).unbind(0)  # t0x t1y, t0y t1x
    turn = p1 - p0
    turns = turn.abs() > TURN_EPS * torch.finfo(turn.dtype).eps * sqr  # not a graze (see TURN_EPS)
    flip = torch.where(first, turn < c.zero, turn > c.zero) & turns
    angle = torch.where(flip, c.two_pi - angle, angle)
    return t, radius * angle, wrapped


def _sphere_plane(rel: torch.Tensor, c: WrapConstants) -> torch.Tensor:
    """(3, 2, S, ...) site positions → (3, 2, S, ...) axes of the wrap plane through both sites and
    the sphere's centre: axis 0 towards site 0, axis 1 in the plane (along dim 1)."""
    r0, r1 = rel.unbind(1)
    axis0 = normalize(r0, c)
    normal = cross(r0, r1)
    parallel = norm(normal) < c.minval
    # (p0, p1) parallel: MuJoCo builds the plane from p0 and a vector with a 0 at p0's largest
    # entry (the first one of equal magnitudes, as argmax)
    largest = axis0.abs().argmax(0, keepdim=True)
    alt = (largest != torch.arange(3, device=rel.device).view((3,) + (1,) * (rel.ndim - 2))).to(rel.dtype)
    normal = normalize(torch.where(parallel, cross(axis0, alt), normal), c)
    axis1 = normalize(cross(normal, axis0), c)
    return torch.stack([axis0, axis1], 1)


def wrap_local(rel: torch.Tensor, radius: torch.Tensor, n_sphere: int, side: torch.Tensor | None = None,
               side_planar: torch.Tensor | None = None, no_side: torch.Tensor | None = None,
               c: WrapConstants | None = None):
    """:func:`wrap` for many spans at once, in each wrap geom's frame (E1).

    Args:
        rel: (3, 2, S, ...) the two sites of each span (dim 1) relative to its geom's centre in the
            geom's axes; spans ``[0, n_sphere)`` wrap spheres, the others cylinders (axis = local z).
        radius: (S, ...) geom radii, broadcasting against the trailing dims.
        side: (3, S, ...) side sites in the geom frames, or ``None`` (no span has one).
        side_planar: (2, S - n_sphere, ...) for the cylinder spans, their side site already projected
            onto the circle (``normalize(side[:2]) * radius``), when it is a constant computed once;
            ``None``: computed here from ``side``.
        no_side: (S, ...) bool, the spans without a side site when ``side`` is given for the others
            (their ``side`` entries are ignored); ``None``: every span has one.
        c: :func:`wrap_constants` of ``radius`` (made here if ``None``).

    Returns ``(length, points, wrapped)``: the path length on the geom surface (S, ...), the two
    tangent points (3, 2, S, ...) in the same local frames, ``wrapped`` (S, ...) bool.
    """
    if c is None:
        c = wrap_constants(radius.to(rel.dtype))
    S = rel.shape[2]
    ok = (norm(rel) >= c.minval).all(0)
    n_cyl = S - n_sphere
    ds, sds = [], []
    if n_sphere:
        rel_s = rel[:, :, :n_sphere]
        axes = _sphere_plane(rel_s, c)  # (3, 2 axis, Ss, ...)
        ds.append(dot(rel_s.unsqueeze(1), axes.unsqueeze(2)))  # (2 axis = plane comp, 2 point, Ss, ...)
        if side is not None:  # projected onto the circle (outside by parse-time check)
            sd = dot(side[:, :n_sphere].unsqueeze(1), axes)
            sds.append(normalize(sd, c) * radius[:n_sphere])
    if n_cyl:
        # the plane is the cross-section: (x, y) of the local frame (a dot with e_x, e_y is exact)
        rel_c = rel[:, :, n_sphere:] if n_sphere else rel
        ds.append(rel_c[:2])
        if side is not None:
            if side_planar is None:
                side_planar = normalize(side[:2, n_sphere:], c) * radius[n_sphere:]
            sds.append(side_planar)
    d = ds[0] if len(ds) == 1 else torch.cat(ds, 2)
    if len(sds) == 2:  # the spheres' side (2, Ss, ...) moves, the cylinders' may be a constant (2, Sc, 1)
        sds[1] = sds[1].expand(sds[1].shape[:2] + sds[0].shape[2:])
    sd = None if side is None else (sds[0] if len(sds) == 1 else torch.cat(sds, 1))
    t, arc, wrapped = wrap_circle(d, sd, radius, c, no_side)
    wrapped = wrapped & ok

    points = []
    if n_sphere:  # back to 3-D: axis0 * t_x + axis1 * t_y
        t_s = t[:, :, :n_sphere] if n_cyl else t
        points.append((axes.unsqueeze(2) * t_s.unsqueeze(0)).sum(1))
        arc_s = arc[:n_sphere] if n_cyl else arc
    if n_cyl:
        # unroll the helix: height varies linearly with planar path length
        w = wrapped[n_sphere:] if n_sphere else wrapped
        a = arc[n_sphere:] if n_sphere else arc
        t_c = t[:, :, n_sphere:] if n_sphere else t
        d_c = d[:, :, n_sphere:] if n_sphere else d
        len0, len1 = norm(d_c - t_c).unbind(0)
        to_t1 = len0 + a
        total = torch.where(w, to_t1 + len1, c.one)
        z0, z1 = rel_c[2].unbind(0)
        z = z0 + (z1 - z0) * torch.stack([len0, to_t1]) / total  # heights of both tangent points
        za, zb = z.unbind(0)
        height = zb - za
        a = torch.sqrt(torch.where(w, a * a + height * height, c.one))
        points.append(torch.cat([t_c, z.unsqueeze(0)], 0))
        arc = torch.cat([arc_s, a], 0) if n_sphere else a
    elif n_sphere:
        arc = arc_s
    return arc, points[0] if len(points) == 1 else torch.cat(points, 2), wrapped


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
    if geom_type not in ("sphere", "cylinder"):
        raise ValueError(f"geom_type must be 'sphere' or 'cylinder', got {geom_type!r}")

    def local(x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("...ji,...j->...i", geom_mat, x - geom_pos)  # R^T (x - c)

    parts = [local(x0), local(x1)] + ([local(side)] if side is not None else [])
    parts = torch.broadcast_tensors(*parts, radius.unsqueeze(-1))[:-1]
    shape = parts[0].shape[:-1]
    flat = [p.reshape(-1, 3).T for p in parts]  # (3, N): the N segments are the spans
    rel = torch.stack(flat[:2], 1)
    rad = torch.broadcast_to(radius, shape).reshape(-1)
    arc, points, wrapped = wrap_local(rel, rad, rel.shape[2] if geom_type == "sphere" else 0,
                                      flat[2] if side is not None else None)
    res0, res1 = (p.T.reshape(shape + (3,)) for p in points.unbind(1))
    point0 = torch.einsum("...ij,...j->...i", geom_mat, res0) + geom_pos
    point1 = torch.einsum("...ij,...j->...i", geom_mat, res1) + geom_pos
    return WrapResult(arc.reshape(shape), point0, point1, wrapped.reshape(shape))


# ----------------------------------------------------------------------------- component form
# The same algorithm on component tuples ``(x, y[, z])`` of (S, B) tensors, for traced code:
# Inductor fuses a step whose every tensor has the shape (S, B) into a few loops over one
# iteration space, while the stacked form's (component, sign, point, S, B) broadcasts split it into
# ~3x more loops that re-evaluate their inlined inputs (the compiled step was ~1.5x slower). Eager,
# the stacked form is ~2.4x fewer ops. The two forms run the same operations in the same order
# (bitwise the same results, tests/test_paths.py); MusclePaths picks one.
def _cdot(a: tuple, b: tuple) -> torch.Tensor:
    out = a[0] * b[0]
    for x, y in zip(a[1:], b[1:]):
        out = out + x * y
    return out


def _cnorm(a: tuple) -> torch.Tensor:
    return torch.sqrt(_cdot(a, a))


def _csub(a: tuple, b: tuple) -> tuple:
    return tuple(x - y for x, y in zip(a, b))


def _cnormalize(v: tuple) -> tuple:
    n = _cnorm(v)
    ok = n >= MJ_MINVAL
    ns = torch.where(ok, n, 1.0)
    return tuple(torch.where(ok, c / ns, 1.0 if i == 0 else 0.0) for i, c in enumerate(v))


def _csegments_intersect(p1: tuple, p2: tuple, p3: tuple, p4: tuple) -> torch.Tensor:
    d21x, d21y = p2[0] - p1[0], p2[1] - p1[1]
    d43x, d43y = p4[0] - p3[0], p4[1] - p3[1]
    d13x, d13y = p1[0] - p3[0], p1[1] - p3[1]
    det = d43y * d21x - d43x * d21y
    scale = torch.sqrt(d21x * d21x + d21y * d21y) * torch.sqrt(d43x * d43x + d43y * d43y)
    ok = (det.abs() >= MJ_MINVAL) & (det.abs() >= PARALLEL_SIN * scale)
    top = 1.0 - TIP_MARGIN_EPS * torch.finfo(det.dtype).eps * scale / torch.where(ok, det.abs(), 1.0)
    det = torch.where(ok, det, 1.0)
    a = (d43x * d13y - d43y * d13x) / det
    b = (d21x * d13y - d21y * d13x) / det
    return ok & (a >= 0) & (a <= top) & (b >= 0) & (b <= top)


def _cwrap_circle(d0: tuple, d1: tuple, side: tuple | None, radius: torch.Tensor, no_side: torch.Tensor | None):
    """:func:`wrap_circle` on 2-D component vectors: returns (t0, t1, arc_length, wrapped)."""
    sq0, sq1 = _cdot(d0, d0), _cdot(d1, d1)
    sqr = radius * radius
    dif = _csub(d1, d0)
    dd = _cdot(dif, dif)
    wrapped = (sq0 >= sqr) & (sq1 >= sqr) & (radius >= MJ_MINVAL) & (dd >= MJ_MINVAL)
    a = (-_cdot(dif, d0) / torch.where(dd >= MJ_MINVAL, dd, 1.0)).clamp(0.0, 1.0)
    nearest = (a * dif[0] + d0[0], a * dif[1] + d0[1])
    misses = _cdot(nearest, nearest) > sqr
    if side is not None:
        toward_side = _cdot(side, nearest) >= 0
        misses = misses & (toward_side if no_side is None else toward_side | no_side)
    wrapped = wrapped & ~misses
    root0 = torch.sqrt(torch.where(wrapped, sq0 - sqr, 1.0))
    root1 = torch.sqrt(torch.where(wrapped, sq1 - sqr, 1.0))
    sq0s, sq1s = torch.where(wrapped, sq0, 1.0), torch.where(wrapped, sq1, 1.0)
    perp0 = (d0[1], -d0[0])
    perp1 = (-d1[1], d1[0])
    cands = []
    for sgn in (1.0, -1.0):
        s0 = tuple((d * sqr + sgn * radius * p * root0) / sq0s for d, p in zip(d0, perp0))
        s1 = tuple((d * sqr + sgn * radius * p * root1) / sq1s for d, p in zip(d1, perp1))
        good = None
        if side is not None:
            good = _cdot(_cnormalize((s0[0] + s1[0], s0[1] + s1[1])), side)
        if side is None or no_side is not None:
            diff = _csub(s0, s1)
            shortest = -_cdot(diff, diff)
            good = shortest if good is None else torch.where(no_side, shortest, good)
        crossing = _csegments_intersect(d0, s0, d1, s1)
        cands.append((s0, s1, torch.where(crossing, -10000.0, good), crossing))
    first = cands[0][2] > cands[1][2]
    t0 = tuple(torch.where(first, u, v) for u, v in zip(cands[0][0], cands[1][0]))
    t1 = tuple(torch.where(first, u, v) for u, v in zip(cands[0][1], cands[1][1]))
    wrapped = wrapped & ~torch.where(first, cands[0][3], cands[1][3])  # is_intersect of the chosen pair
    cos_angle = _cdot(_cnormalize(t0), _cnormalize(t1)).clamp(-1.0, 1.0)
    inside = cos_angle.abs() < 1.0
    angle = torch.where(inside, torch.acos(torch.where(inside, cos_angle, 0.0)),
                        torch.where(cos_angle >= 1.0, 0.0, math.pi))
    turn = t0[1] * t1[0] - t0[0] * t1[1]
    turns = turn.abs() > TURN_EPS * torch.finfo(turn.dtype).eps * sqr  # not a graze (see TURN_EPS)
    flip = torch.where(first, turn < 0, turn > 0) & turns
    angle = torch.where(flip, 2 * math.pi - angle, angle)
    return t0, t1, radius * angle, wrapped


def wrap_local_components(rel0: tuple, rel1: tuple, radius: torch.Tensor, geom_type: Literal["sphere", "cylinder"],
                          side: tuple | None = None, side_planar: tuple | None = None,
                          no_side: torch.Tensor | None = None):
    """:func:`wrap_local` for spans of one geom type on component tuples ``(x, y, z)`` of (S, B)
    tensors. Returns ``(length, point0, point1, wrapped)``, the tangent points as component tuples."""
    ok = (_cnorm(rel0) >= MJ_MINVAL) & (_cnorm(rel1) >= MJ_MINVAL)
    sd = None
    if geom_type == "sphere":
        axis0 = _cnormalize(rel0)
        normal = _ccross(rel0, rel1)
        parallel = _cnorm(normal) < MJ_MINVAL
        ax, ay, az = (c.abs() for c in axis0)
        is_x = (ax >= ay) & (ax >= az)
        is_y = ~is_x & (ay >= az)
        is_z = ~is_x & ~is_y
        alt = tuple(torch.where(m, 0.0, 1.0).to(ax.dtype) for m in (is_x, is_y, is_z))
        alt_normal = _ccross(axis0, alt)
        normal = _cnormalize(tuple(torch.where(parallel, u, v) for u, v in zip(alt_normal, normal)))
        axis1 = _cnormalize(_ccross(normal, axis0))
        d0 = (_cdot(rel0, axis0), _cdot(rel0, axis1))
        d1 = (_cdot(rel1, axis0), _cdot(rel1, axis1))
        if side is not None:
            sd = tuple(c * radius for c in _cnormalize((_cdot(side, axis0), _cdot(side, axis1))))
    else:
        d0, d1 = rel0[:2], rel1[:2]
        if side_planar is not None:
            sd = side_planar
        elif side is not None:
            sd = tuple(c * radius for c in _cnormalize(side[:2]))
    t0, t1, arc, wrapped = _cwrap_circle(d0, d1, sd, radius, no_side)
    wrapped = wrapped & ok
    if geom_type == "cylinder":
        len0 = _cnorm(_csub(d0, t0))
        len1 = _cnorm(_csub(d1, t1))
        to_t1 = len0 + arc
        total = torch.where(wrapped, to_t1 + len1, 1.0)
        dz = rel1[2] - rel0[2]
        z0 = rel0[2] + dz * len0 / total
        z1 = rel0[2] + dz * to_t1 / total
        height = z1 - z0
        arc = torch.sqrt(torch.where(wrapped, arc * arc + height * height, 1.0))
        return arc, (t0[0], t0[1], z0), (t1[0], t1[1], z1), wrapped
    res0 = tuple(u * t0[0] + v * t0[1] for u, v in zip(axis0, axis1))
    res1 = tuple(u * t1[0] + v * t1[1] for u, v in zip(axis0, axis1))
    return arc, res0, res1, wrapped


def _ccross(a: tuple, b: tuple) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
