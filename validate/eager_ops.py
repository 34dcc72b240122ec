"""Eager per-step cost: torch calls and µs per step of the path geometry, the plant step and a
closed-loop step of the paper sweep.

``python -m validate.eager_ops`` measures, for the current code, eager, under ``torch.no_grad()``:

* ``paths``: one :meth:`~torchelbow.sim.paths.MusclePaths.forward_t` (E1) at ``batch`` joint angles;
* ``plant_step``: one :meth:`~torchelbow.sim.plant.ElbowPlant.observe` + ``advance`` (E1–E4);
* ``closed_loop_step``: one step of ``run_stretch(paper_trials(), StretchProtocol.published())``
  (the ``torchelbow paper`` sweep, 144 trials): plant + robot + reflex loop + the rollout's monitor.
  Timed between the rollout's progress calls (every 100 steps), so the set-up is not counted; the
  run is stopped after ``--steps`` steps.

Two op counts per step: ``torch_calls``, Python-level torch calls (functions, tensor methods,
operators and views such as ``.T``, counted by a ``TorchFunctionMode``; reads of metadata such as
``.shape`` are not counted; each call costs the ~µs of Python → C++ dispatch that makes a
small-tensor eager step overhead-bound) and ``aten_ops``, the ATen kernels they launch
(a ``TorchDispatchMode``). Times are medians over ``--repeats`` samples (the machine may be
shared: the spread is printed beside the median).

The step is overhead-bound at the sweep's batch (tensors (S, B) with S ≤ 6 spans, B = 144):
its time follows the number of calls far more than their size.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

from torchelbow.conventions import clinical_deg_to_joint_rad
from torchelbow.experiment.protocol import StretchProtocol, paper_trials, run_stretch
from torchelbow.sim.plant import ElbowPlant

__all__ = ["OpCount", "count_ops", "sample_us", "paths_fn", "plant_step_fn", "closed_loop_step",
           "closed_loop_ops", "measure", "main"]


class _DispatchCounter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.n += 1
        return func(*args, **(kwargs or {}))


#: tensor attributes whose reads are metadata lookups, not ops (not counted as torch calls)
METADATA_ATTRIBUTES = frozenset({"shape", "ndim", "dtype", "device", "requires_grad", "_version", "is_cuda",
                                 "layout", "grad_fn", "is_leaf", "names"})


def _is_metadata_read(func) -> bool:
    return getattr(func, "__name__", None) == "__get__" and \
        getattr(getattr(func, "__self__", None), "__name__", None) in METADATA_ATTRIBUTES


class _FunctionCounter(TorchFunctionMode):
    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if not _is_metadata_read(func):
            self.n += 1
        return func(*args, **(kwargs or {}))


@dataclass(frozen=True)
class OpCount:
    """Calls per step: Python-level torch calls and the ATen ops they dispatch."""

    torch_calls: float
    aten_ops: float


def count_ops(fn: Callable[[], object], calls: int = 3) -> OpCount:
    """Torch calls and ATen ops of one ``fn()`` (averaged over ``calls`` calls, after one warm-up)."""
    fn()
    with _FunctionCounter() as f, _DispatchCounter() as d:
        for _ in range(calls):
            fn()
    return OpCount(f.n / calls, d.n / calls)


def sample_us(fn: Callable[[], object], n: int) -> float:
    """µs per call of ``fn`` over ``n`` back-to-back calls."""
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def _angles(plant: ElbowPlant, batch: int) -> torch.Tensor:
    """``batch`` joint angles spread over the sweep's 80–160° (both wrap regimes of the triceps)."""
    deg = torch.linspace(80.0, 160.0, batch, dtype=torch.float64)
    return clinical_deg_to_joint_rad(deg).to(dtype=plant.dtype, device=plant.device)


def paths_fn(plant: ElbowPlant, batch: int) -> Callable[[], object]:
    """One :meth:`MusclePaths.forward_t` at ``batch`` angles."""
    q = _angles(plant, batch)
    return lambda: plant.paths.forward_t(q)


def plant_step_fn(plant: ElbowPlant, batch: int) -> Callable[[], object]:
    """One ``observe`` + ``advance`` at ``batch`` states (moving, half-activated, some excitation)."""
    q = _angles(plant, batch)
    state = plant.initial_state(q, torch.full_like(q, 1.0), 0.5)
    exc = torch.linspace(0.0, 1.0, batch * plant.n_muscles, dtype=plant.dtype, device=plant.device)
    ctrl = plant.make_ctrl(exc.reshape(batch, plant.n_muscles), torch.full_like(q, 0.1))
    t = torch.zeros((), dtype=plant.dtype, device=plant.device)
    return lambda: plant.advance(state, ctrl, plant.observe(state, t))


