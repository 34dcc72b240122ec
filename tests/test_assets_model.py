"""The project's own elbow MJCF agrees with MyoSuite's legacy elbow model.

``assets/myoelbow_1dof6muscles_1dofexo.xml`` is a self-contained copy of
``myo_sim`` 0.2.3 ``models/legacy/elbow/myoelbow_1dof6muscles_1dofexo.xml``
with the meshes and the decorative skeleton removed. These tests load both
with MuJoCo and check that everything that matters for the physics is equal.

Tolerances: compiled parameters and everything computed from positions only
(site positions, tendon lengths) are bit-identical, so they are compared
exactly. Quantities that MuJoCo computes in a frame centred on the subtree
centre of mass of the kinematic tree's root body (mass matrix, Jacobians,
bias forces) differ by a few ulps, because the original's root body
``full_body`` also carries the (static, decorative) skeleton bodies, which
moves that centre of mass; nothing physical depends on it. Each tolerance
has the measured maximum difference (mujoco 4.0.1, x86-64 CPU) next to it.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
myo_sim = pytest.importorskip("myo_sim")

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

PROJECT_XML = (
    Path(__file__).resolve().parents[1] / "assets" / "myoelbow_1dof6muscles_1dofexo.xml"
)
ORIGINAL_XML = (
    Path(myo_sim.__file__).resolve().parent
    / "models"
    / "legacy"
    / "elbow"
    / "myoelbow_1dof6muscles_1dofexo.xml"
)

Q_MIN, Q_MAX = 0.0, 2.26893
ARM_BODIES = ("base", "r_humerus", "r_ulna_radius_hand", "carry_weight")
BONE_GEOMS = ("arm_r_humerus", "arm_r_ulna", "arm_r_radius")

# Tolerances (absolute), measured max |original - project| in the comment.
TOL_M = 1e-15  # mass matrix, measured 5.6e-17 (value ~0.094 kg m^2)
TOL_J = 1e-15  # ten_J and actuator moments (muscles), measured 3.1e-17 (values ~0.04 m)
TOL_BIAS = 1e-14  # qfrc_bias with gravity, measured 1.3e-15 (values up to ~3 N m)
TOL_INVWEIGHT = 5e-14  # dof_invweight0, measured 3.6e-15 (value ~10.6)
TOL_ACC0_REL = 1e-14  # actuator_acc0 (relative), measured 2.8e-14 abs on 90.3 = 3.1e-16 rel
TOL_SIM_QPOS = 1e-13  # qpos along a 1 s simulated trajectory, measured 6.7e-16
TOL_SIM_QVEL = 1e-12  # qvel along a 1 s simulated trajectory, measured 1.6e-15
TOL_SIM_ACT = 1e-14  # muscle activations along the trajectory, measured 0


def _name(m, objtype, i):
    return mujoco.mj_id2name(m, objtype, i)


def _names(m, objtype, n):
    return [_name(m, objtype, i) for i in range(n)]


@pytest.fixture(scope="module")
def models():
    assert ORIGINAL_XML.is_file(), ORIGINAL_XML
    assert PROJECT_XML.is_file(), PROJECT_XML
    mo = mujoco.MjModel.from_xml_path(str(ORIGINAL_XML))
    mp = mujoco.MjModel.from_xml_path(str(PROJECT_XML))
    return mo, mp


def _state(m, d, q, qdot=0.0):
    """Forward kinematics/dynamics quantities at joint angle q (names as in the original)."""
    d.qpos[:] = q
    d.qvel[:] = qdot
    d.ctrl[:] = 0.0
    d.act[:] = 0.0
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)  # mujoco 4: mj_fullM(model, data, dst)
    moment = np.zeros((m.nu, m.nv))
    mujoco.mju_sparse2dense(
        moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind
    )
    return {
        "M": M,
        "moment": moment,
        "ten_length": d.ten_length.copy(),
        "ten_J": d.ten_J.reshape(m.ntendon, m.nv).copy(),
        "actuator_length": d.actuator_length.copy(),
        "qfrc_bias": d.qfrc_bias.copy(),
        "site_xpos": d.site_xpos.copy(),
        "body_xpos": np.array([d.body(b).xpos for b in ARM_BODIES]),
        "body_xipos": np.array([d.body(b).xipos for b in ARM_BODIES]),
        "body_xquat": np.array([d.body(b).xquat for b in ARM_BODIES]),
    }


@pytest.fixture(scope="module")
def grid_states(models):
    """Both models evaluated on 1001 angles spanning the whole joint range (ends included)."""
    mo, mp = models
    qs = np.linspace(Q_MIN, Q_MAX, 1001)
    assert qs[0] == Q_MIN and qs[-1] == Q_MAX
    do, dp = mujoco.MjData(mo), mujoco.MjData(mp)
    so = [_state(mo, do, q) for q in qs]
    sp = [_state(mp, dp, q) for q in qs]
    stack = lambda ss, k: np.stack([s[k] for s in ss])  # noqa: E731
    keys = so[0].keys()
    return {k: stack(so, k) for k in keys}, {k: stack(sp, k) for k in keys}


# --------------------------------------------------------------------------- file


def test_project_file_is_self_contained():
    root = ET.parse(PROJECT_XML).getroot()
    assert root.tag == "mujoco"
    assert root.get("model") == "torchelbow_myoelbow_1dof6muscles_1dofexo"
    tags = {el.tag for el in root.iter()}
    assert "include" not in tags
    assert "mesh" not in tags
    assert "hfield" not in tags and "skin" not in tags
    for el in root.iter():
        assert "file" not in el.attrib, (el.tag, el.attrib)
        assert el.get("type") != "mesh", (el.tag, el.attrib)
    compiler = root.find("compiler")
    assert compiler is not None
    assert compiler.get("meshdir") is None and compiler.get("texturedir") is None


def test_attribution_header():
    text = PROJECT_XML.read_text()
    for s in (
        "myo_sim 0.2.3",
        "models/legacy/elbow/myoelbow_1dof6muscles_1dofexo.xml",
        "Copyright 2020 Vikash Kumar, Vittorio Caggiano, Huawei Wang",
        "Apache License, Version 2.0",
    ):
        assert s in text, s


def test_project_model_loads_without_meshes(models):
    _, mp = models
    assert mp.nmesh == 0
    assert mp.nv == 1 and mp.nq == 1 and mp.njnt == 1
    assert mp.nu == 7 and mp.ntendon == 6 and mp.nsite == 39


# --------------------------------------------------------------------------- structure


def test_names_and_order(models):
    mo, mp = models
    Obj = mujoco.mjtObj
    assert _names(mp, Obj.mjOBJ_ACTUATOR, mp.nu) == _names(mo, Obj.mjOBJ_ACTUATOR, mo.nu)
    assert _names(mp, Obj.mjOBJ_ACTUATOR, mp.nu) == [
        "Exo", "TRIlong", "TRIlat", "TRImed", "BIClong", "BICshort", "BRA"
    ]
    assert _names(mp, Obj.mjOBJ_TENDON, mp.ntendon) == _names(mo, Obj.mjOBJ_TENDON, mo.ntendon)
    assert _names(mp, Obj.mjOBJ_SITE, mp.nsite) == _names(mo, Obj.mjOBJ_SITE, mo.nsite)
    assert _names(mp, Obj.mjOBJ_JOINT, mp.njnt) == _names(mo, Obj.mjOBJ_JOINT, mo.njnt)
    assert _names(mp, Obj.mjOBJ_JOINT, mp.njnt) == ["r_elbow_flex"]
    # actuator transmissions point at the same objects (by name)
    for i in range(mo.nu):
        to = mo.actuator_trntype[i]
        assert mp.actuator_trntype[i] == to
        obj = Obj.mjOBJ_JOINT if to == mujoco.mjtTrn.mjTRN_JOINT else Obj.mjOBJ_TENDON
        assert _name(mp, obj, mp.actuator_trnid[i, 0]) == _name(mo, obj, mo.actuator_trnid[i, 0])
    # sites sit on the same bodies
    for i in range(mo.nsite):
        assert mp.body(mp.site_bodyid[i]).name == mo.body(mo.site_bodyid[i]).name
    # the joint is on the same body
    assert mp.body(mp.jnt_bodyid[0]).name == mo.body(mo.jnt_bodyid[0]).name == "r_ulna_radius_hand"


def test_body_tree(models):
    mo, mp = models
    for b in ARM_BODIES:
        assert mp.body(int(mp.body(b).parentid[0])).name == mo.body(int(mo.body(b).parentid[0])).name


# --------------------------------------------------------------------------- parameters


def test_options(models):
    mo, mp = models
    assert mp.opt.timestep == mo.opt.timestep == 0.002
    np.testing.assert_array_equal(mp.opt.gravity, mo.opt.gravity)
    np.testing.assert_array_equal(mp.opt.gravity, [0.0, 0.0, -9.81])  # MuJoCo's default
    for f in (
        "integrator", "jacobian", "solver", "iterations", "tolerance", "cone",
        "density", "viscosity", "disableflags", "enableflags", "impratio",
    ):
        assert getattr(mp.opt, f) == getattr(mo.opt, f), f
    assert mp.nuser_jnt == mo.nuser_jnt
    # meaninertia enters the solver's scaling; measured difference 2.8e-17 (value 0.094)
    assert abs(mp.stat.meaninertia - mo.stat.meaninertia) <= 1e-15


JOINT_FIELDS = (
    "jnt_type", "jnt_range", "jnt_axis", "jnt_pos", "jnt_limited", "jnt_stiffness",
    "jnt_margin", "jnt_solref", "jnt_solimp", "qpos0", "qpos_spring",
    "dof_armature", "dof_damping", "dof_frictionloss",
)


@pytest.mark.parametrize("field", JOINT_FIELDS)
def test_joint_parameters_exact(models, field):
    mo, mp = models
    np.testing.assert_array_equal(getattr(mp, field), getattr(mo, field))  # measured 0


def test_joint_values(models):
    _, mp = models
    np.testing.assert_array_equal(mp.jnt_range[0], [0.0, 2.26893])
    axis = np.array([0.0494, 0.0366, 0.998108])  # as written; MuJoCo normalizes it
    np.testing.assert_allclose(mp.jnt_axis[0], axis / np.linalg.norm(axis), rtol=0, atol=1e-16)
    assert mp.dof_damping[0] == 0.5 and mp.dof_armature[0] == 0.01
    assert bool(mp.jnt_limited[0])


ACTUATOR_FIELDS = (
    "actuator_trntype", "actuator_dyntype", "actuator_gaintype", "actuator_biastype",
    "actuator_gainprm", "actuator_biasprm", "actuator_dynprm", "actuator_gear",
    "actuator_lengthrange", "actuator_ctrlrange", "actuator_ctrllimited",
    "actuator_forcerange", "actuator_forcelimited", "actuator_actrange",
    "actuator_actlimited", "actuator_actadr", "actuator_actnum", "actuator_length0",
    "actuator_cranklength",
)


@pytest.mark.parametrize("field", ACTUATOR_FIELDS)
def test_actuator_parameters_exact(models, field):
    mo, mp = models
    np.testing.assert_array_equal(getattr(mp, field), getattr(mo, field))  # measured 0


def test_actuator_values(models):
    _, mp = models
    exo = mp.actuator("Exo")
    assert exo.trntype[0] == mujoco.mjtTrn.mjTRN_JOINT
    assert exo.gear[0] == 8.5
    bra = mp.actuator("BRA")
    assert bra.dyntype[0] == mujoco.mjtDyn.mjDYN_MUSCLE
    np.testing.assert_array_equal(bra.ctrlrange, [0.001, 1.0])
    np.testing.assert_array_equal(bra.dynprm[:2], [0.01, 0.04])
    np.testing.assert_array_equal(bra.lengthrange, [0.105975, 0.147329])
    # gainprm = range(2), force, scale, lmin, lmax, vmax, fpmax, fvmax
    np.testing.assert_array_equal(
        bra.gainprm[:9],
        [0.611597, 1.09358, 976.169, 1.0, 0.357419, 2.99986, 15.0, 1.97876, 1.4],
    )


def test_actuator_acc0(models):
    mo, mp = models
    # acc0 = |M^-1 moment| at qpos0, measured 2.8e-14 abs (3.1e-16 relative)
    np.testing.assert_allclose(mp.actuator_acc0, mo.actuator_acc0, rtol=TOL_ACC0_REL, atol=0)
    # measured 3.6e-15 (value ~10.6)
    np.testing.assert_allclose(mp.dof_invweight0, mo.dof_invweight0, rtol=0, atol=TOL_INVWEIGHT)


TENDON_FIELDS = (
    "tendon_lengthspring", "tendon_limited", "tendon_range", "tendon_stiffness",
    "tendon_damping", "tendon_frictionloss", "tendon_margin", "tendon_length0",
    "tendon_num", "tendon_adr",
)


@pytest.mark.parametrize("field", TENDON_FIELDS)
def test_tendon_parameters_exact(models, field):
    mo, mp = models
    np.testing.assert_array_equal(getattr(mp, field), getattr(mo, field))  # measured 0


def _wrap_path(m):
    """Each tendon's path as (type, object name, side-site name) tuples."""
    Obj = mujoco.mjtObj
    paths = []
    for t in range(m.ntendon):
        path = []
        for w in range(m.tendon_adr[t], m.tendon_adr[t] + m.tendon_num[t]):
            typ = int(m.wrap_type[w])
            if typ == mujoco.mjtWrap.mjWRAP_SITE:
                path.append((typ, _name(m, Obj.mjOBJ_SITE, m.wrap_objid[w]), None))
            else:
                side = int(m.wrap_prm[w])
                path.append(
                    (
                        typ,
                        _name(m, Obj.mjOBJ_GEOM, m.wrap_objid[w]),
                        _name(m, Obj.mjOBJ_SITE, side) if side >= 0 else None,
                    )
                )
        paths.append(path)
    return paths


