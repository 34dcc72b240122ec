"""Parity sweep: the torch plant against MuJoCo on a fixed, seeded set of inputs (docs/physics.md §2).

``python -m validate parity --json PATH`` runs :func:`run_parity` and writes the maximum absolute
errors. The sweep, in float64, with gravity both off (the experiments) and on (the file's
setting), half of every part each:

* one step from ``n_states`` random states spread uniformly over the joint range (random
  ``qdot``, activation and control, muscle controls partly outside ``ctrlrange`` so that the clamp
  is exercised): tendon length and moment (E1) against ``d.ten_length`` / ``d.ten_J``, every
  actuator force (E2) and the acceleration the Euler step used (E4);
* ``n_rollouts`` open-loop rollouts of ``n_steps`` steps under random smooth controls
  (:func:`smooth_controls`). A rollout whose joint angle leaves the joint range (where MuJoCo's
  soft joint limit acts, which the torch plant does not model) is screened out on the MuJoCo
  path and replaced by the next candidate of the same seeded stream, so the accepted set is
  deterministic and every accepted rollout stays inside the range on both paths.

The helpers here (MuJoCo tendon geometry, wrap-switch search, random inputs) are also used by the
tests in ``tests/``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence

import mujoco
import numpy as np
import torch

from torchelbow.model.mjcf import ElbowModel
from torchelbow.sim.load import load_model
from torchelbow.sim.plant import ElbowPlant
from torchelbow.sim.rollout import rollout
from torchelbow.sim.state import PlantState
from torchelbow.backends.mujoco import MujocoElbow
from .report import write_json

__all__ = [
    "PARITY_KEYS",
    "mujoco_tendon_geometry",
    "mujoco_wrapped_geoms",
    "wrap_switch_angles",
    "switch_distance",
    "switch_radius",
    "near_switch_length_tolerance",
    "SWITCH_ULPS",
    "random_step_inputs",
    "smooth_controls",
    "in_range_rollout_inputs",
    "run_parity",
    "register",
]

#: The error keys of the parity JSON (max absolute errors), then the two version strings.
PARITY_KEYS = (
    "tendon_length_m",
    "moment_m",
    "actuator_force_n",
    "qacc_rad_s2",
    "rollout_q_rad",
    "rollout_qdot_rad_s",
    "rollout_joint_torque_nm",
)
VERSION_KEYS = ("mujoco_version", "torch_version")


# ----------------------------------------------------------------------------- MuJoCo geometry
def _tendon_ids(model: ElbowModel, m: mujoco.MjModel) -> list[int]:
    return [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, t.name) for t in model.tendons]


def mujoco_tendon_geometry(model: ElbowModel, q: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's tendon length ``d.ten_length`` and moment ``d.ten_J`` at joint angles ``q``.

    Returns two (N, n_tendons) arrays, tendons in ``model.tendons`` (muscle) order.
    """
    m = model.mj_model
    d = mujoco.MjData(m)
    ids = _tendon_ids(model, m)
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    L = np.empty((q.size, len(ids)))
    J = np.empty((q.size, len(ids)))
    for i, qi in enumerate(q):
        d.qpos[0] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_tendon(m, d)
        L[i] = d.ten_length[ids]
        J[i] = d.ten_J.reshape(m.ntendon, m.nv)[ids, 0]
    return L, J


def mujoco_wrapped_geoms(model: ElbowModel, q: float, d: mujoco.MjData | None = None) -> tuple[tuple[int, ...], ...]:
    """For each tendon (``model.tendons`` order), the ids of the geoms it wraps at ``q`` in MuJoCo
    (from ``d.wrap_obj`` / ``d.ten_wrapadr`` / ``d.ten_wrapnum``: a path point on a geom carries
    the geom's id, a site -1)."""
    m = model.mj_model
    d = mujoco.MjData(m) if d is None else d
    d.qpos[0] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_tendon(m, d)
    obj = np.asarray(d.wrap_obj).reshape(-1)  # one entry per path point (declared nwrap x 2)
    out = []
    for t in _tendon_ids(model, m):
        a, n = int(d.ten_wrapadr[t]), int(d.ten_wrapnum[t])
        out.append(tuple(sorted({int(g) for g in obj[a:a + n] if g >= 0})))
    return tuple(out)


def switch_distance(q, switches: list[dict]) -> np.ndarray:
    """Distance (rad) of each angle in ``q`` (any shape) from the nearest switch of
    :func:`wrap_switch_angles` (the middle of its bracket); ``inf`` where there is none."""
    q = np.asarray(q, dtype=np.float64)
    if not switches:
        return np.full(q.shape, np.inf)
    middle = np.array([0.5 * (s["below"] + s["above"]) for s in switches])
    return np.min(np.abs(q[..., None] - middle), axis=-1)


