"""Parse a 1-DoF elbow MJCF into typed, framework-neutral parameters.

MuJoCo's own compiler reads the file (defaults, includes, ``euler=``, ``lengthrange``), so the
numbers here are exactly the ones MuJoCo simulates with; this module only checks that the
model is one torchelbow can reproduce (docs/physics.md §2) and lays the numbers out per concept.
One source of truth: everything downstream (torch plant, MuJoCo path) is built from an
:class:`ElbowModel`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np

from torchelbow.assets import default_model_path
from torchelbow.conventions import MJ_MINVAL

__all__ = [
    "ModelError",
    "JointParams",
    "MuscleParams",
    "MotorParams",
    "PathSpan",
    "TendonPath",
    "ElbowModel",
    "parse_model",
    "default_model_path",
]



class ModelError(ValueError):
    """The MJCF is malformed or describes something torchelbow cannot reproduce."""


@dataclass(frozen=True)
class JointParams:
    """The elbow hinge. Angles in rad, torques in N·m."""

    name: str
    range_rad: tuple[float, float]
    limited: bool
    damping: float  # b in E4, N·m·s/rad
    stiffness: float  # joint spring, N·m/rad (0 in the MyoSuite elbow)
    spring_ref_rad: float
    inertia: float  # I = M + armature (E4), kg·m², from MuJoCo's mass matrix (includes armature)
    armature: float
    axis_local: np.ndarray  # (3,) in the hinge body's frame
    anchor_local: np.ndarray  # (3,)
    body_id: int


@dataclass(frozen=True)
class MuscleParams:
    """MuJoCo ``muscle`` actuators (E2, E3), one row per muscle, in model order."""

    names: tuple[str, ...]
    actuator_ids: np.ndarray  # (M,) index into the model's actuators / ctrl vector
    tendon_ids: np.ndarray  # (M,) index into ElbowModel.tendons
    gear: np.ndarray  # (M,)
    range: np.ndarray  # (M, 2) operating range of normalised length (range0, range1)
    force: np.ndarray  # (M,) peak active force F0, N (resolved from scale/acc0 if given < 0)
    lmin: np.ndarray  # (M,)
    lmax: np.ndarray  # (M,)
    vmax: np.ndarray  # (M,) in optimal lengths per second
    fpmax: np.ndarray  # (M,)
    fvmax: np.ndarray  # (M,)
    lengthrange: np.ndarray  # (M, 2) actuator length range LR0, LR1, m
    tau_act: np.ndarray  # (M,) s
    tau_deact: np.ndarray  # (M,) s
    tau_smooth: np.ndarray  # (M,) smoothing width of the act/deact switch (0 = hard)
    ctrlrange: np.ndarray  # (M, 2)
    ctrllimited: np.ndarray  # (M,) bool
    actlimited: np.ndarray  # (M,) bool
    actrange: np.ndarray  # (M, 2)

    @property
    def optimal_length(self) -> np.ndarray:
        """MuJoCo's L0 = (LR1-LR0)/(range1-range0) per muscle, m (E2)."""
        return (self.lengthrange[:, 1] - self.lengthrange[:, 0]) / np.maximum(
            MJ_MINVAL, self.range[:, 1] - self.range[:, 0]
        )

    def index(self, name: str) -> int:
        """Row of a muscle by name; unknown names raise ``KeyError`` listing the valid ones."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown muscle {name!r}; the model's muscles are {list(self.names)}") from None


@dataclass(frozen=True)
class MotorParams:
    """Joint ``motor`` actuators (the robot, "Exo"): torque = gear * gain * ctrl."""

    names: tuple[str, ...]
    actuator_ids: np.ndarray  # (K,)
    gear: np.ndarray  # (K,)
    gain: np.ndarray  # (K,)
    ctrlrange: np.ndarray  # (K, 2)
    ctrllimited: np.ndarray  # (K,) bool


@dataclass(frozen=True)
class PathSpan:
    """One piece of a spatial tendon: site → site, or site → wrap geom → site (E1)."""

    site0: int
    site1: int
    wrap_geom: int = -1  # -1: straight
    wrap_type: Literal["none", "sphere", "cylinder"] = "none"
    side_site: int = -1  # -1: no side site


@dataclass(frozen=True)
class TendonPath:
    name: str
    spans: tuple[PathSpan, ...]


@dataclass(frozen=True)
class ElbowModel:
    """Everything torchelbow needs from an elbow MJCF, in float64 numpy arrays.

    Attributes that are per-site/per-geom are indexed by MuJoCo ids. ``moving_body`` marks bodies
    whose pose depends on the hinge angle (the hinge body's subtree).
    """

    path: Path | None
    mj_model: mujoco.MjModel = field(repr=False)
    timestep: float
    gravity: np.ndarray  # (3,) m/s², as in the file (experiments may switch it off)
    gravity_enabled: bool
    eulerdamp: bool
    clampctrl: bool
    joint: JointParams
    muscles: MuscleParams
    motors: MotorParams
    tendons: tuple[TendonPath, ...]
    actuator_names: tuple[str, ...]
    body_names: tuple[str, ...]
    body_parent: np.ndarray  # (nbody,)
    body_pos: np.ndarray  # (nbody, 3) in parent frame
    body_quat: np.ndarray  # (nbody, 4) wxyz in parent frame
    body_mass: np.ndarray  # (nbody,)
    body_com_local: np.ndarray  # (nbody, 3) centre of mass in the body frame
    moving_body: np.ndarray  # (nbody,) bool
    site_names: tuple[str, ...]
    site_body: np.ndarray  # (nsite,)
    site_pos: np.ndarray  # (nsite, 3) in the body frame
    geom_body: np.ndarray  # (ngeom,)
    geom_pos: np.ndarray  # (ngeom, 3) in the body frame
    geom_quat: np.ndarray  # (ngeom, 4) wxyz in the body frame
    geom_size: np.ndarray  # (ngeom, 3)

    @property
    def n_muscles(self) -> int:
        return len(self.muscles.names)

    @property
    def n_actuators(self) -> int:
        return len(self.actuator_names)

    @property
    def actuator_rows(self) -> np.ndarray:
        """(U,) each actuator's row in [muscles (M); motors (K); zero]: row M + K for an actuator that is
        neither (its force and control are 0)."""
        M, K = len(self.muscles.actuator_ids), len(self.motors.actuator_ids)
        rows = np.full(self.n_actuators, M + K, dtype=np.int64)
        rows[np.asarray(self.muscles.actuator_ids, dtype=np.int64)] = np.arange(M)
        rows[np.asarray(self.motors.actuator_ids, dtype=np.int64)] = M + np.arange(K)
        return rows

    @property
    def has_other_actuators(self) -> bool:
        """Whether an actuator is neither a muscle nor a motor (it takes the zero row of :attr:`actuator_rows`)."""
        return bool((self.actuator_rows == self.n_muscles + len(self.motors.actuator_ids)).any())


def _name(m: mujoco.MjModel, obj: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(m, obj, i) or f"#{i}"


def _compile(path_or_xml: str | Path, from_string: bool) -> mujoco.MjModel:
    try:
        if from_string:
            return mujoco.MjModel.from_xml_string(str(path_or_xml))
        return mujoco.MjModel.from_xml_path(str(path_or_xml))
    except ValueError as exc:  # MuJoCo reports XML/compile errors as ValueError
        where = "MJCF string" if from_string else f"MJCF file {path_or_xml}"
        raise ModelError(f"MuJoCo could not compile the {where}: {exc}") from exc


def _subtree(parent: np.ndarray, root: int) -> np.ndarray:
    inside = np.zeros(len(parent), dtype=bool)
    inside[root] = True
    for b in range(1, len(parent)):  # MuJoCo orders bodies so that parents come first
        if inside[parent[b]]:
            inside[b] = True
    return inside


def _parse_joint(m: mujoco.MjModel) -> JointParams:
    if m.njnt != 1 or m.nq != 1 or m.nv != 1:
        raise ModelError(
            f"expected exactly one hinge joint (nq = nv = 1), found njnt={m.njnt}, nq={m.nq}, nv={m.nv}"
        )
    if int(m.jnt_type[0]) != int(mujoco.mjtJoint.mjJNT_HINGE):
        raise ModelError(f"joint {_name(m, mujoco.mjtObj.mjOBJ_JOINT, 0)!r} must be a hinge, got {mujoco.mjtJoint(int(m.jnt_type[0])).name}")
    if m.dof_frictionloss[0] != 0:
        raise ModelError("joint frictionloss is not supported (it is a constraint in MuJoCo); expected 0")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    full_m = np.zeros((1, 1))
    mujoco.mj_fullM(m, d, full_m)  # includes armature
    return JointParams(
        name=_name(m, mujoco.mjtObj.mjOBJ_JOINT, 0),
        range_rad=(float(m.jnt_range[0, 0]), float(m.jnt_range[0, 1])),
        limited=bool(m.jnt_limited[0]),
        damping=float(m.dof_damping[0]),
        stiffness=float(m.jnt_stiffness[0]),
        spring_ref_rad=float(m.qpos_spring[0]),
        inertia=float(full_m[0, 0]),
        armature=float(m.dof_armature[0]),
        axis_local=np.array(m.jnt_axis[0], dtype=np.float64),
        anchor_local=np.array(m.jnt_pos[0], dtype=np.float64),
        body_id=int(m.jnt_bodyid[0]),
    )


def _parse_tendon(m: mujoco.MjModel, t: int) -> TendonPath:
    name = _name(m, mujoco.mjtObj.mjOBJ_TENDON, t)
    adr, num = int(m.tendon_adr[t]), int(m.tendon_num[t])
    types = [int(x) for x in m.wrap_type[adr : adr + num]]
    ids = [int(x) for x in m.wrap_objid[adr : adr + num]]
    prm = [float(x) for x in m.wrap_prm[adr : adr + num]]
    site, sphere, cyl = int(mujoco.mjtWrap.mjWRAP_SITE), int(mujoco.mjtWrap.mjWRAP_SPHERE), int(mujoco.mjtWrap.mjWRAP_CYLINDER)
    if types and types[0] == int(mujoco.mjtWrap.mjWRAP_JOINT):
        raise ModelError(f"tendon {name!r} is a fixed tendon; only spatial tendons are supported")
    for k, tp in enumerate(types):
        if tp not in (site, sphere, cyl):
            raise ModelError(
                f"tendon {name!r}: unsupported wrap type {mujoco.mjtWrap(tp).name} at element {k}; "
                "supported: site, sphere, cylinder"
            )
    for coef, label in ((m.tendon_stiffness[t], "stiffness"), (m.tendon_damping[t], "damping"),
                        (m.tendon_frictionloss[t], "frictionloss")):
        if np.any(np.asarray(coef) != 0):
            raise ModelError(f"tendon {name!r}: {label} is not supported (expected 0)")
    if m.tendon_limited[t]:
        raise ModelError(f"tendon {name!r}: tendon limits are not supported (expected limited=false)")
    spans: list[PathSpan] = []
    j = 0
    while j < num - 1:
        if types[j] != site:
            raise ModelError(f"tendon {name!r}: element {j} must be a site, got a geom (two geoms in a row?)")
        if types[j + 1] == site:
            spans.append(PathSpan(ids[j], ids[j + 1]))
            j += 1
            continue
        if j + 2 >= num or types[j + 2] != site:
            raise ModelError(f"tendon {name!r}: wrap geom at element {j + 1} must be followed by a site")
        geom = ids[j + 1]
        side = int(round(prm[j + 1]))
        wtype = "sphere" if types[j + 1] == sphere else "cylinder"
        _check_side_site_outside(m, name, geom, side, wtype)
        spans.append(PathSpan(ids[j], ids[j + 2], geom, wtype, side))
        j += 2
    if not spans:
        raise ModelError(f"tendon {name!r} has fewer than two sites")
    return TendonPath(name=name, spans=tuple(spans))


def _check_side_site_outside(m: mujoco.MjModel, tendon: str, geom: int, side: int, wtype: str) -> None:
    """MuJoCo switches to 'inside' wrapping when the side site is inside the geom; not supported."""
    if side < 0:
        return
    if m.site_bodyid[side] != m.geom_bodyid[geom]:
        raise ModelError(
            f"tendon {tendon!r}: side site {_name(m, mujoco.mjtObj.mjOBJ_SITE, side)!r} must be on the same body "
            f"as its wrap geom {_name(m, mujoco.mjtObj.mjOBJ_GEOM, geom)!r}"
        )
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    local = d.geom_xmat[geom].reshape(3, 3).T @ (d.site_xpos[side] - d.geom_xpos[geom])
    dist = np.linalg.norm(local[:2]) if wtype == "cylinder" else np.linalg.norm(local)
    if dist < m.geom_size[geom, 0]:
        raise ModelError(
            f"tendon {tendon!r}: side site {_name(m, mujoco.mjtObj.mjOBJ_SITE, side)!r} lies inside wrap geom "
            f"{_name(m, mujoco.mjtObj.mjOBJ_GEOM, geom)!r} (inside wrapping is not supported)"
        )


def _parse_actuators(m: mujoco.MjModel, tendon_rows: dict[int, int]) -> tuple[MuscleParams, MotorParams]:
    muscle_ids, motor_ids = [], []
    for a in range(m.nu):
        name = _name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
        trn, dyn = int(m.actuator_trntype[a]), int(m.actuator_dyntype[a])
        gain, bias = int(m.actuator_gaintype[a]), int(m.actuator_biastype[a])
        if (dyn, gain, bias) == (int(mujoco.mjtDyn.mjDYN_MUSCLE), int(mujoco.mjtGain.mjGAIN_MUSCLE),
                                 int(mujoco.mjtBias.mjBIAS_MUSCLE)):
            if trn != int(mujoco.mjtTrn.mjTRN_TENDON):
                raise ModelError(f"muscle {name!r} must act on a tendon")
            muscle_ids.append(a)
        elif (dyn, gain, bias) == (int(mujoco.mjtDyn.mjDYN_NONE), int(mujoco.mjtGain.mjGAIN_FIXED),
                                   int(mujoco.mjtBias.mjBIAS_NONE)):
            if trn != int(mujoco.mjtTrn.mjTRN_JOINT):
                raise ModelError(f"motor {name!r} must act on the joint")
            motor_ids.append(a)
        else:
            raise ModelError(
                f"actuator {name!r}: unsupported type (dyn={dyn}, gain={gain}, bias={bias}); "
                "supported: <muscle> on a tendon and <motor> on the joint"
            )
        if m.actuator_forcelimited[a]:
            raise ModelError(f"actuator {name!r}: forcelimited is not supported")
        if m.actuator_actearly[a]:
            raise ModelError(f"actuator {name!r}: actearly is not supported")
    if not muscle_ids:
        raise ModelError("the model has no muscle actuators")
    mi = np.array(muscle_ids, dtype=np.int64)
    prm = np.array(m.actuator_gainprm[mi, :9], dtype=np.float64)
    force = prm[:, 2].copy()
    scaled = force < 0  # MuJoCo: force = scale / acc0 when force is negative
    force[scaled] = prm[scaled, 3] / np.maximum(MJ_MINVAL, m.actuator_acc0[mi][scaled])
    lr = np.array(m.actuator_lengthrange[mi], dtype=np.float64)
    if np.any(lr[:, 1] <= lr[:, 0]):
        bad = [_name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, int(a)) for a in mi[lr[:, 1] <= lr[:, 0]]]
        raise ModelError(f"muscles {bad} have an empty lengthrange; set lengthrange or let MuJoCo compute it")
    muscles = MuscleParams(
        names=tuple(_name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, int(a)) for a in mi),
        actuator_ids=mi,
        tendon_ids=np.array([tendon_rows[int(m.actuator_trnid[a, 0])] for a in mi], dtype=np.int64),
        gear=np.array(m.actuator_gear[mi, 0], dtype=np.float64),
        range=prm[:, 0:2].copy(),
        force=force,
        lmin=prm[:, 4].copy(),
        lmax=prm[:, 5].copy(),
        vmax=prm[:, 6].copy(),
        fpmax=prm[:, 7].copy(),
        fvmax=prm[:, 8].copy(),
        lengthrange=lr,
        tau_act=np.array(m.actuator_dynprm[mi, 0], dtype=np.float64),
        tau_deact=np.array(m.actuator_dynprm[mi, 1], dtype=np.float64),
        tau_smooth=np.array(m.actuator_dynprm[mi, 2], dtype=np.float64),
        ctrlrange=np.array(m.actuator_ctrlrange[mi], dtype=np.float64),
        ctrllimited=np.array(m.actuator_ctrllimited[mi], dtype=bool),
        actlimited=np.array(m.actuator_actlimited[mi], dtype=bool),
        actrange=np.array(m.actuator_actrange[mi], dtype=np.float64),
    )
    ki = np.array(motor_ids, dtype=np.int64)
    motors = MotorParams(
        names=tuple(_name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, int(a)) for a in ki),
        actuator_ids=ki,
        gear=np.array(m.actuator_gear[ki, 0], dtype=np.float64).reshape(-1),
        gain=np.array(m.actuator_gainprm[ki, 0], dtype=np.float64).reshape(-1),
        ctrlrange=np.array(m.actuator_ctrlrange[ki], dtype=np.float64).reshape(-1, 2),
        ctrllimited=np.array(m.actuator_ctrllimited[ki], dtype=bool).reshape(-1),
    )
    return muscles, motors


def model_from_mjmodel(m: mujoco.MjModel, path: Path | None = None) -> ElbowModel:
    """Check and lay out a compiled MuJoCo model (see :func:`parse_model`)."""
    if int(m.opt.integrator) != int(mujoco.mjtIntegrator.mjINT_EULER):
        raise ModelError(f"integrator must be Euler (MuJoCo's default), got {mujoco.mjtIntegrator(m.opt.integrator).name}")
    if m.neq or m.nflex or m.nplugin:
        raise ModelError("equality constraints, flexes and plugins are not supported")
    joint = _parse_joint(m)
    # Only the tendons that muscles pull on are simulated; their rows follow muscle order.
    tendon_of_muscle = [int(m.actuator_trnid[a, 0]) for a in range(m.nu)
                        if int(m.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_TENDON)]
    tendon_rows = {t: i for i, t in enumerate(dict.fromkeys(tendon_of_muscle))}
    tendons = tuple(_parse_tendon(m, t) for t in tendon_rows)
    muscles, motors = _parse_actuators(m, tendon_rows)
    disabled = int(m.opt.disableflags)
    moving = _subtree(np.array(m.body_parentid), joint.body_id)
    model = ElbowModel(
        path=path,
        mj_model=m,
        timestep=float(m.opt.timestep),
        gravity=np.array(m.opt.gravity, dtype=np.float64),
        gravity_enabled=not (disabled & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)),
        eulerdamp=not (disabled & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)),
        clampctrl=not (disabled & int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)),
        joint=joint,
        muscles=muscles,
        motors=motors,
        tendons=tendons,
        actuator_names=tuple(_name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(m.nu)),
        body_names=tuple(_name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(m.nbody)),
        body_parent=np.array(m.body_parentid, dtype=np.int64),
        body_pos=np.array(m.body_pos, dtype=np.float64),
        body_quat=np.array(m.body_quat, dtype=np.float64),
        body_mass=np.array(m.body_mass, dtype=np.float64),
        body_com_local=np.array(m.body_ipos, dtype=np.float64),
        moving_body=moving,
        site_names=tuple(_name(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in range(m.nsite)),
        site_body=np.array(m.site_bodyid, dtype=np.int64),
        site_pos=np.array(m.site_pos, dtype=np.float64),
        geom_body=np.array(m.geom_bodyid, dtype=np.int64),
        geom_pos=np.array(m.geom_pos, dtype=np.float64),
        geom_quat=np.array(m.geom_quat, dtype=np.float64),
        geom_size=np.array(m.geom_size, dtype=np.float64),
    )
    return model


def parse_model(path: str | Path | None = None, *, xml: str | None = None) -> ElbowModel:
    """Compile an elbow MJCF with MuJoCo and parse it once (structure only; :func:`torchelbow.load_model`
    also checks that the torch muscle paths reproduce MuJoCo's on it).

    Args:
        path: MJCF file; ``None`` → the project's own model (:func:`default_model_path`).
        xml: an MJCF string instead of a file (``path`` must then be ``None``).

    Raises:
        ModelError: the file is missing, does not compile, or is not a compatible 1-DoF elbow
            (one hinge, spatial tendons with site/sphere/cylinder wrapping, muscles and joint motors).
    """
    if xml is not None:
        if path is not None:
            raise ValueError("give either path or xml, not both")
        return model_from_mjmodel(_compile(xml, from_string=True), None)
    p = Path(path) if path is not None else default_model_path()
    if not p.is_file():
        raise ModelError(f"MJCF file not found: {p}")
    return model_from_mjmodel(_compile(p, from_string=False), p.resolve())