def test_tendon_paths(models):
    mo, mp = models
    assert _wrap_path(mp) == _wrap_path(mo)
    geoms = {g for path in _wrap_path(mp) for (_, g, s) in path if s is not None}
    assert geoms == {"TRIlonghh_wrap", "BIClonghh_wrap", "TRI_wrap"}
    np.testing.assert_array_equal(
        mp.tendon_lengthspring[:, 0], [0.143, 0.098, 0.0908, 0.2723, 0.1923, 0.0535]
    )


@pytest.mark.parametrize("geom", ["TRIlonghh_wrap", "BIClonghh_wrap", "TRI_wrap"])
def test_wrap_geoms_exact(models, geom):
    mo, mp = models
    go, gp = mo.geom(geom), mp.geom(geom)
    for f in ("type", "size", "pos", "quat"):
        np.testing.assert_array_equal(getattr(gp, f), getattr(go, f))  # measured 0
    assert mp.body(gp.bodyid[0]).name == mo.body(go.bodyid[0]).name == "r_humerus"


def test_site_local_positions_exact(models):
    mo, mp = models
    np.testing.assert_array_equal(mp.site_pos, mo.site_pos)  # measured 0 (names checked above)
    np.testing.assert_array_equal(mp.site_quat, mo.site_quat)