class _Stop(Exception):
    pass


def _paper_sweep(plant: ElbowPlant, steps: int, on_chunk: Callable[[int], None]) -> None:
    """``run_stretch`` of the paper sweep on ``plant``, ``on_chunk(steps_done)`` at each progress
    call, stopped once ``steps`` steps are done."""
    def progress(done: int, total: int) -> None:
        on_chunk(done)
        if done >= steps:
            raise _Stop

    try:
        run_stretch(paper_trials(), StretchProtocol.published(), plant=plant, progress=progress)
    except _Stop:
        pass


def closed_loop_step(plant: ElbowPlant, steps: int = 300) -> float:
    """µs per closed-loop step of the paper sweep (set-up and the first 100 steps excluded)."""
    marks: list[tuple[int, float]] = []
    _paper_sweep(plant, steps + 100, lambda done: marks.append((done, time.perf_counter())))
    (k0, t0), (k1, t1) = marks[0], marks[-1]
    return (t1 - t0) / (k1 - k0) * 1e6


def closed_loop_ops(plant: ElbowPlant, steps: int = 100) -> OpCount:
    """Torch calls and ATen ops per closed-loop step of the paper sweep (counted between two
    progress calls)."""
    marks: list[tuple[int, int, int]] = []
    with _FunctionCounter() as f, _DispatchCounter() as d:
        _paper_sweep(plant, steps + 100, lambda done: marks.append((done, f.n, d.n)))
    (k0, f0, d0), (k1, f1, d1) = marks[0], marks[-1]
    return OpCount((f1 - f0) / (k1 - k0), (d1 - d0) / (k1 - k0))


def measure(plant: ElbowPlant, batch: int = 144, repeats: int = 7, steps: int = 300,
            calls: int = 200) -> dict:
    """All three cases for ``plant``: ``{case: {"torch_calls", "aten_ops", "us_median", "us_min", "us_max"}}``."""
    out: dict[str, dict] = {}
    with torch.no_grad():
        for name, fn in (("paths", paths_fn(plant, batch)), ("plant_step", plant_step_fn(plant, batch))):
            ops = count_ops(fn)
            for _ in range(10):
                fn()
            us = [sample_us(fn, calls) for _ in range(repeats)]
            out[name] = {"torch_calls": ops.torch_calls, "aten_ops": ops.aten_ops, **_summary(us)}
        ops = closed_loop_ops(plant)
        us = [closed_loop_step(plant, steps) for _ in range(max(1, repeats // 2))]
        out["closed_loop_step"] = {"torch_calls": ops.torch_calls, "aten_ops": ops.aten_ops, **_summary(us)}
    return out


def _summary(us: list[float]) -> dict:
    return {"us_median": statistics.median(us), "us_min": min(us), "us_max": max(us), "samples": len(us)}


def format_table(results: dict) -> str:
    lines = [f"{'case':<18}{'torch calls':>12}{'aten ops':>10}{'µs/step (median)':>18}{'min–max':>18}"]
    for name, r in results.items():
        lines.append(f"{name:<18}{r['torch_calls']:>12.0f}{r['aten_ops']:>10.0f}{r['us_median']:>18.1f}"
                     f"{r['us_min']:>9.1f}–{r['us_max']:<8.1f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m validate.eager_ops", description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=144, help="batch of the paths/plant-step cases (default 144, "
                        "the paper sweep's; the closed loop always runs the sweep's 144 trials)")
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    parser.add_argument("--repeats", type=int, default=7, help="timing samples per case (median reported)")
    parser.add_argument("--steps", type=int, default=300, help="closed-loop steps timed per sample")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the small eager "
                        "ops do not gain from more)")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args(argv)
    if args.batch < 1 or args.repeats < 1 or args.steps < 100:
        parser.error("--batch and --repeats must be >= 1, --steps >= 100")
    torch.set_num_threads(args.threads)
    plant = ElbowPlant(gravity=StretchProtocol.published().gravity, dtype=getattr(torch, args.dtype))
    results = measure(plant, batch=args.batch, repeats=args.repeats, steps=args.steps)
    print(f"eager, no grad, {args.dtype}, batch {args.batch}, {args.threads} thread(s), torch {torch.__version__}")
    print(format_table(results))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"dtype": args.dtype, "batch": args.batch, "threads": args.threads,
                       "torch": torch.__version__, "results": results}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
