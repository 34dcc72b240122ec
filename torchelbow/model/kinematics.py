"""Forward kinematics of the elbow chain with pytorch-kinematics.

The chain is rebuilt from the *compiled* model as a kinematics-only MJCF (bodies, the hinge),
so includes, meshes and defaults of the source file never reach pytorch-kinematics, and the
poses are exactly MuJoCo's (body ``pos``/``quat`` after compilation).
"""

from __future__ import annotations

from collections.abc import Sequence
from unittest import mock

import mujoco
import numpy as np
import pytorch_kinematics as pk
import torch
from pytorch_kinematics import mjcf as pk_mjcf

from torchelbow.model.mjcf import ElbowModel

__all__ = ["build_chain", "pk_joint_type_workaround_needed", "ElbowKinematics"]


def pk_joint_type_workaround_needed() -> bool:
    """True while pytorch-kinematics' MJCF joint-type map misses MuJoCo 4's integer joint types.

    pytorch-kinematics 0.10.0 keys ``JOINT_TYPE_MAP`` by ``mujoco.mjtJoint`` members and looks it
    up with ``m.joint(i).type[0]`` (an ``np.int32``); with mujoco 4.x those no longer compare equal,
    so ``build_chain_from_mjcf`` raises ``KeyError: np.int32(3)``.
    """
    return np.int32(int(mujoco.mjtJoint.mjJNT_HINGE)) not in pk_mjcf.JOINT_TYPE_MAP


def _with_ancestors(model: ElbowModel, body_ids: Sequence[int]) -> list[int]:
    keep = {0}
    for b in body_ids:
        while b not in keep:
            keep.add(int(b))
            b = int(model.body_parent[b])
    return sorted(keep)


def _kinematic_mjcf(model: ElbowModel, body_ids: Sequence[int]) -> str:
    """A minimal MJCF with the compiled body tree (only ``body_ids`` and their ancestors) and the
    hinge; masses are placeholders, since only poses are used."""
    children: dict[int, list[int]] = {}
    for b in _with_ancestors(model, body_ids)[1:]:
        children.setdefault(int(model.body_parent[b]), []).append(b)
    j = model.joint

    def fmt(v: np.ndarray) -> str:
        return " ".join(repr(float(x)) for x in v)

    def body_xml(b: int, indent: str) -> str:
        lines = [f'{indent}<body name="{model.body_names[b]}" pos="{fmt(model.body_pos[b])}" quat="{fmt(model.body_quat[b])}">',
                 f'{indent}  <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>']
        if b == j.body_id:
            lines.append(f'{indent}  <joint name="{j.name}" type="hinge" pos="{fmt(j.anchor_local)}" '
                         f'axis="{fmt(j.axis_local)}" range="{j.range_rad[0]!r} {j.range_rad[1]!r}" limited="true"/>')
        lines += [body_xml(c, indent + "  ") for c in children.get(b, [])]
        lines.append(f"{indent}</body>")
        return "\n".join(lines)

    inner = "\n".join(body_xml(c, "    ") for c in children.get(0, []))
    return f'<mujoco model="kinematics">\n  <compiler angle="radian"/>\n  <worldbody>\n{inner}\n  </worldbody>\n</mujoco>\n'


def build_chain(model: ElbowModel, body_ids: Sequence[int] | None = None) -> pk.Chain:
    """pytorch-kinematics chain of the model's bodies (world body as root), in float64.

    The one place where pytorch-kinematics 0.10.0's joint-type map is worked around: the map is
    replaced by an integer-keyed copy *only for the duration of the call* (``mock.patch.dict``
    restores it), see :func:`pk_joint_type_workaround_needed` and ``tests/test_kinematics.py``.
    ``body_ids``: the bodies whose poses are needed (default: all); ancestors are added.
    """
    if body_ids is None:
        body_ids = range(len(model.body_names))
    kept = _with_ancestors(model, body_ids)
    # clear=True: an int key equal to an existing enum key would otherwise keep the enum key object.
    int_keys = {int(k): v for k, v in pk_mjcf.JOINT_TYPE_MAP.items()}
    with mock.patch.dict(pk_mjcf.JOINT_TYPE_MAP, int_keys, clear=True):
        chain = pk.build_chain_from_mjcf(_kinematic_mjcf(model, kept))
    # build_chain_from_mjcf stores every offset in float32; put back the compiled float64 numbers
    # so that site positions agree with MuJoCo to round-off, then rebuild the flat chain.
    f64 = torch.float64
    for b in kept:
        frame = chain.find_frame(model.body_names[b])
        frame.link.offset = pk.Transform3d(rot=torch.tensor(model.body_quat[b], dtype=f64),
                                           pos=torch.tensor(model.body_pos[b], dtype=f64), dtype=f64)
        if b == model.joint.body_id:
            frame.joint.offset = pk.Transform3d(pos=torch.tensor(model.joint.anchor_local, dtype=f64), dtype=f64)
            axis = torch.tensor(model.joint.axis_local, dtype=f64)
            frame.joint.axis = axis / axis.norm()
        elif frame.joint.offset is not None:
            frame.joint.offset = frame.joint.offset.to(dtype=f64)
            frame.joint.axis = frame.joint.axis.to(dtype=f64)
        else:
            frame.joint.axis = frame.joint.axis.to(dtype=f64)
    return pk.Chain(chain.find_frame(model.body_names[0]), dtype=f64)


class ElbowKinematics(torch.nn.Module):
    """World poses of chosen bodies as a function of the hinge angle.

    ``forward(q)`` with ``q`` of shape ``(batch,)`` returns rotations ``(batch, len(body_ids), 3, 3)``
    and positions ``(batch, len(body_ids), 3)``, in the order of ``body_ids`` (default: all bodies).
    """

    def __init__(self, model: ElbowModel, body_ids: Sequence[int] | None = None,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None):
        super().__init__()
        self.body_ids = list(range(len(model.body_names)) if body_ids is None else body_ids)
        self.chain = build_chain(model, self.body_ids).to(dtype=dtype, device=device)
        self.register_buffer("_frame_index", torch.tensor(
            [self.chain.frame_to_idx[model.body_names[b]] for b in self.body_ids], device=device), persistent=False)

    def _apply(self, fn, recurse=True):  # keep the pk chain on the module's dtype/device
        out = super()._apply(fn, recurse)
        probe = fn(torch.zeros((), dtype=self.chain.dtype, device=self.chain.device))
        self.chain = self.chain.to(dtype=probe.dtype, device=probe.device)
        return out

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        world_T = self.chain.forward_kinematics_tensor(q.unsqueeze(-1))  # (frames, batch, 4, 4)
        mat = world_T[self._frame_index].transpose(0, 1)  # (batch, nbody, 4, 4)
        return mat[..., :3, :3], mat[..., :3, 3]