BODY_FIELDS = ("pos", "quat", "mass", "inertia", "ipos", "iquat")


@pytest.mark.parametrize("body", ARM_BODIES)
def test_body_inertial_exact(models, body):
    mo, mp = models
    bo, bp = mo.body(body), mp.body(body)
    for f in BODY_FIELDS:
        np.testing.assert_array_equal(getattr(bp, f), getattr(bo, f), err_msg=f)  # measured 0


def test_moving_subtree_mass(models):
    mo, mp = models
    for b in ("r_ulna_radius_hand", "carry_weight"):
        assert mp.body(b).subtreemass[0] == mo.body(b).subtreemass[0]  # measured 0


def _mass_geoms(m, body):
    """Non-mesh, non-wrap, non-bone-stand-in geoms of a body (those that carry mass=)."""
    bid = m.body(body).id
    skip = {"TRIlonghh_wrap", "BIClonghh_wrap", "TRI_wrap", *BONE_GEOMS}
    out = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] != bid or m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            continue
        if _name(m, mujoco.mjtObj.mjOBJ_GEOM, g) in skip:
            continue
        out.append(g)
    return out


GEOM_FIELDS = (
    "geom_type", "geom_size", "geom_pos", "geom_quat", "geom_contype", "geom_conaffinity",
    "geom_condim", "geom_margin", "geom_gap", "geom_solref", "geom_solimp", "geom_friction",
    "geom_group", "geom_rgba",
)