def switch_radius(model: ElbowModel, switches: list[dict]) -> float:
    """The largest radius (m) of the geoms wrapped at the switches of :func:`wrap_switch_angles`
    (0 if there are none)."""
    m = model.mj_model
    return max((float(m.geom_size[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g), 0])
                for s in switches for g in s["geoms"]), default=0.0)


#: how many ulps (of 1) the cosine of a wrap arc may differ between MuJoCo and torch in
#: :func:`near_switch_length_tolerance` (measured: the project model's errors fit a bound of 1)
SWITCH_ULPS = 4


def near_switch_length_tolerance(dist, radius_m: float, ulps: int = SWITCH_ULPS) -> np.ndarray:
    """Bound (m) on |torch - MuJoCo| of a tendon length at ``dist`` rad (any shape) from the nearest
    wrap switch, on a geom of radius ``radius_m``.

    The arc angle is the ``acos`` of the cosine between the tangent points, and acos(1 - e) is
    ~sqrt(2 e): cosines ``ulps`` ulps apart give arcs up to sqrt(2 ulps eps) rad apart at the switch
    (where the arc is 0), and ~ulps eps / theta for an arc theta, which grows about as fast as the
    joint angle from the switch; times the radius, plus 5e-15 m for the rest of the path's round-off
    (measured 6.4e-16 m far from switches). The project model's errors on tests/test_paths.py's
    grid stay below 0.35 of it (below 0.8 of the bound with ``ulps=1``)."""
    eps = np.finfo(np.float64).eps
    dist = np.maximum(np.asarray(dist, dtype=np.float64), 1e-300)
    return 5e-15 + radius_m * np.minimum(math.sqrt(2 * ulps * eps), ulps * eps / dist)


def wrap_switch_angles(model: ElbowModel, n_grid: int = 2001, tol: float = 1e-14) -> list[dict]:
    """Joint angles where some tendon starts or stops wrapping a geom, located by bisection on
    MuJoCo's wrap status over the joint range.

    Returns a list of ``{"below": q_lo, "above": q_hi, "tendons": [names], "geoms": [names]}`` with
    ``q_hi - q_lo <= tol``; the wrap status is constant on each side.
    """
    m = model.mj_model
    d = mujoco.MjData(m)
    lo, hi = model.joint.range_rad
    qs = np.linspace(lo, hi, n_grid)
    status = [mujoco_wrapped_geoms(model, q, d) for q in qs]
    out = []
    for i in range(n_grid - 1):
        if status[i] == status[i + 1]:
            continue
        a, b = float(qs[i]), float(qs[i + 1])
        sa = status[i]
        while b - a > tol:
            mid = 0.5 * (a + b)
            if mid in (a, b):
                break
            if mujoco_wrapped_geoms(model, mid, d) == sa:
                a = mid
            else:
                b = mid
        sb = mujoco_wrapped_geoms(model, b, d)
        changed = [k for k in range(len(sa)) if sa[k] != sb[k]]
        geoms = sorted({g for k in changed for g in set(sa[k]) ^ set(sb[k])})
        out.append({"below": a, "above": b, "tendons": [model.tendons[k].name for k in changed],
                    "geoms": [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms]})
    return out


# ----------------------------------------------------------------------------- random inputs
def random_step_inputs(plant: ElbowPlant, n: int, rng: np.random.Generator, *,
                       qdot_max: float = 8.0, exo_max: float = 3.0) -> tuple[PlantState, torch.Tensor]:
    """``n`` random states uniform over the joint range and a random control for one step.

    ``qdot`` uniform in ±``qdot_max`` rad/s, activations uniform in [0, 1], muscle controls uniform
    in [-0.1, 1.1] (outside ``ctrlrange`` [0.001, 1] on purpose: the clamp is part of the model),
    motor controls uniform in ±``exo_max``.
    """
    lo, hi = plant.q_range
    q = rng.uniform(lo, hi, n)
    qdot = rng.uniform(-qdot_max, qdot_max, n)
    act = rng.uniform(0.0, 1.0, (n, plant.n_muscles))
    excitation = rng.uniform(-0.1, 1.1, (n, plant.n_muscles))
    motor = rng.uniform(-exo_max, exo_max, (n, len(plant.motor_ctrl_index)))
    T = lambda x: torch.as_tensor(x, dtype=plant.dtype, device=plant.device)  # noqa: E731
    state = PlantState(T(q), T(qdot), T(act))
    return state, plant.make_ctrl(T(excitation), T(motor))


