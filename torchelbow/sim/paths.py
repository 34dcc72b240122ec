"""Muscle-path geometry: tendon length L_mt(q) and moment arm J(q) = dL_mt/dq (docs/physics.md E1).

Every tendon is a chain of *spans* (site→site, or site→wrap geom→site). All spans of all
tendons are evaluated together and gathered into tendons: no Python work per muscle or per
step. Spans whose end points and geom sit on one rigid group (all static, or all moving with
the forearm) have a constant length that is computed once.

Representation (see :mod:`torchelbow.sim.wrapping`): vectors are tensors with their 3
components first and the batch last, ``(3, ..., B)``. Every moving point (the straight spans'
vectors, the wrap spans' two sites in their geom frames) is a row of one coefficient table, so
one formula evaluates all of them; all wrap spans (spheres and cylinders) go through one
:func:`~torchelbow.sim.wrapping.wrap_local` call; all straight pieces (straight spans, and each
wrap span's direct segment and two tangent segments) are measured by one norm and one dot. The
eager step is overhead-bound (~2 µs per op at (S ≤ 6 spans, B) sizes), so this costs ~2.4× fewer
ops than evaluating by kind and component (``python -m validate.eager_ops``). Under
``torch.compile`` the spans are evaluated by kind on component tuples of (S, B) tensors instead
(:meth:`MusclePaths._spans_components`), the form Inductor fuses best; both forms give bitwise the
same results.

The moment arm is MuJoCo's tendon Jacobian: for each straight piece between points on
different rigid groups, the unit direction dotted with the relative velocity of its ends per
unit ``qdot`` (tangent points move with their geom). It equals the derivative of the length
(envelope property of the taut path); ``tests/test_paths.py`` checks both against MuJoCo.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import torch

from torchelbow.model.mjcf import ElbowModel, ModelError
from torchelbow.sim.wrapping import (WRAP_SCALAR_VALUES, MJ_MINVAL, WrapConstants, _cdot, _cnorm, _csub, dot, norm,
                                     wrap_constants, wrap_local, wrap_local_components)

__all__ = ["MusclePaths", "check_paths_against_mujoco"]

#: terms of the points' basis sum (3 used, zero-padded past Inductor's small-reduction unroll limit, 8)
POINT_TERMS = 9

def _quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz unit quaternion → (..., 3, 3) rotation matrix (MuJoCo's mju_quat2Mat)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], -2)


class MusclePaths(torch.nn.Module):
    """Tendon lengths and moment arms of the muscle tendons, batched over joint angles.

    ``forward(q)``: ``q`` (batch,) rad → ``(length, moment)``, each (batch, n_tendons), in m and
    m/rad, tendons in muscle order (``model.tendons``).

    Closed-form kinematics: the chain has one hinge, so every point of one rigid group (static, or
    moving with the hinge body) seen from the other group's frame is ``a + b cos θ + c sin θ``,
    ``θ = q - qpos0`` (Rodrigues' formula about the hinge axis), with constant vectors ``a, b, c``
    computed once in float64 from MuJoCo's own poses at ``qpos0``. Straight spans are evaluated in
    the world frame, wrap spans in their geom's frame (where a tangent point is fixed); the moment
    of each straight piece is its unit vector dotted with the relative point velocity
    ``d/dq (a + b cos θ + c sin θ) = c cos θ - b sin θ`` (frame-independent: MuJoCo's tendon
    Jacobian with tangent points moving with their geom).
    """

    def __init__(self, model: ElbowModel, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None):
        super().__init__()
        spans = [(t, sp) for t, tendon in enumerate(model.tendons) for sp in tendon.spans]
        moving = model.moving_body

        def group(span) -> set[bool]:
            objs = {bool(moving[model.site_body[span.site0]]), bool(moving[model.site_body[span.site1]])}
            if span.wrap_geom >= 0:
                objs.add(bool(moving[model.geom_body[span.wrap_geom]]))
            return objs

        const = [(t, sp) for t, sp in spans if len(group(sp)) == 1]
        varying = [(t, sp) for t, sp in spans if len(group(sp)) > 1]
        self.n_tendons = len(model.tendons)

        # constant spans: evaluate once with MuJoCo itself at the reference configuration
        self.register_buffer("const_length", self._constant_lengths(model, const).to(dtype=dtype, device=device))

        # MuJoCo's poses at qpos0 (hinge angle 0 of its axis-angle rotation), world hinge axis and anchor
        m = model.mj_model
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0
        mujoco.mj_kinematics(m, d)
        self.qpos0 = float(m.qpos0[0])
        k = np.array(d.xaxis[0], dtype=np.float64)
        k = k / np.sqrt(k @ k)
        o = np.array(d.xanchor[0], dtype=np.float64)

        def world_coeffs(p0: np.ndarray, is_moving: bool) -> np.ndarray:
            """(3, 3) rows a, b, c of a world point p(θ) = a + b cos θ + c sin θ."""
            if not is_moving:
                return np.stack([p0, np.zeros(3), np.zeros(3)])
            r = p0 - o
            axial = k * (k @ r)
            return np.stack([o + axial, r - axial, np.cross(k, r)])

        def local_coeffs(p0: np.ndarray, p_moving: bool, geom: int) -> np.ndarray:
            """(3, 3) rows a, b, c of a point in the frame of wrap geom ``geom`` (centre, local axes)."""
            g0 = np.array(d.geom_xpos[geom], dtype=np.float64)
            G0 = np.array(d.geom_xmat[geom], dtype=np.float64).reshape(3, 3)
            g_moving = bool(moving[model.geom_body[geom]])
            if p_moving == g_moving:
                return np.stack([G0.T @ (p0 - g0), np.zeros(3), np.zeros(3)])
            if not g_moving:  # moving point, static geom
                a, b, c = world_coeffs(p0, True)
                return np.stack([G0.T @ (a - g0), G0.T @ b, G0.T @ c])
            # static point, moving geom: R(θ)^T (p0 - o) = axial + radial cos θ - (k × r) sin θ
            r = p0 - o
            axial = k * (k @ r)
            return np.stack([G0.T @ (axial - (g0 - o)), G0.T @ (r - axial), -(G0.T @ np.cross(k, r))])

        def site(s: int) -> tuple[np.ndarray, bool]:
            return np.array(d.site_xpos[s], dtype=np.float64), bool(moving[model.site_body[s]])

        def buf(name: str, x) -> None:
            self.register_buffer(name, torch.as_tensor(np.asarray(x, dtype=np.float64)).to(dtype=dtype, device=device))

        # Every moving point is a row of one coefficient table (E1, Rodrigues): the straight spans'
        # vectors site1 - site0 in the world frame, then the wrap spans' sites 0, then their sites 1,
        # each in its geom's frame; wrap spans in kind order (spheres, then cylinders), so that a
        # step evaluates all points by one formula and all wrap spans by one wrap_local call.
        straight = [(t, sp) for t, sp in varying if sp.wrap_type == "none"]
        wraps = [(t, sp) for kind in ("sphere", "cylinder") for t, sp in varying if sp.wrap_type == kind]
        self.n_straight, self.n_wrap = len(straight), len(wraps)
        self.n_sphere = sum(sp.wrap_type == "sphere" for _, sp in wraps)
        rows = [world_coeffs(*site(sp.site1)) - world_coeffs(*site(sp.site0)) for _, sp in straight]
        rows += [local_coeffs(*site(sp.site0), sp.wrap_geom) for _, sp in wraps]
        rows += [local_coeffs(*site(sp.site1), sp.wrap_geom) for _, sp in wraps]
        coef = np.stack(rows, -1)[..., None] if rows else np.zeros((3, 3, 0, 1))  # (a/b/c, 3, P, 1)
        for name, x in zip(("point_a", "point_b", "point_c"), coef):
            buf(name, x)
        # the same as one reduction over the basis (1, cos θ, sin θ, 0, ...): position a + b cos + c sin
        # and rate 0 + c cos + (-b) sin (the zeros pad it to POINT_TERMS > 8, see forward_t)
        a, b, c = coef
        terms = np.zeros((POINT_TERMS, 2) + a.shape)
        terms[:3, 0] = a, b, c
        terms[1:3, 1] = c, -b
        buf("point_terms", terms)  # (POINT_TERMS, 2 position/rate, 3, P, 1)
        buf("min_piece_length", 1e-15)  # a straight piece shorter than this has no direction
        buf("one", 1.0)
        geoms = [sp.wrap_geom for _, sp in wraps]
        sides = [sp.side_site for _, sp in wraps]
        radius = np.array(m.geom_size[geoms, 0], dtype=np.float64).reshape(-1, 1)
        buf("wrap_radius", radius)
        # the wrap's constants (WrapConstants), made once: its scalars and signed radii (exact in any dtype)
        consts = wrap_constants(torch.as_tensor(radius))
        buf("wrap_scalars", list(WRAP_SCALAR_VALUES))
        buf("wrap_signed_radius", consts.signed_radius)
        if bool(consts.radius_ok.all()):
            self.wrap_radius_ok = None
        else:
            self.register_buffer("wrap_radius_ok", consts.radius_ok.to(device), persistent=False)
        self.wrap_has_side = any(s >= 0 for s in sides)
        if self.wrap_has_side:
            # the side site is on its geom's body (checked when parsing): constant in the geom frame
            # (zeros for spans without one, masked by wrap_no_side)
            side_local = np.stack([local_coeffs(*site(s), g)[0] if s >= 0 else np.zeros(3)
                                   for s, g in zip(sides, geoms)], -1)[..., None]  # (3, Sw, 1)
            buf("wrap_side", side_local)
            # cylinders: projected onto the circle once (MuJoCo does it every step)
            planar = side_local[:2, self.n_sphere:, 0].T
            norm = np.sqrt((planar ** 2).sum(-1, keepdims=True))
            ok = norm >= MJ_MINVAL
            e0 = np.broadcast_to(np.array([1.0, 0.0]), planar.shape)
            planar = np.where(ok, planar / np.where(ok, norm, 1.0), e0) * radius[self.n_sphere:]
            buf("wrap_side_planar", planar.T[..., None])  # (2, Sc, 1)
            if not all(s >= 0 for s in sides):
                self.register_buffer("wrap_no_side", torch.tensor([[s < 0] for s in sides], device=device),
                                     persistent=False)
            else:
                self.wrap_no_side = None
        # tendon t = const_length[t] + sum_j spans[slots[t, j]] (spans: straight, then wrap); slot
        # n_spans is a zero row, needed only if a tendon has no varying span
        span_tendon = [t for t, _ in straight] + [t for t, _ in wraps]
        n_spans = len(span_tendon)
        per_tendon = [[i for i, t in enumerate(span_tendon) if t == tt] for tt in range(self.n_tendons)]
        width = max(1, max(len(x) for x in per_tendon))
        slots = [x + [n_spans] * (width - len(x)) for x in per_tendon]
        self.register_buffer("slots", torch.tensor(slots, dtype=torch.long, device=device), persistent=False)
        self.n_spans = n_spans
        # one span per tendon (the MyoSuite elbow): a single gather, or nothing if already in order
        self.one_span_each = width == 1 and all(len(x) == 1 for x in per_tendon)
        self.spans_in_tendon_order = self.one_span_each and [x[0] for x in per_tendon] == list(range(n_spans))
        self.register_buffer("span_index", torch.tensor([x[0] if x else n_spans for x in per_tendon],
                                                        dtype=torch.long, device=device), persistent=False)

    @staticmethod
    def _constant_lengths(model: ElbowModel, const) -> torch.Tensor:
        import mujoco

        from torchelbow.sim.wrapping import wrap as _wrap

        m = model.mj_model
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        out = torch.zeros(len(model.tendons), dtype=torch.float64)
        for t, sp in const:
            x0 = torch.as_tensor(d.site_xpos[sp.site0])
            x1 = torch.as_tensor(d.site_xpos[sp.site1])
            if sp.wrap_geom < 0:
                out[t] += (x1 - x0).norm()
                continue
            side = torch.as_tensor(d.site_xpos[sp.side_site]) if sp.side_site >= 0 else None
            res = _wrap(x0, x1, torch.as_tensor(d.geom_xpos[sp.wrap_geom]),
                        torch.as_tensor(d.geom_xmat[sp.wrap_geom]).reshape(3, 3),
                        torch.as_tensor(m.geom_size[sp.wrap_geom, 0]), sp.wrap_type, side)
            if bool(res.wrapped):
                out[t] += (res.point0 - x0).norm() + res.length + (x1 - res.point1).norm()
            else:
                out[t] += (x1 - x0).norm()
        return out

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        length, moment = self.forward_t(q)
        return length.T, moment.T

    def forward_t(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Batch-last :meth:`forward`: ``q`` (B,) → ``(length, moment)``, each (n_tendons, B).

        Vectors are (3, ..., B) tensors, components first and the batch innermost (see
        :mod:`torchelbow.sim.wrapping`), so that the eager step is a few ops over all spans and a
        compiled step fuses and vectorises the whole geometry along the batch.
        """
        Sn, Sw = self.n_straight, self.n_wrap
        theta = q - self.qpos0
        cos, sin = torch.cos(theta), torch.sin(theta)  # (B,)
        if torch.compiler.is_compiling():
            # every point p(θ) = a + b cos θ + c sin θ and dp/dq = c cos θ - b sin θ at once, (3, P, B),
            # as one sum over the basis (1, cos, sin, 0, ...) in this order (bitwise the two-term
            # forms): a sum of more than 8 terms is not unrolled by Inductor, so a compiled step stores
            # the points once instead of re-evaluating cos/sin in every loop that reads them; then
            # the spans on components, one (S, B) iteration space (see wrapping.py)
            zero = torch.zeros_like(cos)
            basis = torch.stack([torch.ones_like(cos), cos, sin] + [zero] * (POINT_TERMS - 3))
            pos, rate = (self.point_terms * basis.view(POINT_TERMS, 1, 1, 1, -1)).sum(0).unbind(0)
            length, moment = self._spans_components(pos, rate)
            return self._tendons(length, moment, cos)
        # eager: the same points by the two-term formulas (fewer, smaller ops)
        pos = self.point_a + self.point_b * cos + self.point_c * sin
        rate = self.point_c * cos - self.point_b * sin
        # straight pieces (E1): the straight spans, then for each wrap span the direct segment
        # site0→site1 and its two tangent segments (tangent points are fixed in the geom frame, so
        # the relative velocity of a tangent segment's ends is minus that of its site)
        delta, ddelta = [pos[:, :Sn]] if Sn else [], [rate[:, :Sn]] if Sn else []
        if Sw:
            rel = pos[:, Sn:].unflatten(1, (2, Sw))  # (3, 2 sites, Sw, B)
            drel = rate[:, Sn:]
            scalars = self.wrap_scalars
            # radius² squared here, in the module's dtype (as MuJoCo, also after .to(float32))
            consts = WrapConstants(*scalars.unbind(0)[:7], scalars[7:], self.wrap_radius * self.wrap_radius,
                                   self.wrap_signed_radius, self.wrap_radius_ok)
            arc, points, wrapped = wrap_local(
                rel, self.wrap_radius, self.n_sphere,
                self.wrap_side if self.wrap_has_side else None,
                self.wrap_side_planar if self.wrap_has_side else None,
                self.wrap_no_side if self.wrap_has_side else None, consts)
            r0, r1 = rel.unbind(1)
            dr0, dr1 = drel.unflatten(1, (2, Sw)).unbind(1)
            delta += [r1 - r0, (points - rel).flatten(1, 2)]
            ddelta += [dr1 - dr0, -drel]
        delta = delta[0] if len(delta) == 1 else torch.cat(delta, 1)
        ddelta = ddelta[0] if len(ddelta) == 1 else torch.cat(ddelta, 1)
        length = norm(delta)  # (n pieces, B)
        moment = dot(delta, ddelta) / torch.where(length > self.min_piece_length, length, self.one)
        if Sw:
            # pieces: [straight spans (Sn), direct (Sw), tangent in (Sw), tangent out (Sw)]
            l_direct, l_in, l_out = length[Sn:].unflatten(0, (3, Sw)).unbind(0)
            m_direct, m_in, m_out = moment[Sn:].unflatten(0, (3, Sw)).unbind(0)
            wrap_length = torch.where(wrapped, l_in + arc + l_out, l_direct)
            wrap_moment = torch.where(wrapped, m_in + m_out, m_direct)
            if Sn:
                length = torch.cat([length[:Sn], wrap_length])
                moment = torch.cat([moment[:Sn], wrap_moment])
            else:
                length, moment = wrap_length, wrap_moment
        return self._tendons(length, moment, cos)

    def _tendons(self, length: torch.Tensor, moment: torch.Tensor, like: torch.Tensor):
        """Span lengths and moments (n_spans, B) → tendons (n_tendons, B) (``like``: a (B,) tensor)."""
        const = self.const_length.unsqueeze(-1)
        if self.spans_in_tendon_order:
            return const + length, moment
        if self.one_span_each:
            return const + length[self.span_index], moment[self.span_index]
        zero = torch.zeros_like(like).unsqueeze(0)
        span_len = torch.cat([length, zero], 0)  # (n_spans + 1, B)
        span_mom = torch.cat([moment, zero], 0)
        if self.slots.shape[1] == 1:
            return const + span_len[self.slots[:, 0]], span_mom[self.slots[:, 0]]
        return const + span_len[self.slots].sum(1), span_mom[self.slots].sum(1)

    def _spans_components(self, pos: torch.Tensor, rate: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The spans' lengths and moments (n_spans, B) from the points (3, P, B), on component
        tuples of (S, B) tensors, spheres and cylinders separately (the form traced code fuses
        best; the same operations as :meth:`forward_t`'s stacked form, bitwise the same)."""
        Sn, Sw, Ss = self.n_straight, self.n_wrap, self.n_sphere

        def piece(delta: tuple, ddelta: tuple) -> tuple[torch.Tensor, torch.Tensor]:
            dist = _cnorm(delta)
            return dist, _cdot(delta, ddelta) / torch.where(dist > 1e-15, dist, 1.0)

        px, rx = pos.unbind(0), rate.unbind(0)
        lengths, moments = [], []
        if Sn:
            span_len, span_mom = piece(tuple(c[:Sn] for c in px), tuple(c[:Sn] for c in rx))
            lengths.append(span_len)
            moments.append(span_mom)
        for kind, lo, hi in (("sphere", 0, Ss), ("cylinder", Ss, Sw)):
            if hi == lo:
                continue
            rel0 = tuple(c[Sn + lo:Sn + hi] for c in px)
            rel1 = tuple(c[Sn + Sw + lo:Sn + Sw + hi] for c in px)
            drel0 = tuple(c[Sn + lo:Sn + hi] for c in rx)
            drel1 = tuple(c[Sn + Sw + lo:Sn + Sw + hi] for c in rx)
            side = planar = no_side = None
            if self.wrap_has_side:
                side = tuple(c[lo:hi] for c in self.wrap_side.unbind(0))
                if kind == "cylinder":
                    planar = self.wrap_side_planar.unbind(0)
                if self.wrap_no_side is not None:
                    no_side = self.wrap_no_side[lo:hi]
            arc, t0, t1, wrapped = wrap_local_components(rel0, rel1, self.wrap_radius[lo:hi], kind, side, planar,
                                                         no_side)
            direct_len, direct_mom = piece(_csub(rel1, rel0), _csub(drel1, drel0))
            in_len, in_mom = piece(_csub(t0, rel0), tuple(-v for v in drel0))  # tangent points fixed in the geom frame
            out_len, out_mom = piece(_csub(rel1, t1), drel1)
            lengths.append(torch.where(wrapped, in_len + arc + out_len, direct_len))
            moments.append(torch.where(wrapped, in_mom + out_mom, direct_mom))
        return torch.cat(lengths), torch.cat(moments)


def check_paths_against_mujoco(model: ElbowModel, n_grid: int = 1441, tol_length: float = 1e-8,
                               tol_moment: float = 1e-8) -> tuple[float, float]:
    """Compare :class:`MusclePaths` (float64) with MuJoCo's ``ten_length`` / ``ten_J`` on a grid over
    the joint range and raise :class:`~torchelbow.model.mjcf.ModelError` where they differ.

    :mod:`torchelbow.sim.wrapping` follows MuJoCo's published ``mju_wrap``; MuJoCo 4.0.1 picks a
    different tangent solution (or no wrap) for some placements of a side site relative to the two
    path sites (found with random single-wrap test models; the MyoSuite elbow is not affected).
    Such a model cannot be reproduced, so it is refused at load time instead of being simulated
    wrongly. The tolerances are far above the round-off of a correct path (<= 3.4e-10 m next to a
    wrap switch, where MuJoCo's ``acos`` of a cosine near 1 loses precision; ~1e-15 elsewhere).

    Returns the maximum length and moment differences (m, m/rad).
    """
    lo, hi = model.joint.range_rad if model.joint.limited else (-math.pi, math.pi)
    q = np.linspace(lo, hi, n_grid)
    with torch.no_grad():
        length, moment = MusclePaths(model, dtype=torch.float64)(torch.as_tensor(q, dtype=torch.float64))
    m = model.mj_model
    d = mujoco.MjData(m)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, t.name) for t in model.tendons]
    L_mj = np.empty((n_grid, len(ids)))
    J_mj = np.empty((n_grid, len(ids)))
    for i, qi in enumerate(q):
        d.qpos[0] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_tendon(m, d)
        L_mj[i] = d.ten_length[ids]
        J_mj[i] = d.ten_J.reshape(m.ntendon, m.nv)[ids, 0]
    err_L = np.abs(length.numpy() - L_mj)
    err_J = np.abs(moment.numpy() - J_mj)
    bad = (err_L > tol_length) | (err_J > tol_moment)
    if bad.any():
        i, t = (int(x) for x in np.argwhere(bad)[0])
        n_bad = int(bad.any(axis=1).sum())
        raise ModelError(
            f"tendon {model.tendons[t].name!r}: torchelbow's muscle path differs from MuJoCo "
            f"{mujoco.__version__} at q = {q[i]:.6g} rad (length {float(length[i, t]):.9g} vs {L_mj[i, t]:.9g} m, "
            f"moment {float(moment[i, t]):.6g} vs {J_mj[i, t]:.6g} m/rad; {n_bad} of {n_grid} checked angles "
            "differ): its wrapping (geom and side site placement) is not one torchelbow reproduces"
        )
    return float(err_L.max(initial=0.0)), float(err_J.max(initial=0.0))