@pytest.mark.parametrize("body", ARM_BODIES)
def test_mass_carrying_geoms_exact(models, body):
    mo, mp = models
    go, gp = _mass_geoms(mo, body), _mass_geoms(mp, body)
    assert len(go) == len(gp)
    for i, j in zip(go, gp):
        for f in GEOM_FIELDS:
            np.testing.assert_array_equal(getattr(mp, f)[j], getattr(mo, f)[i], err_msg=f)


def test_bone_stand_ins_are_massless_and_never_collide(models):
    _, mp = models
    for g in BONE_GEOMS:
        geom = mp.geom(g)
        assert geom.type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE
        assert geom.contype[0] == 0 and geom.conaffinity[0] == 0
    # No pair of geoms in the project model can ever collide.
    for i in range(mp.ngeom):
        for j in range(mp.ngeom):
            assert not (mp.geom_contype[i] & mp.geom_conaffinity[j])


def test_bone_geoms_do_not_change_inertia():
    """Removing the stand-in bone geoms changes no body mass/inertia (explicit <inertial>)."""
    spec = mujoco.MjSpec.from_file(str(PROJECT_XML))
    with_bones = spec.compile()
    for g in BONE_GEOMS:
        spec.delete(spec.geom(g))
    without = spec.compile()
    for f in ("body_mass", "body_inertia", "body_ipos", "body_iquat"):
        np.testing.assert_array_equal(getattr(with_bones, f), getattr(without, f), err_msg=f)


