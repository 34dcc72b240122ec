"""Print the model constants and derived reflex normalisers quoted in docs/physics.md §2 and §3.

Reads the project's MJCF with MuJoCo alone (not through torchelbow), so the tables in the spec are an
independent reading of the model file. Run from the repository root:

    python docs/model_numbers.py [--start-deg 80] [--end-deg 160] [--trajectories DIR]

``--trajectories DIR`` also summarises the recorded robot trajectories ``DIR/stretch_<v>_deg_s.csv``
(§4, §5.3): duration, start angle, hold before the ramp, peak angle and final angle.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import mujoco
import numpy as np

MODEL = Path(__file__).resolve().parents[1] / "assets" / "myoelbow_1dof6muscles_1dofexo.xml"
PAPER = {"BIClong": (0.36, 0.054, 0.18, 729.0), "BICshort": (0.28, 0.054, 0.20, 508.0), "BRA": (0.12, 0.024, 0.13, 1171.0)}


def muscle_lengths(m: mujoco.MjModel, d: mujoco.MjData, theta_deg: float) -> np.ndarray:
    d.qpos[0] = math.radians(180.0 - theta_deg)  # docs/physics.md §1: theta = 180 - degrees(q)
    mujoco.mj_forward(m, d)
    return d.actuator_length.copy()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--start-deg", type=float, default=80.0)
    p.add_argument("--end-deg", type=float, default=160.0)
    p.add_argument("--trajectories", type=Path, default=None, help="folder of stretch_<v>_deg_s.csv recordings")
    args = p.parse_args()
    m = mujoco.MjModel.from_xml_path(str(MODEL))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    inertia = np.zeros((1, 1))
    mujoco.mj_fullM(m, d, inertia)
    print(f"MuJoCo {mujoco.__version__}; timestep {m.opt.timestep} s; integrator {mujoco.mjtIntegrator(m.opt.integrator).name}; "
          f"gravity in file {m.opt.gravity.tolist()}; "
          f"eulerdamp {'off' if m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP else 'on'}")
    print(f"joint {m.joint(0).name}: range {m.jnt_range[0].tolist()} rad, damping {m.dof_damping[0]} N·m·s/rad, "
          f"armature {m.dof_armature[0]} kg·m², stiffness {m.jnt_stiffness[0]}, I = M + armature = {inertia[0, 0]:.7f} kg·m²")
    muscles = [i for i in range(m.nu) if m.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_MUSCLE]
    for i in range(m.nu):
        if i not in muscles:
            print(f"motor {m.actuator(i).name}: gear {m.actuator_gear[i, 0]}, gain {m.actuator_gainprm[i, 0]}, "
                  f"ctrllimited {bool(m.actuator_ctrllimited[i])}")
    print("\n| muscle | F0 [N] | L0 [m] | range | lmin | lmax | vmax [L0/s] | fpmax | fvmax | lengthrange [m] | ctrlrange | t_act, t_deact [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for i in muscles:
        g, lr = m.actuator_gainprm[i], m.actuator_lengthrange[i]
        L0 = (lr[1] - lr[0]) / (g[1] - g[0])
        print(f"| {m.actuator(i).name} | {g[2]:.2f} | {L0:.4f} | {g[0]:.4f}–{g[1]:.4f} | {g[4]:.4f} | {g[5]:.4f} | {g[6]:g} "
              f"| {g[7]:.4f} | {g[8]:g} | {lr[0]:.4f}–{lr[1]:.4f} | {m.actuator_ctrlrange[i, 0]:g}–{m.actuator_ctrlrange[i, 1]:g} "
              f"| {m.actuator_dynprm[i, 0]:g}, {m.actuator_dynprm[i, 1]:g} |")
    l_start = muscle_lengths(m, d, args.start_deg)
    l_end = muscle_lengths(m, d, args.end_deg)
    print(f"\nderived reflex normalisers for a stretch {args.start_deg:g}° → {args.end_deg:g}° (paper table in brackets)")
    print("| muscle | l_0 [m] | l_r [m] | v_max = 1.5 L0 [m/s] | f_max = 1.2 F0 [N] |")
    print("|---|---|---|---|---|")
    for name, paper in PAPER.items():
        i = m.actuator(name).id
        g, lr = m.actuator_gainprm[i], m.actuator_lengthrange[i]
        L0 = (lr[1] - lr[0]) / (g[1] - g[0])
        derived = (l_start[i], abs(l_end[i] - l_start[i]), 1.5 * L0, 1.2 * g[2])
        cells = " | ".join(f"{x:.4g} ({y:g})" for x, y in zip(derived, paper))
        print(f"| {name} | {cells} |")
    if args.trajectories is not None:
        summarise_trajectories(args.trajectories)


def summarise_trajectories(folder: Path) -> None:
    files = sorted(folder.glob("stretch_*_deg_s.csv"), key=lambda f: float(f.stem.split("_")[1]))
    if not files:
        raise SystemExit(f"--trajectories {folder}: no stretch_<v>_deg_s.csv files there")
    print("\n| recording | duration [s] | start [°] | hold before [s] | peak [°] at [s] | final [°] | max velocity [°/s] |")
    print("|---|---|---|---|---|---|---|")
    for f in files:
        rows = [line for line in f.read_text().splitlines() if line.strip() and not line.startswith("#")]
        t, theta = np.loadtxt(rows[1:], delimiter=",", usecols=(0, 1), unpack=True)  # rows[0]: the column names
        moving = np.flatnonzero(theta > theta[0] + 0.05)  # first sample 0.05° past the start: the ramp began
        peak = int(np.argmax(theta))
        print(f"| {f.name} | {t[-1]:.2f} | {theta[0]:.2f} | {t[moving[0]]:.2f} | {theta[peak]:.2f} at {t[peak]:.2f} "
              f"| {theta[-1]:.2f} | {np.gradient(theta, t).max():.1f} |")


if __name__ == "__main__":
    main()