def smooth_controls(plant: ElbowPlant, n: int, n_steps: int, rng: np.random.Generator, *,
                    muscle_max: float = 0.4, exo_amp: float = 0.6, n_sines: int = 3,
                    freq_hz: tuple[float, float] = (0.2, 3.0)) -> torch.Tensor:
    """Random smooth open-loop controls (n, n_steps, U), each a sum of ``n_sines`` sinusoids.

    Muscle ``u`` = ``c (1 + s(t))`` with a level ``c`` uniform in [0, ``muscle_max``] and ``|s| <= 1``,
    so ``u`` stays in [0, 2 ``muscle_max``] ⊂ [0, 1]; the motor ctrl is ``exo_amp * s(t)`` (zero
    mean, at most ``exo_amp``; × gear 8.5 N·m). ``s`` = sum of sinusoids with random frequencies
    in ``freq_hz``, phases, and weights summing to at most 1.
    """
    h = plant.timestep
    t = np.arange(n_steps) * h
    U = plant.n_actuators
    f = rng.uniform(freq_hz[0], freq_hz[1], (n, U, n_sines))
    phase = rng.uniform(0.0, 2 * math.pi, (n, U, n_sines))
    w = rng.dirichlet(np.ones(n_sines), (n, U)) * rng.uniform(0.3, 1.0, (n, U, 1))
    s = (w[..., None] * np.sin(2 * math.pi * f[..., None] * t + phase[..., None])).sum(2)  # (n, U, T)
    level = rng.uniform(0.0, muscle_max, (n, U))
    ctrl = level[..., None] * (1.0 + s)
    motors = plant.motor_ctrl_index.cpu().numpy()
    ctrl[:, motors] = exo_amp * s[:, motors]
    return torch.as_tensor(np.ascontiguousarray(ctrl.transpose(0, 2, 1)), dtype=plant.dtype, device=plant.device)


def in_range_rollout_inputs(plant: ElbowPlant, mj: MujocoElbow, n: int, n_steps: int, rng: np.random.Generator, *,
                            max_rounds: int = 50, **control_kwargs) -> tuple[PlantState, torch.Tensor, int]:
    """``n`` initial states and smooth control sequences whose MuJoCo rollout stays inside the
    joint range for all ``n_steps`` steps.

    Candidates are drawn in rounds from ``rng`` (initial ``q`` uniform in the inner 80 % of the
    range, ``qdot`` in ±1 rad/s, activation = the first control); those that leave the range on
    the MuJoCo path are dropped and replaced by later draws, so the result depends only on the
    generator's seed. Returns ``(state, controls, n_rejected)``.
    """
    lo, hi = plant.q_range
    T = lambda x: torch.as_tensor(x, dtype=plant.dtype, device=plant.device)  # noqa: E731
    qs, qds, acts, ctrls, rejected = [], [], [], [], 0
    for _ in range(max_rounds):
        need = n - sum(len(x) for x in qs)
        if need <= 0:
            break
        m = max(need + 2, int(math.ceil(1.5 * need)))
        q0 = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), m)
        qd0 = rng.uniform(-1.0, 1.0, m)
        ctrl = smooth_controls(plant, m, n_steps, rng, **control_kwargs)
        act0 = ctrl[:, 0, plant.muscle_ctrl_index].clamp(0.0, 1.0)
        state = PlantState(T(q0), T(qd0), act0)
        left = mj.rollout(state, ctrl).left_joint_range.cpu().numpy()
        keep = np.flatnonzero(~left)[:need]
        considered = keep[-1] + 1 if keep.size == need else m  # candidates looked at, in draw order
        rejected += int(left[:considered].sum())
        qs.append(q0[keep])
        qds.append(qd0[keep])
        acts.append(act0[torch.as_tensor(keep, dtype=torch.long)])
        ctrls.append(ctrl[torch.as_tensor(keep, dtype=torch.long)])
    if sum(len(x) for x in qs) < n:
        raise RuntimeError(f"could not find {n} in-range rollouts in {max_rounds} rounds; reduce the control amplitudes")
    state = PlantState(T(np.concatenate(qs)), T(np.concatenate(qds)), torch.cat(acts))
    return state, torch.cat(ctrls), rejected


# ----------------------------------------------------------------------------- the sweep
def _max_abs(a: torch.Tensor | np.ndarray, b: torch.Tensor | np.ndarray) -> float:
    a = torch.as_tensor(a, dtype=torch.float64).detach().cpu()
    b = torch.as_tensor(b, dtype=torch.float64).detach().cpu()
    return float((a - b).abs().max()) if a.numel() else 0.0


def _split(n: int) -> tuple[int, int]:
    return n - n // 2, n // 2