# --------------------------------------------------------------------------- kinematics/dynamics


def test_grid_covers_range_and_positions_exact(grid_states):
    so, sp = grid_states
    for k in ("site_xpos", "body_xpos", "body_xipos", "body_xquat"):
        np.testing.assert_array_equal(sp[k], so[k], err_msg=k)  # measured 0


def test_grid_tendon_lengths_exact(grid_states):
    so, sp = grid_states
    np.testing.assert_array_equal(sp["ten_length"], so["ten_length"])  # measured 0
    np.testing.assert_array_equal(sp["actuator_length"], so["actuator_length"])  # measured 0


def test_grid_tendon_jacobian(grid_states):
    so, sp = grid_states
    np.testing.assert_allclose(sp["ten_J"], so["ten_J"], rtol=0, atol=TOL_J)  # measured 3.1e-17


def test_grid_actuator_moments(grid_states):
    so, sp = grid_states
    # Exo: gear 8.5 exactly; muscles: tendon Jacobian (measured 3.1e-17)
    np.testing.assert_array_equal(sp["moment"][:, 0, 0], so["moment"][:, 0, 0])
    assert np.all(sp["moment"][:, 0, 0] == 8.5)
    np.testing.assert_allclose(sp["moment"], so["moment"], rtol=0, atol=TOL_J)
    # muscle moment = tendon Jacobian, in the same order
    np.testing.assert_array_equal(sp["moment"][:, 1:, :], sp["ten_J"])


