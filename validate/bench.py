"""Benchmark: the torch simulator against MuJoCo on the paper sweep, throughput, gradients, memory.

``python -m validate bench --json PATH`` measures, in one process and in a fixed order (every
figure is the median of ``--repeats`` runs; the variants of one figure are run interleaved, so that
their ratios see the same machine load):

* ``paper_sweep``: the paper's 108 closed-loop stretches (4 spasticity models x G = 1, 2, 3 x 9
  velocities, reflex + robot controller every 2 ms step, all trials as one batch on the torch
  path) on

  (a) ``mujoco_s``: MuJoCo as the published code runs it: one trial after another, an ``MjData``
      per trial, ``mj_step1``/``mj_step2`` with the reflex and robot controllers evaluated per
      step in plain Python (written here, checked against the torch controller's torque trace);
  (b) ``mujoco_batch_s``: MuJoCo's fastest CPU path: all trials advanced together by
      ``mujoco.batch.Batch`` on ``--threads`` threads, the controllers vectorised in numpy;
  (c) torch: eager, ``step`` (``rollout(compile="step")``, each step a compiled graph, cached on
      disk), ``compiled`` (``rollout(compile="scan")``, the whole rollout one compiled scan) and
      ``aot`` (``rollout(compile="aot")``, the step compiled ahead of time by AOTInductor), float64
      and float32; ``torch_s`` is the fastest, ``speedup`` = (a) / torch, ``speedup_vs_batch`` = (b) / torch;

  every path records the joint angle and the robot torque per step, nothing else;
* ``throughput``: rollout-steps per second (batch x steps / s) of the 90 deg/s stretch versus batch
  size, torch (compiled scan float32, recording the motor torque only) and MuJoCo path (b), both running
  the same number of steps, the ``mujoco.batch.Batch`` built outside the timed run (its setup is
  reported as ``mujoco_setup_s``, as ``mujoco_batch_setup_s`` in the sweep);
* ``backward_ratio``: forward+backward time over forward time of a 90 deg/s stretch batch (loss on
  the robot torque, gradient to the reflex gains);
* ``memory``: peak resident memory of that backward pass with and without gradient
  checkpointing (``checkpoint_every``), each measured in its own subprocess (Linux ``VmHWM``,
  reset after the warm-up);
* ``end_to_end``: ``torchelbow paper`` in fresh subprocesses: with an empty compile cache
  (``paper_cold_s``), again (``paper_warm_s``), the same with ``--compile step`` (``paper_step_cold_s``,
  ``paper_step_warm_s``) and ``--compile aot`` (``paper_aot_cold_s``, ``paper_aot_warm_s``), and on the
  MuJoCo backend (``mujoco_sequential_s``);
* ``fit``: ``torchelbow fit`` on the McPherson curve, cold and warm cache (``mcpherson_cold_s``,
  ``mcpherson_warm_s``), and ``validate.fit_bench --cases many`` (18 parameters, 9 velocities)
  against CMA-ES over several seeds (``many_s``, ``many_rmse_nm``, ``cma_many_s_to_same_rmse``,
  median and spread).

Compile times (first calls) are reported separately and excluded from the timings. They are builds:
unless ``TORCHINDUCTOR_CACHE_DIR`` is set, the run keeps its compile caches in an empty folder of its own. ``--only``
runs some sections; ``--markdown`` writes the README's tables from the same result.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np
import torch

from torchelbow.sim.plant import ElbowPlant
from torchelbow.experiment.protocol import (
    PAPER_VELOCITIES_DEG_S,
    StretchController,
    StretchProtocol,
    Trial,
    grid_trials,
    protocol_trajectory,
    run_stretch,
)
from torchelbow.control.baselines import BaselineSetup as _Setup
from torchelbow.control.baselines import NumpyController as _NumpyController
from torchelbow.control.baselines import PythonController as _PythonController
from torchelbow.control.baselines import baseline_setup
from torchelbow.control.reflex import EquationReflex, ReflexLoop, ReflexParams, derive_normalizers, spasticity_preset
from torchelbow.control.robot import PositionController
from torchelbow.sim.rollout import LimitWarning, rollout
from .memory import reset_peak_rss, status_kb
from torchelbow.backends.mujoco import MujocoElbow
from torchelbow.conventions import clinical_deg_to_joint_rad, step_time_s
from .report import write_json

#: The benchmark's workload: the step ramp, on which validate/bench_baseline.json and the README's
#: numbers were measured (the ramp kind barely changes the cost per step; re-measure the baseline
#: before moving this to the library's smooth default).
BENCH_PROTOCOL = StretchProtocol(ramp="step")

__all__ = ["BenchConfig", "DEFAULT", "QUICK", "run_bench", "sweep_trials", "format_table", "register"]

PAPER_MODELS = ("length", "velocity", "force", "hybrid")
#: what every path of the paper sweep keeps per step (the MuJoCo paths keep the same two series)
SWEEP_RECORD = ("q", "motor_torque")
PAPER_GAINS = (1.0, 2.0, 3.0)
TORCH_VARIANTS = ("eager_float64", "eager_float32", "step_float64", "step_float32", "compiled_float64",
                  "compiled_float32", "aot_float64", "aot_float32")


#: the issue's goals
TARGETS = {"speedup": 20.0, "speedup_vs_batch": 10.0, "steps_per_s": 1e7, "throughput_vs_batch": 50.0,
           "backward_ratio": 3.0, "paper_cold_s": 10.0, "paper_warm_s": 5.0, "mcpherson_cold_s": 20.0,
           "mcpherson_warm_s": 10.0, "many_s": 60.0, "cma_time_ratio": 5.0}


@dataclass(frozen=True)
class BenchConfig:
    """Sizes of one benchmark run (see ``--help`` for the flags that set them)."""

    velocities: tuple[float, ...] = PAPER_VELOCITIES_DEG_S
    models: tuple[str, ...] = PAPER_MODELS
    gains: tuple[float, ...] = PAPER_GAINS
    repeats: int = 3
    threads: int = field(default_factory=lambda: os.cpu_count() or 1)
    variants: tuple[str, ...] = TORCH_VARIANTS
    mujoco_sequential: bool = True
    throughput_batches: tuple[int, ...] = (1, 32, 512, 4096, 16384)
    throughput_steps: int = 2000  # steps at small batch, both simulators (see throughput_steps())
    throughput_sim_steps: int = 2_000_000  # batch x steps per measurement at large batch
    throughput_min_steps: int = 200
    backward_batch: int = 12  # the 12 parameter sets of the sweep at 90 deg/s
    backward_steps: int = 1100  # 2.2 s: the 90 deg/s stretch with its holds
    backward_hold_before_s: float = StretchProtocol.hold_before_s
    backward_variants: tuple[str, ...] = ("aot_float64", "compiled_float64", "compiled_float32", "step_float64",
                                          "eager_float64")
    memory_batch: int = 108
    memory_steps: int = 1100
    checkpoint_every: int = 100
    memory_mode: str = "compiled"  # (the scan) or "eager"
    end_to_end_velocities: tuple[float, ...] = PAPER_VELOCITIES_DEG_S  # torchelbow paper --velocities
    end_to_end_aot: bool = True  # also torchelbow paper --compile aot (its first run builds: about a minute)
    fit_seeds: tuple[int, ...] = (0, 1, 2)  # seeds of the 18-parameter fit vs CMA-ES
    cma_time_factor: float = TARGETS["cma_time_ratio"]  # CMA-ES's time over the gradient fit's: decides that goal
    quick: bool = False


DEFAULT = BenchConfig()
QUICK = BenchConfig(velocities=(90.0, 60.0), models=("hybrid",), gains=(2.0,), repeats=1,
                    variants=("eager_float64", "eager_float32", "step_float64"),
                    throughput_batches=(1, 4), throughput_steps=60, throughput_sim_steps=200, throughput_min_steps=10,
                    backward_batch=2, backward_steps=60, backward_variants=("eager_float64",), backward_hold_before_s=0.0,
                    memory_batch=2, memory_steps=60, checkpoint_every=20, memory_mode="eager",
                    end_to_end_velocities=(90.0,), end_to_end_aot=False, fit_seeds=(0,), cma_time_factor=1.0, quick=True)


def sweep_trials(cfg: BenchConfig = DEFAULT) -> list[Trial]:
    """The paper sweep without the hybrid λ = 0.35 case and the reflexes-off rows (108 trials)."""
    return grid_trials([spasticity_preset(m, g) for m in cfg.models for g in cfg.gains], cfg.velocities)


# ----------------------------------------------------------------------------- controllers (numpy)
# The hand-written controllers of the MuJoCo paths live in torchelbow.control.baselines (tested
# against the torch controllers in tests/test_baselines.py).
def _setup(trials: Sequence[Trial], plant: ElbowPlant, protocol: StretchProtocol | None = None,
           steps: int | None = None) -> _Setup:
    """The baselines' numbers for the ramp-and-hold stretches of ``trials`` under ``protocol``
    (the reference sampled for ``steps`` steps, default the longest trial's)."""
    protocol = protocol or BENCH_PROTOCOL
    traj = protocol_trajectory(protocol, tuple(t.velocity_deg_s for t in trials))
    norms = derive_normalizers(plant, protocol.reflex.muscles, protocol.start_deg, protocol.end_deg)
    return baseline_setup(plant, traj, trials, norms, protocol.reflex, protocol.robot, steps=steps)


# ----------------------------------------------------------------------------- MuJoCo paths
def mujoco_sequential(s: _Setup, mj_model: mujoco.MjModel, steps: np.ndarray | None = None) -> dict:
    """Path (a): each trial alone with its own MjData, controller in plain Python per step.
    Returns the per-trial robot torque and joint angle traces."""
    steps = s.n_steps if steps is None else steps
    torques, qs = [], []
    ids = s.muscle_act.tolist()
    h = s.h
    for b in range(len(s.trials)):
        d = mujoco.MjData(mj_model)
        d.qpos[0] = s.q0[b]
        ctl = _PythonController(s, b)
        n = int(steps[b])
        tq = np.empty(n)
        qq = np.empty(n)
        length, velocity, force = d.actuator_length, d.actuator_velocity, d.actuator_force
        ctrl = d.ctrl
        for k in range(n):
            mujoco.mj_step1(mj_model, d)
            mujoco.mj_fwdActuation(mj_model, d)
            q = float(d.qpos[0])
            torque, exc = ctl(k, q, float(d.qvel[0]), [length[i] for i in ids], [velocity[i] for i in ids],
                              [force[i] for i in ids])
            ctrl[s.motor_id] = torque / s.motor_scale
            for r, m in enumerate(s.reflex_ids):
                ctrl[ids[m]] = exc[r]
            tq[k] = torque
            qq[k] = q
            mujoco.mj_step2(mj_model, d)
        torques.append(tq)
        qs.append(qq)
    return {"motor_torque": torques, "q": qs}


class _MuscleForce:
    """MuJoCo's muscle ``actuator_force`` (E2, ``mju_muscleGain``/``mju_muscleBias``) in numpy, for
    path (b) with ``stage="vel"``: the batch then stops after the velocity stage, whose results the
    next ``mj_step`` reuses, and the reflex's force feedback is computed here from length, velocity
    and activation (the same numbers MuJoCo computes in its actuation stage)."""

    def __init__(self, plant: ElbowPlant, muscles: np.ndarray):
        f = lambda x: x.detach().double().numpy()[muscles]  # noqa: E731
        self.lr0, self.lr1 = f(plant.lengthrange)[:, 0], f(plant.lengthrange)[:, 1]
        self.r0, self.r1 = f(plant.range_)[:, 0], f(plant.range_)[:, 1]
        self.F0, self.lmin, self.lmax, self.vmax = f(plant.force), f(plant.lmin), f(plant.lmax), f(plant.vmax)
        self.fpmax, self.fvmax = f(plant.fpmax), f(plant.fvmax)
        mv = 1e-15
        self.L0 = (self.lr1 - self.lr0) / np.maximum(mv, self.r1 - self.r0)

    def __call__(self, length: np.ndarray, velocity: np.ndarray, act: np.ndarray) -> np.ndarray:
        mv = 1e-15
        L = self.r0 + (length - self.lr0) / self.L0
        V = velocity / np.maximum(mv, self.L0 * self.vmax)
        lmin, lmax = self.lmin, self.lmax
        a, b = 0.5 * (lmin + 1), 0.5 * (1 + lmax)
        x1 = (L - lmin) / np.maximum(mv, a - lmin)
        x2 = (1 - L) / np.maximum(mv, 1 - a)
        x3 = (L - 1) / np.maximum(mv, b - 1)
        x4 = (lmax - L) / np.maximum(mv, lmax - b)
        fl = np.where(L <= a, 0.5 * x1 * x1, np.where(L <= 1, 1 - 0.5 * x2 * x2,
                      np.where(L <= b, 1 - 0.5 * x3 * x3, 0.5 * x4 * x4)))
        fl = np.where((L >= lmin) & (L <= lmax), fl, 0.0)
        y = self.fvmax - 1
        fv = np.where(V <= 0, (V + 1) ** 2, self.fvmax - (y - V) ** 2 / np.maximum(mv, y))
        fv = np.where(V <= -1, 0.0, fv)
        fv = np.where(V > y, self.fvmax, fv)
        width = np.maximum(mv, b - 1)
        fp = np.where(L <= b, 0.5 * ((L - 1) / width) ** 2, 0.5 + (L - b) / width)
        fp = np.where(L <= 1, 0.0, fp)
        return -self.F0 * fl * fv * act - self.F0 * self.fpmax * fp


class MujocoBatch:
    """Path (b): all trials in one ``mujoco.batch.Batch`` (persistent, ``nthread`` threads), the
    controller vectorised in numpy. Construction (the ``Batch``, its bindings and the first forward
    pass) is the setup, timed apart from :meth:`run`; one instance runs once.

    ``stage="acc"`` (default): each ``step`` ends with the forward stages at the new state (the
    persistent batch continues the next step from them), and the forces are MuJoCo's own
    ``actuator_force``; ``stage="vel"``: it ends after the velocity stage and the reflex muscles'
    forces are computed in numpy (:class:`_MuscleForce`). Both give the same trajectories (to
    5e-14 N·m) in the same time on this model.
    """

    def __init__(self, s: _Setup, mj_model: mujoco.MjModel, nthread: int, stage: str = "acc",
                 muscle_force: _MuscleForce | None = None):
        import mujoco.batch as mjb

        if stage not in ("vel", "acc"):
            raise ValueError(f"stage must be 'vel' or 'acc', got {stage!r}")
        if stage == "vel" and muscle_force is None:
            raise ValueError("stage='vel' needs muscle_force")
        self.s, self.stage, self.muscle_force = s, stage, muscle_force
        B = len(s.trials)
        self.sim = sim = mjb.Batch(mj_model, nsim=B, nthread=nthread, persistent=True)
        self.qpos, self.qvel, self.act, self.ctrl = sim.bind("qpos"), sim.bind("qvel"), sim.bind("act"), sim.bind("ctrl")
        self.length, self.velocity = sim.bind("actuator_length"), sim.bind("actuator_velocity")
        self.force = sim.bind("actuator_force") if stage == "acc" else None
        self.qpos[:, 0] = s.q0
        self.qvel[:] = 0.0
        self.act[:] = 0.0
        if stage == "vel":
            self.stage_id = int(mujoco.mjtStage.mjSTAGE_VEL)
            sim.forward(stage=self.stage_id)
        else:
            self.stage_id = int(mujoco.mjtStage.mjSTAGE_ACC)
            sim.forward()
        self.ctl = _NumpyController(s)
        self.used = False

    def run(self, steps: int | None = None) -> dict:
        """Advance every simulation ``steps`` steps (default: the longest trial); returns the robot
        torque and joint angle traces (B, steps)."""
        if self.used:
            raise RuntimeError("a MujocoBatch runs once; build another")
        self.used = True
        s = self.s
        T = s.T if steps is None else int(steps)
        B = len(s.trials)
        mus = s.muscle_act
        reflex_cols = mus[s.reflex_ids]
        M = len(mus)
        qpos, qvel, act, ctrl, length, velocity = self.qpos, self.qvel, self.act, self.ctrl, self.length, self.velocity
        ids = s.reflex_ids
        torque_out = np.empty((T, B))
        q_out = np.empty((T, B))
        for k in range(T):
            q = qpos[:, 0].copy()
            L, V = length[:, mus], velocity[:, mus]
            if self.stage == "vel":
                F = np.zeros((B, M))
                F[:, ids] = self.muscle_force(L[:, ids], V[:, ids], act[:, ids])
            else:
                F = self.force[:, mus]
            torque, exc = self.ctl(k, q, qvel[:, 0], L, V, F)
            ctrl[:, s.motor_id] = torque / s.motor_scale
            ctrl[:, reflex_cols] = exc
            torque_out[k] = torque
            q_out[k] = q
            self.sim.step(stage=self.stage_id)  # mj_step, then the forward stages at the new state (the next observation)
        return {"motor_torque": torque_out.T, "q": q_out.T}


def mujoco_batch(s: _Setup, mj_model: mujoco.MjModel, nthread: int, steps: int | None = None,
                 stage: str = "acc", muscle_force: _MuscleForce | None = None) -> dict:
    """Path (b) set up and run in one call (see :class:`MujocoBatch`)."""
    return MujocoBatch(s, mj_model, nthread, stage, muscle_force).run(steps)


def _timed_batch(s: _Setup, mj_model: mujoco.MjModel, nthread: int, steps: int | None = None) -> tuple[float, float, dict]:
    """(setup s, run s, output) of path (b): the ``Batch`` is built outside the timed run."""
    setup_s, sim = _timed(lambda: MujocoBatch(s, mj_model, nthread))
    run_s, out = _timed(lambda: sim.run(steps))
    return setup_s, run_s, out


# ----------------------------------------------------------------------------- helpers
def _median(xs: Sequence[float]) -> float:
    return float(np.median(np.asarray(xs, dtype=np.float64)))


def _load() -> dict:
    try:
        return dict(zip(("load_1m", "load_5m", "load_15m"), os.getloadavg()))
    except OSError:  # pragma: no cover
        return {}


def _environment(cfg: BenchConfig) -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:  # pragma: no cover
        pass
    return {"python": platform.python_version(), "torch": torch.__version__, "mujoco": mujoco.__version__,
            "numpy": np.__version__, "cpu": cpu, "cpu_count": os.cpu_count(), "threads": cfg.threads,
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(), "platform": platform.platform()}


def _dtype(variant: str) -> torch.dtype:
    return torch.float64 if variant.endswith("float64") else torch.float32


#: a torch variant's engine (its name's prefix) -> (``rollout``'s ``compile``, the tables' name)
_ENGINES = {"eager": (False, "eager"), "step": ("step", "compiled step"), "compiled": ("scan", "compiled scan"),
            "aot": ("aot", "ahead-of-time")}


def _label(variant: str) -> str:
    """A torch variant as the tables name it: "eager float64", "compiled step float32", "compiled scan float64"."""
    kind, dtype = variant.split("_", 1)
    return f"{_ENGINES[kind][1]} {dtype}"


def _compile(variant: str) -> bool | str:
    """``rollout``'s ``compile`` of a torch variant: ``eager_*`` False, ``step_*`` "step", ``compiled_*`` "scan",
    ``aot_*`` "aot"."""
    return _ENGINES[variant.split("_", 1)[0]][0]


def _timed(fn: Callable[[], object]) -> tuple[float, object]:
    gc.collect()
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- paper sweep
def bench_paper_sweep(cfg: BenchConfig, plants: dict[torch.dtype, ElbowPlant]) -> dict:
    trials = sweep_trials(cfg)
    protocol = BENCH_PROTOCOL
    s = _setup(trials, plants[torch.float64], protocol)
    mj_model = MujocoElbow(plants[torch.float64].model, gravity=protocol.gravity).mj_model

    def torch_run(variant: str):
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", LimitWarning)
            return run_stretch(trials, protocol, plant=plants[_dtype(variant)], compile=_compile(variant),
                               record=SWEEP_RECORD)

    first: dict[str, float] = {}
    for v in cfg.variants:  # first calls: compile (reported, not timed)
        if _compile(v):
            _log(f"paper sweep: compiling {v}")
            first[v], _ = _timed(lambda: torch_run(v))
    batch_threads = sorted({cfg.threads, 1}, reverse=True)  # all cores, and 1 (faster on a loaded machine)
    times: dict[str, list[float]] = {k: [] for k in ("mujoco", *(f"mujoco_batch_{n}" for n in batch_threads),
                                                     *cfg.variants)}
    outputs: dict[str, object] = {}
    batch_setup: dict[int, list[float]] = {n: [] for n in batch_threads}
    for rep in range(cfg.repeats):
        _log(f"paper sweep: repeat {rep + 1}/{cfg.repeats}")
        if cfg.mujoco_sequential:
            dt, outputs["mujoco"] = _timed(lambda: mujoco_sequential(s, mj_model))
            times["mujoco"].append(dt)
        for nth in batch_threads:
            setup_s, dt, outputs["mujoco_batch"] = _timed_batch(s, mj_model, nth)
            times[f"mujoco_batch_{nth}"].append(dt)
            batch_setup[nth].append(setup_s)
        for v in cfg.variants:
            dt, outputs[v] = _timed(lambda: torch_run(v))
            times[v].append(dt)
    med = {k: _median(v) for k, v in times.items() if v}
    best_nth = min(batch_threads, key=lambda n: med[f"mujoco_batch_{n}"])
    med["mujoco_batch"] = med[f"mujoco_batch_{best_nth}"]
    best = min(cfg.variants, key=lambda v: med[v])
    out = {"n_trials": len(trials), "steps": s.T, "trial_steps_total": int(s.n_steps.sum()),
           "mujoco_s": med.get("mujoco"), "mujoco_batch_s": med["mujoco_batch"], "mujoco_batch_threads": best_nth,
           "mujoco_batch_s_by_threads": {n: med[f"mujoco_batch_{n}"] for n in batch_threads},
           "mujoco_batch_setup_s": _median(batch_setup[best_nth]),
           "torch_s": med[best], "torch_variant": best,
           "speedup": med["mujoco"] / med[best] if "mujoco" in med else None,
           "speedup_vs_batch": med["mujoco_batch"] / med[best],
           "torch_variants_s": {v: med[v] for v in cfg.variants},
           "compile_s": first, "runs_s": times}
    out["checks"] = _controller_checks(s, outputs, cfg)
    return out


def _controller_checks(s: _Setup, outputs: dict, cfg: BenchConfig) -> dict:
    """The MuJoCo paths' controllers against the torch path: robot-torque traces (float64)."""
    ref_key = "eager_float64" if "eager_float64" in outputs else next(v for v in cfg.variants if v.endswith("64"))
    ref = outputs[ref_key]
    tq = ref.record.motor_torque.detach().numpy()
    inside = ~ref.record.left_joint_range.numpy()
    checks: dict[str, object] = {"reference": ref_key, "trials_in_joint_range": int(inside.sum())}
    # the check trial: the paper's best match if present (hybrid, G = 2, 90 deg/s), else the first in range
    pick = next((b for b, t in enumerate(s.trials) if t.params.model == "hybrid" and t.velocity_deg_s == 90.0
                 and float(np.asarray(t.params.gain_length)) == 2.0 and inside[b]), int(np.argmax(inside)))
    checks["trial"] = {"index": pick, "model": s.trials[pick].params.model,
                       "gain": float(np.max(s.gains[pick])), "velocity_deg_s": s.trials[pick].velocity_deg_s}
    n = int(s.n_steps[pick])
    checks["torque_peak_nm"] = float(np.abs(tq[pick, :n]).max())
    if "mujoco" in outputs:
        a = outputs["mujoco"]["motor_torque"]
        checks["mujoco_vs_torch_trial_max_abs_nm"] = float(np.abs(a[pick] - tq[pick, :n]).max())
        errs = [np.abs(a[b] - tq[b, :len(a[b])]).max() for b in range(len(a)) if inside[b]]
        checks["mujoco_vs_torch_all_in_range_max_abs_nm"] = float(max(errs)) if errs else None
    bt = outputs["mujoco_batch"]["motor_torque"]
    errs = [np.abs(bt[b, :s.n_steps[b]] - tq[b, :s.n_steps[b]]).max() for b in range(len(s.trials)) if inside[b]]
    checks["mujoco_batch_vs_torch_all_in_range_max_abs_nm"] = float(max(errs)) if errs else None
    for v in cfg.variants:
        if v != ref_key and v in outputs:
            other = outputs[v].record.motor_torque.detach().double().numpy()
            full = np.where(inside[:, None], np.abs(other - tq), 0.0)
            diff = np.abs(other - tq)[inside]
            checks[f"{v}_vs_{ref_key}_max_abs_nm"] = float(diff.max()) if diff.size else None
            if diff.size:
                b, k = np.unravel_index(int(np.argmax(full)), full.shape)
                checks[f"{v}_vs_{ref_key}_where"] = {"trial": int(b), "velocity_deg_s": s.trials[b].velocity_deg_s,
                                                     "model": s.trials[b].params.model, "step": int(k),
                                                     "time_s": float(step_time_s(int(k), s.h))}
            checks[f"{v}_vs_{ref_key}_p99_abs_nm"] = float(np.quantile(diff, 0.99)) if diff.size else None
    return checks


# ----------------------------------------------------------------------------- throughput
def _stretch_controller(plant: ElbowPlant, trials: Sequence[Trial], protocol: StretchProtocol,
                        gains: torch.Tensor | None = None) -> StretchController:
    """Robot + equation reflex of ``trials`` (as run_stretch builds it); ``gains`` (B, R), if given,
    replaces the length and velocity gains (for gradients)."""
    traj = protocol_trajectory(protocol, tuple(t.velocity_deg_s for t in trials))
    robot = PositionController(traj, plant.timestep, protocol.robot)
    R = len(protocol.reflex.muscles)
    dt = plant.dtype
    stacked = {n: torch.stack([torch.as_tensor(getattr(t.params, n), dtype=dt).expand(R) for t in trials])
               for n in ReflexParams.GAINS + ReflexParams.THRESHOLDS}
    if gains is not None:  # two tensors: a compiled scan refuses aliased inputs
        stacked["gain_length"] = gains
        stacked["gain_velocity"] = gains.clone()
    params = ReflexParams(**stacked, model="batch")
    norms = derive_normalizers(plant, protocol.reflex.muscles, protocol.start_deg, protocol.end_deg)
    law = EquationReflex(params, norms, dtype=dt, device=plant.device)
    return StretchController(plant, robot, ReflexLoop(plant, law, protocol.reflex))


def _batch_trials(n: int) -> list[Trial]:
    """n stretches at 90 deg/s cycling through the sweep's 12 parameter sets."""
    sets = [spasticity_preset(m, g) for m in PAPER_MODELS for g in PAPER_GAINS]
    return [Trial(sets[i % len(sets)], 90.0, sets[i % len(sets)].model) for i in range(n)]


def throughput_steps(cfg: BenchConfig, batch: int) -> int:
    """Steps both simulators run at ``batch`` in the throughput section (the same on both sides):
    ``cfg.throughput_steps`` at small batch, fewer at large batch (``cfg.throughput_sim_steps``
    batch-steps), never fewer than ``cfg.throughput_min_steps``."""
    return int(min(cfg.throughput_steps, max(cfg.throughput_min_steps, cfg.throughput_sim_steps // batch)))


def bench_throughput(cfg: BenchConfig, plants: dict[torch.dtype, ElbowPlant]) -> dict:
    protocol = BENCH_PROTOCOL
    plant = plants[torch.float32]
    rows, compile_s = [], {}
    mj_model = MujocoElbow(plants[torch.float64].model, gravity=protocol.gravity).mj_model
    for B in cfg.throughput_batches:
        trials = _batch_trials(B)
        T = throughput_steps(cfg, B)
        ctl = _stretch_controller(plant, trials, protocol)
        state0 = plant.initial_state(clinical_deg_to_joint_rad(protocol.start_deg), 0.0, 0.0, batch_size=B)

        def torch_run():
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", LimitWarning)
                return rollout(plant, state0, controller=ctl, n_steps=T, compile="scan" if not cfg.quick else False,
                               record=("motor_torque",))

        _log(f"throughput: batch {B} ({T} steps on both simulators)")
        compile_s[B], _ = _timed(torch_run)
        s = _setup(trials, plants[torch.float64], protocol, steps=T)  # both sides run T steps
        batch_threads = sorted({cfg.threads, 1}, reverse=True)
        tt, tm, setup = [], {n: [] for n in batch_threads}, {n: [] for n in batch_threads}
        for _ in range(cfg.repeats):
            dt, _ = _timed(torch_run)
            tt.append(dt)
            for nth in batch_threads:
                setup_s, run_s, _ = _timed_batch(s, mj_model, nth, steps=T)
                tm[nth].append(run_s)
                setup[nth].append(setup_s)
        best_nth = min(batch_threads, key=lambda n: _median(tm[n]))
        torch_rate, mj_rate = B * T / _median(tt), B * T / _median(tm[best_nth])
        rows.append({"batch": B, "torch_steps": T, "mujoco_steps": T, "torch_steps_per_s": torch_rate,
                     "mujoco_steps_per_s": mj_rate, "mujoco_threads": best_nth, "ratio": torch_rate / mj_rate,
                     "mujoco_setup_s": _median(setup[best_nth]),
                     "mujoco_steps_per_s_by_threads": {n: B * T / _median(tm[n]) for n in batch_threads}})
    return {"rows": rows, "torch_variant": "compiled_float32" if not cfg.quick else "eager_float32",
            "record": ["motor_torque"], "compile_s": compile_s,
            "mujoco_setup": "mujoco.batch.Batch construction, bindings and first forward: timed apart (mujoco_setup_s)"}


# ----------------------------------------------------------------------------- gradients
def _backward_problem(plant: ElbowPlant, B: int, T: int, compile: bool | str, checkpoint_every: int | None,
                      hold_before_s: float = StretchProtocol.hold_before_s):
    """``forward(grad)``: the loss (mean squared robot torque over ``T`` steps of ``B`` 90 deg/s
    stretches, reflex gains 2) or, with ``grad``, its gradient w.r.t. the (B, R) length+velocity gains."""
    protocol = replace(BENCH_PROTOCOL, hold_before_s=hold_before_s)
    trials = _batch_trials(B)
    state0 = plant.initial_state(clinical_deg_to_joint_rad(protocol.start_deg), 0.0, 0.0, batch_size=B)
    init = torch.full((B, len(protocol.reflex.muscles)), 2.0, dtype=plant.dtype)

    def forward(grad: bool):
        gains = init.clone().requires_grad_(grad)
        ctl = _stretch_controller(plant, trials, protocol, gains)
        with torch.set_grad_enabled(grad), warnings.catch_warnings():
            warnings.simplefilter("ignore", LimitWarning)
            rec = rollout(plant, state0, controller=ctl, n_steps=T, compile=compile,
                          checkpoint_every=checkpoint_every if grad else None, record=("motor_torque",))
            loss = (rec.motor_torque ** 2).mean()
        if grad:
            loss.backward()
            return gains.grad
        return loss

    return forward


def bench_backward(cfg: BenchConfig, plants: dict[torch.dtype, ElbowPlant]) -> dict:
    out: dict[str, dict] = {}
    for v in cfg.backward_variants:
        compiled = _compile(v) if not cfg.quick else False
        fn = _backward_problem(plants[_dtype(v)], cfg.backward_batch, cfg.backward_steps, compiled, None,
                               cfg.backward_hold_before_s)
        _log(f"backward: first calls {v}")
        c_fwd, _ = _timed(lambda: fn(False))
        c_bwd, _ = _timed(lambda: fn(True))
        tf, tb = [], []
        for _ in range(cfg.repeats):
            dt, _ = _timed(lambda: fn(False))
            tf.append(dt)
            dt, grad = _timed(lambda: fn(True))
            tb.append(dt)
        out[v] = {"forward_s": _median(tf), "forward_backward_s": _median(tb), "ratio": _median(tb) / _median(tf),
                  "first_call_forward_s": c_fwd, "first_call_backward_s": c_bwd,
                  "grad_norm": float(grad.norm()), "grad": grad.tolist()}
    # the headline: the fastest gradient engine measured (the "aot" build pair: forward+backward over
    # its own plain build's forward), else the scan
    head = next((v for v in ("aot_float64", "compiled_float64", "compiled_float32", "eager_float64") if v in out),
                next(iter(out)))
    return {"ratio": out[head]["ratio"], "variant": head, "batch": cfg.backward_batch, "steps": cfg.backward_steps,
            "hold_before_s": cfg.backward_hold_before_s,
            "loss": "mean squared robot torque", "wrt": "reflex length and velocity gains (B, R)", "variants": out}


# ----------------------------------------------------------------------------- memory
def _peak_rss_child(spec: dict) -> dict:
    """Run in a subprocess: warm up, reset the peak RSS, run one forward+backward, report the peak."""
    torch.set_num_threads(spec["threads"])
    plant = ElbowPlant(gravity=False, dtype=getattr(torch, spec["dtype"]))
    fn = _backward_problem(plant, spec["batch"], spec["steps"], spec["compile"], spec["checkpoint_every"])
    fn(True)  # warm-up (compiles)
    gc.collect()

    method = "VmHWM after reset" if reset_peak_rss() else "VmHWM (not reset: includes the warm-up)"
    base = status_kb("VmRSS")
    fn(True)
    peak = status_kb("VmHWM")
    return {"peak_mb": peak / 1024, "baseline_mb": base / 1024, "delta_mb": (peak - base) / 1024, "method": method}


def bench_memory(cfg: BenchConfig) -> dict:
    res = {}
    for key, ck in (("no_checkpoint", None), ("checkpoint", cfg.checkpoint_every)):
        spec = {"threads": cfg.threads, "dtype": "float64", "batch": cfg.memory_batch, "steps": cfg.memory_steps,
                "compile": "scan" if cfg.memory_mode == "compiled" else False, "checkpoint_every": ck}
        _log(f"memory: {key} ({cfg.memory_mode})")
        code = ("import json, sys; from validate.bench import _peak_rss_child; "
                f"print('RESULT ' + json.dumps(_peak_rss_child(json.loads({json.dumps(json.dumps(spec))}))))")
        env = dict(os.environ, PYTHONWARNINGS="ignore")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                              cwd=str(Path(__file__).resolve().parents[1]))
        line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
        if proc.returncode != 0 or line is None:
            raise RuntimeError(f"memory subprocess failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        res[key] = json.loads(line[7:])
    return {"no_checkpoint_mb": res["no_checkpoint"]["delta_mb"], "checkpoint_mb": res["checkpoint"]["delta_mb"],
            "checkpoint_every": cfg.checkpoint_every, "batch": cfg.memory_batch, "steps": cfg.memory_steps,
            "mode": f"{cfg.memory_mode} float64", "details": res,
            "ratio": res["no_checkpoint"]["delta_mb"] / max(res["checkpoint"]["delta_mb"], 1e-9)}


# ----------------------------------------------------------------------------- end to end (the CLI)
def _cli_run(argv: Sequence[str], cache_dir: Path, threads: int) -> dict:
    """``torchelbow ARGV`` in a fresh subprocess with the compile cache in ``cache_dir``; returns
    its wall time (process start to exit) and the tail of its output."""
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(cache_dir), OMP_NUM_THREADS=str(threads),
               PYTHONWARNINGS="ignore")
    code = "import sys; from torchelbow.app.cli import main; sys.exit(main(sys.argv[1:]))"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"torchelbow {' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return {"wall_s": wall, "argv": list(argv), "output_tail": (proc.stdout + proc.stderr)[-600:]}


def bench_end_to_end(cfg: BenchConfig, work: Path) -> dict:
    """``torchelbow paper`` as a user runs it, each run a fresh process: first with an empty
    compile cache (cold), then again with the cache the first run left (warm); and the same job
    on the MuJoCo backend (``--backend mujoco``, trials stepped by MuJoCo, controllers in torch)."""
    cache = work / "compile_cache"
    velocities = ",".join(f"{v:g}" for v in cfg.end_to_end_velocities)
    base = ["paper", "--velocities", velocities]
    _log("end to end: torchelbow paper, empty cache")
    cold = _cli_run([*base, "--out", str(work / "paper_cold")], cache, cfg.threads)
    _log("end to end: torchelbow paper, warm cache")
    warm = _cli_run([*base, "--out", str(work / "paper_warm")], cache, cfg.threads)
    _log("end to end: torchelbow paper --compile step, empty cache")
    step_cache = work / "compile_cache_step"
    step_cold = _cli_run([*base, "--compile", "step", "--out", str(work / "paper_step_cold")], step_cache, cfg.threads)
    _log("end to end: torchelbow paper --compile step, warm cache")
    step_warm = _cli_run([*base, "--compile", "step", "--out", str(work / "paper_step_warm")], step_cache, cfg.threads)
    aot_runs = {}
    if cfg.end_to_end_aot:
        aot_cache = work / "compile_cache_aot"
        for run in ("aot_cold", "aot_warm"):
            _log(f"end to end: torchelbow paper --compile aot, {'empty' if run == 'aot_cold' else 'warm'} cache")
            aot_runs[run] = _cli_run([*base, "--compile", "aot", "--out", str(work / f"paper_{run}")], aot_cache,
                                     cfg.threads)
    _log("end to end: torchelbow paper --backend mujoco")
    mj = _cli_run([*base, "--backend", "mujoco", "--out", str(work / "paper_mujoco")], work / "cache_mujoco",
                  cfg.threads)
    return {"paper_cold_s": cold["wall_s"], "paper_warm_s": warm["wall_s"], "mujoco_sequential_s": mj["wall_s"],
            "paper_step_cold_s": step_cold["wall_s"], "paper_step_warm_s": step_warm["wall_s"],
            **{f"paper_{run}_s": x["wall_s"] for run, x in aot_runs.items()},
            "velocities": list(cfg.end_to_end_velocities),
            "runs": {"cold": cold, "warm": warm, "step_cold": step_cold, "step_warm": step_warm, **aot_runs,
                     "mujoco": mj},
            "note": "wall time of the CLI in a fresh subprocess (imports, simulation, analysis, outputs); cold = "
                    "an empty TORCHINDUCTOR_CACHE_DIR, warm = the cache the cold run left"}


def bench_fit(cfg: BenchConfig, work: Path) -> dict:
    """The fits users run: the McPherson fit through the CLI (cold and warm cache, fresh
    processes), and the 18-parameter, 9-velocity fit of ``validate.fit_bench --cases many`` against
    CMA-ES, over ``cfg.fit_seeds`` seeds (median and spread)."""
    cache = work / "fit_cache"
    ref = Path(__file__).resolve().parents[1] / "assets" / "mcpherson2019_reflex_torque.csv"
    argv = ["fit", "--reference", str(ref), "--velocity", "90", "--model", "hybrid", "--no-progress"]
    _log("fit: McPherson, empty cache")
    cold = _cli_run([*argv, "--out", str(work / "fit_cold")], cache, cfg.threads)
    _log("fit: McPherson, warm cache")
    warm = _cli_run([*argv, "--out", str(work / "fit_warm")], cache, cfg.threads)
    out: dict[str, object] = {"mcpherson_cold_s": cold["wall_s"], "mcpherson_warm_s": warm["wall_s"],
                              "mcpherson_runs": {"cold": cold, "warm": warm}}
    runs = []
    for seed in cfg.fit_seeds:
        _log(f"fit: 18 parameters, seed {seed}")
        path = work / f"many_{seed}.json"
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(cache), PYTHONWARNINGS="ignore")
        cmd = [sys.executable, "-m", "validate.fit_bench", "--cases", "many", "--seed", str(seed),
               "--budget", "time", "--cma-time-factor", repr(cfg.cma_time_factor), "--json", str(path)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(Path(__file__).resolve().parents[1]))
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        row = json.loads(path.read_text())[0]
        g, c = row["gradient"], row["cma"]
        runs.append({"seed": seed, "process_wall_s": time.perf_counter() - t0, "gradient_wall_s": g["wall_s"],
                     "gradient_rmse_nm": g["rmse_nm"], "cma_wall_s": c["wall_s"],
                     "cma_rmse_nm": c["rmse_at_gradient_wall_nm"], "cma_final_rmse_nm": c["rmse_nm"],
                     "cma_s_to_same_rmse": c["s_to_gradient_rmse"]})
    if runs:
        def stat(key):
            xs = [r[key] for r in runs if r[key] is not None]
            return {"median": _median(xs), "min": min(xs), "max": max(xs)} if xs else None
        first, again = _first_and_again(runs)
        out.update({"many_s": stat("gradient_wall_s")["median"], "many_first_s": first, "many_again_s": again,
                    "many_rmse_nm": stat("gradient_rmse_nm")["median"],
                    "cma_many_s_to_same_rmse": (stat("cma_s_to_same_rmse") or {}).get("median"),
                    "many_spread": {k: stat(k) for k in ("gradient_wall_s", "gradient_rmse_nm", "cma_rmse_nm",
                                                         "cma_s_to_same_rmse")},
                    "many_runs": runs,
                    "cma_time_factor": cfg.cma_time_factor,
                    "cma_budget": f"CMA-ES gets {cfg.cma_time_factor:g} x the gradient fit's wall time; cma_rmse_nm "
                                  "is its RMSE at the gradient fit's wall time, cma_final_rmse_nm at the end of its "
                                  "budget; cma_s_to_same_rmse is None when it does not reach the gradient fit's RMSE "
                                  "within its budget"})
    return out


# ----------------------------------------------------------------------------- driver
#: the parts of the benchmark, in the order they run (``--only`` picks some)
SECTIONS = ("paper_sweep", "throughput", "backward_ratio", "memory", "end_to_end", "fit")
#: ``--quick`` runs these unless ``--only`` says otherwise (``fit`` runs full CLI fits: not a smoke test)
QUICK_SECTIONS = ("paper_sweep", "throughput", "backward_ratio", "memory", "end_to_end")


def run_bench(cfg: BenchConfig = DEFAULT, sections: Sequence[str] = SECTIONS, work_dir: Path | None = None,
              on_section: Callable[[dict], None] | None = None) -> dict:
    """Run the benchmark (``sections``: a subset of :data:`SECTIONS`); returns the JSON-ready result.
    ``work_dir``: where the CLI runs of ``end_to_end``/``fit`` write (default a temporary folder);
    ``on_section(result so far)`` after each section (the CLI writes the JSON there, so that a
    long run keeps what it measured if a later section fails)."""
    report = on_section or (lambda r: None)
    unknown = [x for x in sections if x not in SECTIONS]
    if unknown:
        raise ValueError(f"unknown benchmark section(s) {unknown}; choose from {list(SECTIONS)}")
    torch.set_num_threads(cfg.threads)
    with tempfile.TemporaryDirectory(prefix="torchelbow_bench_") as tmp:
        work = Path(work_dir) if work_dir is not None else Path(tmp)
        with _own_compile_cache(work / "compile_cache_in_process"):
            result = _run_sections(cfg, sections, work, report)
    return result


@contextlib.contextmanager
def _own_compile_cache(folder: Path):
    """``TORCHINDUCTOR_CACHE_DIR`` set to ``folder`` for the run unless the caller set it, so that the
    first calls the tables report are builds, not loads of an earlier run's (restored on exit)."""
    if os.environ.get("TORCHINDUCTOR_CACHE_DIR"):
        yield
        return
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(folder)
    try:
        yield
    finally:
        os.environ.pop("TORCHINDUCTOR_CACHE_DIR", None)


def _run_sections(cfg: BenchConfig, sections: Sequence[str], work: Path, report: Callable[[dict], None]) -> dict:
    t_start = time.perf_counter()
    result: dict[str, object] = {"config": asdict(cfg), "environment": _environment(cfg), "load_start": _load(),
                                 "sections": list(sections)}
    plants = {dt: ElbowPlant(gravity=False, dtype=dt) for dt in (torch.float64, torch.float32)}
    if "paper_sweep" in sections:
        result["paper_sweep"] = bench_paper_sweep(cfg, plants)
        report(result)
    if "throughput" in sections:
        tp = bench_throughput(cfg, plants)
        result["throughput"] = tp["rows"]
        result["throughput_info"] = {k: v for k, v in tp.items() if k != "rows"}
        report(result)
    if "backward_ratio" in sections:
        bw = bench_backward(cfg, plants)
        result["backward_ratio"] = bw["ratio"]
        result["backward"] = bw
        report(result)
    if "memory" in sections:
        result["memory"] = bench_memory(cfg)
        report(result)
    if "end_to_end" in sections:
        result["end_to_end"] = bench_end_to_end(cfg, work / "end_to_end")
        report(result)
    if "fit" in sections:
        result["fit"] = bench_fit(cfg, work / "fit")
        report(result)
    result["load_end"] = _load()
    result["wall_s"] = time.perf_counter() - t_start
    result["targets"] = _targets(result)
    return result


def _targets(r: dict) -> dict:
    out = {}
    ps = r.get("paper_sweep")
    if ps:
        if ps.get("speedup") is not None:
            out["paper_sweep_vs_mujoco >= 20x"] = ps["speedup"] >= TARGETS["speedup"]
        out["paper_sweep_vs_mujoco_batch >= 10x"] = ps["speedup_vs_batch"] >= TARGETS["speedup_vs_batch"]
    tp = r.get("throughput")
    if tp:
        big = max(tp, key=lambda x: x["batch"])
        best = max(tp, key=lambda x: x["torch_steps_per_s"])
        out[">= 1e7 steps/s at large batch"] = best["torch_steps_per_s"] >= TARGETS["steps_per_s"]
        out[">= 50x MuJoCo batch at large batch"] = big["ratio"] >= TARGETS["throughput_vs_batch"]
    if "backward_ratio" in r:
        out["forward+backward <= 3x forward"] = r["backward_ratio"] <= TARGETS["backward_ratio"]
    e2e = r.get("end_to_end")
    if e2e:
        out["paper cold <= 10 s"] = e2e["paper_cold_s"] <= TARGETS["paper_cold_s"]
        out["paper warm <= 5 s"] = e2e["paper_warm_s"] <= TARGETS["paper_warm_s"]
        if "paper_aot_warm_s" in e2e:
            out["paper --compile aot again <= 5 s"] = e2e["paper_aot_warm_s"] <= TARGETS["paper_warm_s"]
    fit = r.get("fit")
    if fit:
        out["McPherson fit cold <= 20 s"] = fit["mcpherson_cold_s"] <= TARGETS["mcpherson_cold_s"]
        out["McPherson fit warm <= 10 s"] = fit["mcpherson_warm_s"] <= TARGETS["mcpherson_warm_s"]
        if fit.get("many_s") is not None:
            first, again = _first_and_again(fit["many_runs"])
            out["18-parameter fit first run <= 60 s"] = first <= TARGETS["many_s"]
            if again is not None:
                out["18-parameter fit again <= 60 s"] = again <= TARGETS["many_s"]
            out["18-parameter fit >= 5x less wall than CMA-ES"] = _five_times_less_than_cma(fit)
    return out


def _first_and_again(runs: list[dict]) -> tuple[float, float | None]:
    """The 18-parameter fit's first run (the first seed's: it makes the builds, the cache holding only
    the McPherson runs') and the slowest of the later ones (None with one seed), wall seconds."""
    return runs[0]["gradient_wall_s"], max((r["gradient_wall_s"] for r in runs[1:]), default=None)


def _five_times_less_than_cma(fit: dict) -> bool | None:
    """Per seed: CMA-ES first reached the gradient fit's RMSE no sooner than 5x (the goal's ratio)
    the gradient fit's wall time, or never within a budget of ≥ 5x. ``None`` (undecided) when
    CMA-ES's budget was shorter than 5x and it did not reach that RMSE within it."""
    ratio, factor = TARGETS["cma_time_ratio"], fit.get("cma_time_factor", 1.0)  # (older JSON: 1x)
    decisions = []
    for run in fit["many_runs"]:
        to_same = run["cma_s_to_same_rmse"]
        if to_same is not None:
            decisions.append(to_same >= ratio * run["gradient_wall_s"])
        else:
            decisions.append(True if factor >= ratio else None)
    return False if False in decisions else (None if None in decisions else True)


def _verdict(value: bool | None, met: str, not_met: str) -> str:
    return met if value else ("undecided" if value is None else not_met)


def _fmt(x, unit="", digits=3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}{unit}"
    return f"{x}{unit}"


def format_table(r: dict) -> str:
    lines = []
    env = r["environment"]
    lines.append(f"torchelbow benchmark: {env['cpu']} ({env['cpu_count']} cores, {env['threads']} threads), "
                 f"torch {env['torch']}, mujoco {env['mujoco']}; load {r['load_start'].get('load_1m', float('nan')):.2f}"
                 f" -> {r['load_end'].get('load_1m', float('nan')):.2f}; wall {r['wall_s']:.0f} s")
    ps = r.get("paper_sweep")
    if ps:
        v0 = next(iter(ps["torch_variants_s"]))
        lines.append("")
        lines.append(f"paper sweep: {ps['n_trials']} stretches, {ps['steps']} steps of 2 ms (batch), "
                     f"{ps['trial_steps_total']} trial-steps (sequential); median of {len(ps['runs_s'][v0])}")
        lines.append(f"  {'path':34s} {'wall s':>9s} {'vs (a)':>8s} {'vs (b)':>8s}")
        a, b = ps.get("mujoco_s"), ps["mujoco_batch_s"]
        rows = [("(a) MuJoCo sequential + Python ctl", a)]
        rows += [(f"(b) MuJoCo batch + numpy ctl, {n} thr", t) for n, t in ps["mujoco_batch_s_by_threads"].items()]
        rows += [(f"torch {_label(v)}", t) for v, t in ps["torch_variants_s"].items()]
        for name, t in rows:
            lines.append(f"  {name:34s} {_fmt(t, '', 4):>9s} {_fmt(a / t if a else None, 'x'):>8s} {_fmt(b / t, 'x'):>8s}")
        lines.append(f"  best torch: {ps['torch_variant']} -> speedup {_fmt(ps['speedup'], 'x')} vs (a), "
                     f"{_fmt(ps['speedup_vs_batch'], 'x')} vs (b); compile (first call): "
                     + (", ".join(f"{k} {v:.0f} s" for k, v in ps["compile_s"].items()) or "-")
                     + f"; (b) setup (Batch construction + first forward, not in its time) "
                     f"{_fmt(ps.get('mujoco_batch_setup_s'), ' s')}")
        c = ps["checks"]
        lines.append(f"  controller check (robot torque, trial {c['trial']['model']} G={c['trial']['gain']:g} "
                     f"{c['trial']['velocity_deg_s']:g} deg/s, peak {c['torque_peak_nm']:.3g} N·m): "
                     f"(a)-torch {_fmt(c.get('mujoco_vs_torch_trial_max_abs_nm'), ' N·m')}; over the "
                     f"{c['trials_in_joint_range']} trials in the joint range: (a)-torch "
                     f"{_fmt(c.get('mujoco_vs_torch_all_in_range_max_abs_nm'), ' N·m')}, (b)-torch "
                     f"{_fmt(c.get('mujoco_batch_vs_torch_all_in_range_max_abs_nm'), ' N·m')}")
        for v in ps["torch_variants_s"]:
            key = f"{v}_vs_{c['reference']}_max_abs_nm"
            if key in c:
                where = c.get(f"{v}_vs_{c['reference']}_where", {})
                lines.append(f"  trace check {v} vs {c['reference']}: robot torque max |diff| {_fmt(c[key], ' N·m')}"
                             f" (p99 {_fmt(c.get(key.replace('max', 'p99')), ' N·m')}"
                             + (f"; max at {where['velocity_deg_s']:g} deg/s, t = {where['time_s']:.3f} s"
                                if where else "") + ")")
    tp = r.get("throughput")
    if tp:
        lines.append("")
        lines.append(f"throughput (90 deg/s stretch, rollout-steps/s; torch {r['throughput_info']['torch_variant']}, "
                     "motor torque recorded; MuJoCo path (b))")
        lines.append(f"  {'batch':>7s} {'torch':>10s} {'MuJoCo':>10s} {'ratio':>7s}")
        for row in tp:
            lines.append(f"  {row['batch']:7d} {row['torch_steps_per_s']:10.3g} {row['mujoco_steps_per_s']:10.3g} "
                         f"{row['ratio']:7.3g}")
    bw = r.get("backward")
    if bw:
        lines.append("")
        lines.append(f"forward+backward / forward (batch {bw['batch']}, {bw['steps']} steps, {bw['loss']}, "
                     f"grad to {bw['wrt']})")
        for v, x in bw["variants"].items():
            lines.append(f"  {_label(v):22s} forward {x['forward_s']:.3g} s, forward+backward {x['forward_backward_s']:.3g} s,"
                         f" ratio {x['ratio']:.2f} (first calls {x['first_call_forward_s']:.0f} s / "
                         f"{x['first_call_backward_s']:.0f} s)")
    e2e = r.get("end_to_end")
    if e2e:
        lines.append("")
        lines.append(f"end to end (torchelbow paper, {len(e2e['velocities'])} velocities, fresh processes): "
                     f"cold (empty cache) {e2e['paper_cold_s']:.1f} s, warm {e2e['paper_warm_s']:.1f} s, "
                     f"--compile step cold {e2e['paper_step_cold_s']:.1f} s, warm {e2e['paper_step_warm_s']:.1f} s, "
                     + (f"--compile aot cold {e2e['paper_aot_cold_s']:.1f} s, warm {e2e['paper_aot_warm_s']:.1f} s, "
                        if "paper_aot_cold_s" in e2e else "") +
                     f"--backend mujoco {e2e['mujoco_sequential_s']:.1f} s")
    fit = r.get("fit")
    if fit:
        lines.append("")
        lines.append(f"fits: McPherson (torchelbow fit, 90 deg/s hybrid, CLI defaults) cold {fit['mcpherson_cold_s']:.1f} s,"
                     f" warm {fit['mcpherson_warm_s']:.1f} s")
        if fit.get("many_s") is not None:
            sp = fit["many_spread"]
            rng = lambda k, u: (f"{sp[k]['median']:.3g}{u} [{sp[k]['min']:.3g}, {sp[k]['max']:.3g}]"  # noqa: E731
                                if sp.get(k) else "-")
            lines.append(f"  18 parameters, 9 velocities, seeds {[x['seed'] for x in fit['many_runs']]} (median [min, max]):"
                         f" L-BFGS {rng('gradient_wall_s', ' s')}, RMSE {rng('gradient_rmse_nm', ' N·m')}; CMA-ES in the "
                         f"same time RMSE {rng('cma_rmse_nm', ' N·m')}, time to the same RMSE {rng('cma_s_to_same_rmse', ' s')}")
    mem = r.get("memory")
    if mem:
        lines.append("")
        lines.append(f"peak memory of one forward+backward ({mem['mode']}, batch {mem['batch']}, {mem['steps']} steps): "
                     f"{mem['no_checkpoint_mb']:.0f} MB without checkpointing, {mem['checkpoint_mb']:.0f} MB with "
                     f"checkpoint_every={mem['checkpoint_every']} ({mem['ratio']:.1f}x less)")
    if r.get("targets"):
        lines.append("")
        lines.append("targets: " + "; ".join(f"{k}: {_verdict(v, 'met', 'NOT met')}" for k, v in r["targets"].items()))
    return "\n".join(lines)


def markdown_tables(r: dict) -> str:
    """The README's benchmark tables (markdown) from one result of :func:`run_bench`."""
    env = r["environment"]
    command = r.get("command", "python -m validate bench")  # the run's own command line (recorded by the CLI)
    out = [f"Measured by `{command}` on {env['cpu']} "
           f"({env['cpu_count']} cores, {env['threads']} threads), torch {env['torch']}, mujoco {env['mujoco']}; "
           f"load {r['load_start'].get('load_1m', float('nan')):.1f} → {r['load_end'].get('load_1m', float('nan')):.1f}.", ""]
    ps = r.get("paper_sweep")
    if ps:
        a, b = ps.get("mujoco_s"), ps["mujoco_batch_s"]
        out += [f"| paper sweep ({ps['n_trials']} stretches, {ps['steps']} steps) | wall s | vs (a) | vs (b) | first call s |",
                "|---|---|---|---|---|"]
        if a:
            out.append(f"| (a) MuJoCo sequential, Python controllers | {a:.3g} | 1× | {b / a:.2g}× | – |")
        out.append(f"| (b) `mujoco.batch.Batch`, {ps['mujoco_batch_threads']} thread(s), numpy controllers | {b:.3g} | "
                   f"{_fmt(a / b if a else None, '×')} | 1× | setup {ps.get('mujoco_batch_setup_s', float('nan')):.2g} (not timed) |")
        for v, t in ps["torch_variants_s"].items():
            name = f"torch {_label(v)}"
            if v == ps["torch_variant"]:
                name = f"**{name}**"
            first = ps["compile_s"].get(v)
            out.append(f"| {name} | {t:.3g} | {_fmt(a / t if a else None, '×')} | {b / t:.3g}× | "
                       f"{_fmt(first, '', 3) if first is not None else '–'} |")
        c = ps["checks"]
        out += ["", f"Robot-torque traces over the {c['trials_in_joint_range']} trials in the joint range: (a) vs torch "
                f"float64 {_fmt(c.get('mujoco_vs_torch_all_in_range_max_abs_nm'), ' N·m')}, (b) vs torch float64 "
                f"{_fmt(c.get('mujoco_batch_vs_torch_all_in_range_max_abs_nm'), ' N·m')}."]
        for v in ps["torch_variants_s"]:
            key = f"{v}_vs_{c['reference']}_max_abs_nm"
            if key in c and v.endswith("float32"):
                w = c.get(f"{v}_vs_{c['reference']}_where") or {}
                out.append(f"{v} vs {c['reference']}: max {_fmt(c[key], ' N·m')} (at {w.get('velocity_deg_s', float('nan')):g} "
                           f"°/s, t = {w.get('time_s', float('nan')):.3f} s), p99 {_fmt(c.get(key.replace('max', 'p99')), ' N·m')}.")
    tp = r.get("throughput")
    if tp:
        out += ["", "| batch | steps (both) | torch steps/s | MuJoCo (b) steps/s | ratio | (b) setup s |", "|---|---|---|---|---|---|"]
        for row in tp:
            out.append(f"| {row['batch']} | {row['torch_steps']} | {row['torch_steps_per_s']:.3g} | "
                       f"{row['mujoco_steps_per_s']:.3g} | {row['ratio']:.3g} | {row.get('mujoco_setup_s', float('nan')):.2g} |")
        info = r.get("throughput_info", {})
        if info.get("compile_s"):
            out.append("")
            out.append("Throughput first calls (compilation), s: " +
                       ", ".join(f"batch {k}: {v:.0f}" for k, v in info["compile_s"].items()) + ".")
    bw = r.get("backward")
    if bw:
        out += ["", f"| forward+backward / forward (batch {bw['batch']}, {bw['steps']} steps) | forward s | fwd+bwd s | "
                "ratio | first calls s (fwd / fwd+bwd) |", "|---|---|---|---|---|"]
        for v, x in bw["variants"].items():
            out.append(f"| {_label(v)} | {x['forward_s']:.3g} | {x['forward_backward_s']:.3g} | {x['ratio']:.2f} | "
                       f"{x['first_call_forward_s']:.0f} / {x['first_call_backward_s']:.0f} |")
    mem = r.get("memory")
    if mem:
        out += ["", f"Backward memory ({mem['mode']}, batch {mem['batch']}, {mem['steps']} steps): "
                f"{mem['no_checkpoint_mb']:.0f} MB without, {mem['checkpoint_mb']:.0f} MB with checkpoint_every="
                f"{mem['checkpoint_every']}."]
    e2e, fit = r.get("end_to_end"), r.get("fit")
    if e2e or fit:
        out += ["", "| job (fresh process) | first run (empty cache) s | again s | goal |", "|---|---|---|---|"]
        if e2e:
            out.append(f"| `torchelbow paper` | {e2e['paper_cold_s']:.1f} | {e2e['paper_warm_s']:.1f} | ≤ 10 / ≤ 5 |")
            out.append(f"| `torchelbow paper --compile step` | {e2e['paper_step_cold_s']:.1f} | "
                       f"{e2e['paper_step_warm_s']:.1f} | ≤ 10 / ≤ 5 |")
            if "paper_aot_cold_s" in e2e:
                out.append(f"| `torchelbow paper --compile aot` | {e2e['paper_aot_cold_s']:.1f} | "
                           f"{e2e['paper_aot_warm_s']:.1f} | ≤ 10 / ≤ 5 |")
            out.append(f"| `torchelbow paper --backend mujoco` | {e2e['mujoco_sequential_s']:.1f} | – | – |")
        if fit:
            out.append(f"| `torchelbow fit` McPherson 90 °/s, 4 restarts | {fit['mcpherson_cold_s']:.1f} | "
                       f"{fit['mcpherson_warm_s']:.1f} | ≤ 20 / ≤ 10 |")
            if fit.get("many_s") is not None:
                sp = fit["many_spread"]
                cma = sp.get("cma_s_to_same_rmse")
                factor = fit.get("cma_time_factor", 1.0)
                cma_text = f"{cma['median']:.0f} s" if cma else f"not reached in {factor:g}× the time"
                runs = fit["many_runs"]
                same = ", ".join("no generation done" if not math.isfinite(x["cma_rmse_nm"]) else f"{x['cma_rmse_nm']:.3g} N·m"
                                 for x in runs)
                again = ", ".join(f"{x['gradient_wall_s']:.1f}" for x in runs[1:]) or "–"
                rmses = ", ".join(f"{x['gradient_rmse_nm']:.3g}" for x in runs)
                out.append(f"| 18-parameter fit (`fit_bench --cases many`), seeds {[x['seed'] for x in runs]}: RMSE "
                           f"{rmses} N·m; CMA-ES in the same "
                           f"time: {same}; to the same RMSE: {cma_text} | {runs[0]['gradient_wall_s']:.1f} | {again} | "
                           "≤ 60, ≥ 5× less than CMA-ES |")
    if r.get("targets"):
        out += ["", "Targets: " + "; ".join(f"{k}: {_verdict(v, 'met', '**not met**')}" for k, v in r["targets"].items())
                + "."]
    return "\n".join(out)


def _config_from_args(args: argparse.Namespace) -> BenchConfig:
    cfg = QUICK if args.quick else DEFAULT
    changes = {}
    if args.repeats is not None:
        changes["repeats"] = args.repeats
    if args.threads is not None:
        changes["threads"] = args.threads
    if args.batches:
        changes["throughput_batches"] = tuple(int(x) for x in args.batches.split(","))
    if args.velocities:
        changes["velocities"] = tuple(float(x) for x in args.velocities.split(","))
    if args.variants:
        changes["variants"] = tuple(args.variants.split(","))
    if args.no_mujoco_sequential:
        changes["mujoco_sequential"] = False
    if args.memory_mode:
        changes["memory_mode"] = args.memory_mode
    if args.fit_seeds:
        changes["fit_seeds"] = () if args.fit_seeds == "none" else tuple(int(x) for x in args.fit_seeds.split(","))
    if args.cma_time_factor is not None:
        if not args.cma_time_factor > 0:
            raise SystemExit(f"--cma-time-factor must be > 0, got {args.cma_time_factor}")
        changes["cma_time_factor"] = args.cma_time_factor
    return replace(cfg, **changes)


def _cli(args: argparse.Namespace) -> int:
    cfg = _config_from_args(args)
    default = QUICK_SECTIONS if args.quick else SECTIONS
    sections = tuple(x.strip() for x in args.only.split(",") if x.strip()) if args.only else default
    unknown = [x for x in sections if x not in SECTIONS]
    if unknown or not sections:
        print(f"validate bench: error: --only: unknown section(s) {unknown}; choose from {','.join(SECTIONS)}",
              file=sys.stderr)
        return 2
    command = "python -m validate " + shlex.join(getattr(args, "argv", ["bench"]))
    partial = (lambda r: write_json(args.json, {**r, "command": command, "partial": True})) if args.json else None
    result = {**run_bench(cfg, sections, on_section=partial), "command": command}
    print(format_table(result))
    if args.json:
        print(f"wrote {write_json(args.json, result)}")
    if args.markdown == "-":
        print(markdown_tables(result))
    elif args.markdown:
        Path(args.markdown).write_text(markdown_tables(result) + "\n", encoding="utf-8")
        print(f"wrote {args.markdown}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench`` subcommand to ``python -m validate``."""
    p = subparsers.add_parser("bench", help="benchmark: torch vs MuJoCo (paper sweep, throughput, gradients, memory)",
                              description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", metavar="PATH", help="write the result as JSON to PATH")
    p.add_argument("--markdown", metavar="PATH", help="write the README tables (markdown) to PATH ('-': print them)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (the smoke test): 2 trials, one compiled variant, the rest eager")
    p.add_argument("--repeats", type=int, help="runs per figure, median reported (default 3; quick 1)")
    p.add_argument("--threads", type=int, help="torch threads and MuJoCo batch threads (default: all cores)")
    p.add_argument("--batches", help="throughput batch sizes, comma-separated (default 1,32,512,4096,16384)")
    p.add_argument("--velocities", help="paper sweep velocities in deg/s, comma-separated (default 10,...,90)")
    p.add_argument("--variants", help=f"torch variants of the paper sweep (default {','.join(TORCH_VARIANTS)})")
    p.add_argument("--no-mujoco-sequential", action="store_true", help="skip MuJoCo path (a) (the slowest)")
    p.add_argument("--memory-mode", choices=("compiled", "eager"), help="rollout mode of the memory measurement")
    p.add_argument("--only", help=f"comma-separated sections to run (default all): {','.join(SECTIONS)}")
    p.add_argument("--cma-time-factor", type=float, default=None,
                   help="fit: CMA-ES's time budget over the gradient fit's wall time (default 5: decides the 5x goal)")
    p.add_argument("--fit-seeds", help="seeds of the 18-parameter fit comparison, comma-separated (default 0,1,2; none: only the McPherson fits)")
    p.set_defaults(func=_cli)


if __name__ == "__main__":  # pragma: no cover
    from .__main__ import main

    sys.exit(main(["bench", *sys.argv[1:]]))