def run_parity(n_states: int = 256, n_rollouts: int = 24, n_steps: int = 1000, seed: int = 0,
               model: ElbowModel | str | None = None, *, details: dict | None = None) -> dict:
    """Run the parity sweep (module docstring) and return the JSON object.

    Keys: :data:`PARITY_KEYS` (max absolute errors over both gravity settings, floats) and
    ``mujoco_version``, ``torch_version`` (strings). If ``details`` is a dict, per-gravity errors
    and the number of rejected rollout candidates are written into it (not part of the JSON).
    """
    if not isinstance(model, ElbowModel):
        model = load_model(model)
    rng = np.random.default_rng(seed)
    err = dict.fromkeys(PARITY_KEYS, 0.0)
    info = {} if details is None else details
    for gravity, n_s, n_r in zip((False, True), _split(n_states), _split(n_rollouts)):
        plant = ElbowPlant(model, gravity=gravity, dtype=torch.float64)
        mj = MujocoElbow(model, gravity=gravity)
        part: dict[str, float] = {}
        if n_s:
            state, ctrl = random_step_inputs(plant, n_s, rng)
            L_mj, J_mj = mujoco_tendon_geometry(model, state.q.cpu().numpy())
            with torch.no_grad():
                L, J = plant.paths(state.q)
                res = plant.step(state, ctrl)
            ref = mj.rollout(state, ctrl.unsqueeze(1))
            part["tendon_length_m"] = _max_abs(L, L_mj)
            part["moment_m"] = _max_abs(J, J_mj)
            part["actuator_force_n"] = _max_abs(res.actuator_force, ref.actuator_force[:, 0])
            part["qacc_rad_s2"] = _max_abs(res.qacc, ref.qacc[:, 0])
        if n_r:
            state, ctrl, rejected = in_range_rollout_inputs(plant, mj, n_r, n_steps, rng)
            info[f"rejected_rollouts_gravity_{'on' if gravity else 'off'}"] = rejected
            with torch.no_grad():
                rec = rollout(plant, state, ctrl)
            ref = mj.rollout(state, ctrl)
            if bool(rec.left_joint_range.any()) or bool(ref.left_joint_range.any()):
                raise AssertionError("an accepted rollout left the joint range")  # screened above
            cat = lambda r, f: torch.cat([getattr(r, f), getattr(r.final_state, f).unsqueeze(1)], 1)  # noqa: E731
            part["rollout_q_rad"] = _max_abs(cat(rec, "q"), cat(ref, "q"))
            part["rollout_qdot_rad_s"] = _max_abs(cat(rec, "qdot"), cat(ref, "qdot"))
            part["rollout_joint_torque_nm"] = _max_abs(rec.joint_torque, ref.joint_torque)
        info[f"gravity_{'on' if gravity else 'off'}"] = part
        for k, v in part.items():
            err[k] = max(err[k], v)
    out: dict = {k: float(err[k]) for k in PARITY_KEYS}
    out["mujoco_version"] = str(mujoco.__version__)
    out["torch_version"] = str(torch.__version__)
    return out


def format_table(result: dict, details: dict | None = None) -> str:
    """The parity result as a plain-text table (per gravity setting when ``details`` is given)."""
    rows = [("quantity", "max |torch - mujoco|") + (("gravity off", "gravity on") if details else ())]
    for k in PARITY_KEYS:
        row = (k, f"{result[k]:.3e}")
        if details:
            row += tuple(f"{details.get(g, {}).get(k, float('nan')):.3e}" for g in ("gravity_off", "gravity_on"))
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append(f"mujoco {result['mujoco_version']}, torch {result['torch_version']}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line
def _cli(args: argparse.Namespace) -> int:
    details: dict = {}
    result = run_parity(args.states, args.rollouts, args.steps, args.seed, args.model, details=details)
    print(format_table(result, details))
    rej = {k: v for k, v in details.items() if k.startswith("rejected")}
    print(f"{args.states} states, {args.rollouts} rollouts x {args.steps} steps, seed {args.seed}; "
          f"rollout candidates that left the joint range and were replaced: {rej}")
    if args.json:
        print(f"wrote {write_json(args.json, result)}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``parity`` subcommand to ``python -m validate``."""
    p = subparsers.add_parser("parity", help="torch plant vs MuJoCo: fixed seeded sweep of max abs errors",
                              description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", metavar="PATH", help="write the result as a JSON object to PATH")
    p.add_argument("--states", type=int, default=256, help="random one-step states (default 256)")
    p.add_argument("--rollouts", type=int, default=24, help="open-loop rollouts (default 24)")
    p.add_argument("--steps", type=int, default=1000, help="steps per rollout (default 1000 = 2 s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sweep (default 0)")
    p.add_argument("--model", default=None, help="MJCF file (default: the project's model)")
    p.set_defaults(func=_cli)


if __name__ == "__main__":  # pragma: no cover - ``python -m validate.parity ...`` = ``python -m validate parity ...``
    from .__main__ import main

    sys.exit(main(["parity", *sys.argv[1:]]))