def test_grid_mass_matrix(grid_states):
    so, sp = grid_states
    np.testing.assert_allclose(sp["M"], so["M"], rtol=0, atol=TOL_M)  # measured 5.6e-17


def test_grid_gravity_torque(grid_states):
    so, sp = grid_states
    assert np.max(np.abs(so["qfrc_bias"])) > 1.0  # gravity is on: a non-trivial check
    np.testing.assert_allclose(sp["qfrc_bias"], so["qfrc_bias"], rtol=0, atol=TOL_BIAS)


def test_no_gravity_bias_vanishes(models):
    mo, mp = models
    for m in (mo, mp):
        m0 = mujoco.MjModel.from_xml_path(
            str(ORIGINAL_XML if m is mo else PROJECT_XML)
        )
        m0.opt.gravity[:] = 0.0
        d0 = mujoco.MjData(m0)
        for q in (0.0, 1.0, Q_MAX):
            s = _state(m0, d0, q, qdot=0.7)
            # one hinge on a fixed base: no Coriolis/centrifugal torque, measured |bias| <= 2.6e-18
            assert np.max(np.abs(s["qfrc_bias"])) <= 1e-15


@settings(max_examples=200, deadline=None)
@given(
    q=st.floats(min_value=Q_MIN, max_value=Q_MAX, allow_nan=False),
    qdot=st.floats(min_value=-20.0, max_value=20.0, allow_nan=False),
)
def test_random_states_agree(models, q, qdot):
    mo, mp = models
    so = _state(mo, mujoco.MjData(mo), q, qdot)
    sp = _state(mp, mujoco.MjData(mp), q, qdot)
    for k in ("ten_length", "actuator_length", "site_xpos", "body_xpos"):
        np.testing.assert_array_equal(sp[k], so[k], err_msg=k)  # measured 0
    np.testing.assert_allclose(sp["ten_J"], so["ten_J"], rtol=0, atol=TOL_J)
    np.testing.assert_allclose(sp["moment"], so["moment"], rtol=0, atol=TOL_J)
    np.testing.assert_allclose(sp["M"], so["M"], rtol=0, atol=TOL_M)
    np.testing.assert_allclose(sp["qfrc_bias"], so["qfrc_bias"], rtol=0, atol=TOL_BIAS)


def _simulate(m, n_steps=500):
    d = mujoco.MjData(m)
    d.qpos[0] = 0.3
    t = np.arange(n_steps) * m.opt.timestep
    qpos, qvel, act, nefc = [], [], [], 0
    for k in range(n_steps):
        d.ctrl[0] = 0.2 * np.sin(7.0 * t[k])
        d.ctrl[1:] = 0.5 + 0.45 * np.sin(3.0 * t[k] + np.arange(1, m.nu))
        mujoco.mj_step(m, d)
        qpos.append(d.qpos.copy())
        qvel.append(d.qvel.copy())
        act.append(d.act.copy())
        nefc = max(nefc, d.nefc)
    return np.array(qpos), np.array(qvel), np.array(act), nefc


def test_short_simulation_agrees(models):
    """1 s of muscle- and exo-driven motion (joint limits engaged) ends in the same state."""
    mo, mp = models
    qo, vo, ao, nefc_o = _simulate(mo)
    qp, vp, ap, nefc_p = _simulate(mp)
    assert nefc_o == nefc_p == 1  # the joint limit was active at some point
    assert qo.min() < Q_MIN and qo.max() > Q_MAX
    np.testing.assert_allclose(qp, qo, rtol=0, atol=TOL_SIM_QPOS)
    np.testing.assert_allclose(vp, vo, rtol=0, atol=TOL_SIM_QVEL)
    np.testing.assert_allclose(ap, ao, rtol=0, atol=TOL_SIM_ACT)
