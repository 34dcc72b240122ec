"""Forward kinematics with pytorch-kinematics (torchelbow/kinematics.py) against MuJoCo.

Tolerances: body poses are float64 products of the same compiled numbers in a different order
of operations, measured max |torch - MuJoCo| 4.4e-16 (positions, m) and 5.6e-16 (rotation
matrix entries) over the joint range (mujoco 4.0.1, torch 2.13, x86-64 CPU).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pytorch_kinematics import mjcf as pk_mjcf

from torchelbow.model.kinematics import ElbowKinematics, build_chain, pk_joint_type_workaround_needed

Q_MIN, Q_MAX = 0.0, 2.26893
TOL_POS = 5e-15  # m, measured 4.4e-16
TOL_ROT = 5e-15  # measured 5.6e-16
TOL_F32 = 1e-6  # float32 module vs float64, measured 1.4e-7 (rotation) / 1.0e-7 m (position)


def _map_snapshot():
    return [(type(k), k, v) for k, v in pk_mjcf.JOINT_TYPE_MAP.items()]


def test_pk_joint_type_workaround_still_needed(project_xml):
    """pytorch-kinematics 0.10.0 cannot read MuJoCo 4 joint types; when it can, drop the workaround."""
    message = "workaround no longer needed: remove it from torchelbow/kinematics.py"
    try:
        pk.build_chain_from_mjcf(project_xml.read_text())
    except KeyError:
        pass  # KeyError: np.int32(3), the hinge type, missing from JOINT_TYPE_MAP
    else:
        pytest.fail(message)
    assert pk_joint_type_workaround_needed(), message


def test_build_chain_leaves_joint_type_map_unchanged(model):
    before = _map_snapshot()
    chain = build_chain(model)
    assert isinstance(chain, pk.Chain)
    after = _map_snapshot()
    assert after == before
    assert [t for t, _, _ in after] == [t for t, _, _ in before]  # same key objects' types (enum, not int)
    assert pk_joint_type_workaround_needed()


def test_build_chain_restores_map_when_pk_raises(model, monkeypatch):
    before = _map_snapshot()

    def boom(*args, **kwargs):
        raise RuntimeError("pk failed")

    monkeypatch.setattr(pk, "build_chain_from_mjcf", boom)
    with pytest.raises(RuntimeError, match="pk failed"):
        build_chain(model)
    assert _map_snapshot() == before


def test_chain_joint_and_dtype(model):
    chain = build_chain(model)
    assert chain.get_joint_parameter_names() == [model.joint.name]
    assert chain.dtype == torch.float64
    assert chain.n_joints == 1


@pytest.fixture(scope="module")
def kin(model):
    return ElbowKinematics(model)


def _mujoco_poses(model, qs):
    m = model.mj_model
    d = mujoco.MjData(m)
    pos, rot = [], []
    for q in qs:
        d.qpos[0] = q
        mujoco.mj_kinematics(m, d)
        pos.append(d.xpos.copy())
        rot.append(d.xmat.reshape(-1, 3, 3).copy())
    return np.array(pos), np.array(rot)


def test_body_poses_equal_mujoco_over_range(model):
    qs = np.linspace(Q_MIN, Q_MAX, 1001)
    kin = ElbowKinematics(model)
    rot, pos = kin(torch.as_tensor(qs))
    assert rot.shape == (qs.size, len(model.body_names), 3, 3) and pos.shape == (qs.size, len(model.body_names), 3)
    pos_mj, rot_mj = _mujoco_poses(model, qs)
    np.testing.assert_allclose(pos.numpy(), pos_mj, rtol=0, atol=TOL_POS)
    np.testing.assert_allclose(rot.numpy(), rot_mj, rtol=0, atol=TOL_ROT)
    # the forearm really moves: a non-trivial comparison
    forearm = model.body_names.index("r_ulna_radius_hand")
    assert np.ptp(rot_mj[:, forearm], axis=0).max() > 0.5


@settings(max_examples=50, deadline=None)
@given(q=st.floats(min_value=-3.0, max_value=5.0, allow_nan=False))
def test_body_poses_random_angles(model, kin, q):
    """Also outside the joint range: the kinematics itself is not limited."""
    rot, pos = kin(torch.tensor([q], dtype=torch.float64))
    pos_mj, rot_mj = _mujoco_poses(model, [q])
    np.testing.assert_allclose(pos[0].numpy(), pos_mj[0], rtol=0, atol=TOL_POS)
    np.testing.assert_allclose(rot[0].numpy(), rot_mj[0], rtol=0, atol=TOL_ROT)


def test_subset_of_bodies_in_requested_order(model):
    ids = [model.body_names.index("carry_weight"), model.body_names.index("r_humerus")]
    kin = ElbowKinematics(model, ids)
    qs = np.linspace(Q_MIN, Q_MAX, 7)
    rot, pos = kin(torch.as_tensor(qs))
    pos_mj, rot_mj = _mujoco_poses(model, qs)
    np.testing.assert_allclose(pos.numpy(), pos_mj[:, ids], rtol=0, atol=TOL_POS)
    np.testing.assert_allclose(rot.numpy(), rot_mj[:, ids], rtol=0, atol=TOL_ROT)


def test_float32_module(model):
    kin64 = ElbowKinematics(model)
    kin32 = ElbowKinematics(model).to(torch.float32)
    assert kin32.chain.dtype == torch.float32
    q = torch.linspace(Q_MIN, Q_MAX, 101, dtype=torch.float64)
    rot32, pos32 = kin32(q.float())
    assert rot32.dtype == torch.float32 and pos32.dtype == torch.float32
    rot64, pos64 = kin64(q)
    np.testing.assert_allclose(rot32.double().numpy(), rot64.numpy(), rtol=0, atol=TOL_F32)
    np.testing.assert_allclose(pos32.double().numpy(), pos64.numpy(), rtol=0, atol=TOL_F32)
    # and back
    kin_back = kin32.to(torch.float64)
    assert kin_back(q)[1].dtype == torch.float64


def test_kinematics_is_differentiable(model):
    kin = ElbowKinematics(model)
    q = torch.tensor([0.3, 1.7], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: kin(x)[1], (q,))
