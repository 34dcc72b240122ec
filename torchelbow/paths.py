"""Muscle-path geometry: tendon length L_mt(q) and moment arm J(q) = dL_mt/dq (E1).

Every tendon is a chain of *spans* (site→site, or site→wrap geom→site). All spans of all
tendons are evaluated together, grouped by kind (straight / sphere / cylinder), and summed
into tendons with ``index_add``: no Python work per muscle or per step. Spans whose end points
and geom sit on one rigid group (all static, or all moving with the forearm) have a constant
length that is computed once.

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

from torchelbow.kinematics import ElbowKinematics
from torchelbow.model import ElbowModel, ModelError
from torchelbow.wrapping import wrap

__all__ = ["MusclePaths", "check_paths_against_mujoco"]

_KINDS = ("none", "sphere", "cylinder")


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
        bodies = sorted({int(model.site_body[sp.site0]) for _, sp in varying}
                        | {int(model.site_body[sp.site1]) for _, sp in varying}
                        | {int(model.geom_body[sp.wrap_geom]) for _, sp in varying if sp.wrap_geom >= 0}
                        | {int(model.site_body[sp.side_site]) for _, sp in varying if sp.side_site >= 0}
                        | {model.joint.body_id})
        row = {b: i for i, b in enumerate(bodies)}
        self.kinematics = ElbowKinematics(model, bodies, dtype=dtype, device=device)
        self.n_tendons = len(model.tendons)

        def t64(x) -> torch.Tensor:
            return torch.as_tensor(x, dtype=torch.float64)

        # constant spans: evaluate once with MuJoCo itself at the reference configuration
        self.register_buffer("const_length", self._constant_lengths(model, const).to(dtype=dtype, device=device))

        # hinge axis and anchor (in the hinge body's frame) for point velocities ∂p/∂q = a × (p - o)
        self.joint_row = row[model.joint.body_id]
        self.register_buffer("axis_local", t64(model.joint.axis_local / (model.joint.axis_local ** 2).sum() ** 0.5).to(dtype=dtype, device=device))
        self.register_buffer("anchor_local", t64(model.joint.anchor_local).to(dtype=dtype, device=device))

        self.kinds: dict[str, dict] = {}
        for kind in _KINDS:
            group_spans = [(t, sp) for t, sp in varying if sp.wrap_type == kind]
            if not group_spans:
                continue
            name = kind
            site0 = [sp.site0 for _, sp in group_spans]
            site1 = [sp.site1 for _, sp in group_spans]
            self.register_buffer(f"{name}_tendon", torch.tensor([t for t, _ in group_spans], device=device), persistent=False)
            self.register_buffer(f"{name}_row0", torch.tensor([row[int(model.site_body[s])] for s in site0], device=device), persistent=False)
            self.register_buffer(f"{name}_row1", torch.tensor([row[int(model.site_body[s])] for s in site1], device=device), persistent=False)
            self.register_buffer(f"{name}_pos0", t64(model.site_pos[site0]).to(dtype=dtype, device=device))
            self.register_buffer(f"{name}_pos1", t64(model.site_pos[site1]).to(dtype=dtype, device=device))
            self.register_buffer(f"{name}_moving0", torch.tensor([bool(moving[model.site_body[s]]) for s in site0], device=device), persistent=False)
            self.register_buffer(f"{name}_moving1", torch.tensor([bool(moving[model.site_body[s]]) for s in site1], device=device), persistent=False)
            if kind != "none":
                geoms = [sp.wrap_geom for _, sp in group_spans]
                sides = [sp.side_site for _, sp in group_spans]
                if any(s >= 0 for s in sides) and not all(s >= 0 for s in sides):
                    # keep one code path per kind: split by presence of a side site
                    raise NotImplementedError("mixing wrap spans with and without side sites of one geom type")
                self.register_buffer(f"{name}_grow", torch.tensor([row[int(model.geom_body[g])] for g in geoms], device=device), persistent=False)
                self.register_buffer(f"{name}_gpos", t64(model.geom_pos[geoms]).to(dtype=dtype, device=device))
                self.register_buffer(f"{name}_gmat", _quat_to_mat(t64(model.geom_quat[geoms])).to(dtype=dtype, device=device))
                self.register_buffer(f"{name}_radius", t64(model.geom_size[geoms, 0]).to(dtype=dtype, device=device))
                self.register_buffer(f"{name}_gmoving", torch.tensor([bool(moving[model.geom_body[g]]) for g in geoms], device=device), persistent=False)
                has_side = sides[0] >= 0
                if has_side:
                    self.register_buffer(f"{name}_srow", torch.tensor([row[int(model.site_body[s])] for s in sides], device=device), persistent=False)
                    self.register_buffer(f"{name}_spos", t64(model.site_pos[sides]).to(dtype=dtype, device=device))
                self.kinds[kind] = {"side": has_side}
            else:
                self.kinds[kind] = {}

    @staticmethod
    def _constant_lengths(model: ElbowModel, const) -> torch.Tensor:
        import mujoco

        from torchelbow.wrapping import wrap as _wrap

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
        rot, pos = self.kinematics(q)  # (B, nb, 3, 3), (B, nb, 3)
        axis = rot[:, self.joint_row] @ self.axis_local  # (B, 3) world hinge axis
        anchor = rot[:, self.joint_row] @ self.anchor_local + pos[:, self.joint_row]

        def place(rows: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
            return torch.einsum("bsij,sj->bsi", rot[:, rows], local) + pos[:, rows]

        def velocity(p: torch.Tensor, moving: torch.Tensor) -> torch.Tensor:
            v = torch.linalg.cross(axis.unsqueeze(1).expand_as(p), p - anchor.unsqueeze(1))
            return v * moving.unsqueeze(-1).to(p.dtype)

        def piece(pa, va, pb, vb):
            delta = pb - pa
            dist = delta.norm(dim=-1)
            unit = delta / torch.where(dist > 1e-15, dist, torch.ones_like(dist)).unsqueeze(-1)
            return dist, (unit * (vb - va)).sum(-1)

        batch = q.shape[0]
        length = self.const_length.expand(batch, -1).clone()
        moment = torch.zeros_like(length)
        for kind, info in self.kinds.items():
            tendon = getattr(self, f"{kind}_tendon")
            x0 = place(getattr(self, f"{kind}_row0"), getattr(self, f"{kind}_pos0"))
            x1 = place(getattr(self, f"{kind}_row1"), getattr(self, f"{kind}_pos1"))
            v0 = velocity(x0, getattr(self, f"{kind}_moving0"))
            v1 = velocity(x1, getattr(self, f"{kind}_moving1"))
            straight_len, straight_mom = piece(x0, v0, x1, v1)
            if kind == "none":
                span_len, span_mom = straight_len, straight_mom
            else:
                grow = getattr(self, f"{kind}_grow")
                gmat = rot[:, grow] @ getattr(self, f"{kind}_gmat")
                gpos = place(grow, getattr(self, f"{kind}_gpos"))
                side = place(getattr(self, f"{kind}_srow"), getattr(self, f"{kind}_spos")) if info["side"] else None
                radius = getattr(self, f"{kind}_radius").expand(batch, -1)
                res = wrap(x0, x1, gpos, gmat, radius, kind, side)
                gmoving = getattr(self, f"{kind}_gmoving")
                w0v, w1v = velocity(res.point0, gmoving), velocity(res.point1, gmoving)
                in_len, in_mom = piece(x0, v0, res.point0, w0v)
                out_len, out_mom = piece(res.point1, w1v, x1, v1)
                span_len = torch.where(res.wrapped, in_len + res.length + out_len, straight_len)
                span_mom = torch.where(res.wrapped, in_mom + out_mom, straight_mom)
            length = length.index_add(1, tendon, span_len)
            moment = moment.index_add(1, tendon, span_mom)
        return length, moment


def check_paths_against_mujoco(model: ElbowModel, n_grid: int = 1441, tol_length: float = 1e-8,
                               tol_moment: float = 1e-8) -> tuple[float, float]:
    """Compare :class:`MusclePaths` (float64) with MuJoCo's ``ten_length`` / ``ten_J`` on a grid over
    the joint range and raise :class:`~torchelbow.model.ModelError` where they differ.

    :mod:`torchelbow.wrapping` follows MuJoCo's published ``mju_wrap``; MuJoCo 4.0.1 picks a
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
