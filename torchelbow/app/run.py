"""The steps ``stretch`` and ``paper`` share: simulate the batch with a step bar, then analyse and
write every output into a staging folder that becomes ``--out`` only when all of it is written
(:class:`~torchelbow.app.rundir.RunDir`), with a bar over the post-simulation work."""

from __future__ import annotations

import argparse
import inspect
import platform
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

from torchelbow.app.progress import PhaseBar, StepBar
from torchelbow.app.rundir import RunDir

__all__ = ["simulate", "analyze_and_write", "run_info", "version"]


def version() -> str:
    from importlib.metadata import PackageNotFoundError, version as _v

    try:
        return _v("torchelbow")
    except PackageNotFoundError:
        return "unknown"


def run_info(args: argparse.Namespace) -> dict:
    """What ``analysis.json`` and ``manifest.json`` record about the invocation."""
    import torch

    arguments = {k: v for k, v in vars(args).items() if k != "func" and not k.startswith("_")}
    return {"command": f"torchelbow {args.command}", "arguments": arguments, "argv": sys.argv[1:],
            "torchelbow": version(), "torch": torch.__version__, "python": platform.python_version()}


def _accepts_progress(fn) -> bool:
    # run_stretch(progress=...) is the sim/protocol helpers' interface (INTERFACES.md); until their
    # work is merged the bar is simply not drawn
    return "progress" in inspect.signature(fn).parameters


def simulate(trials, protocol, args: argparse.Namespace, plant, dtype, device, trajectory=None, law=None):
    """Run the batch (``run_stretch``) with a step bar; returns ``(result, wall seconds, warnings)``."""
    from torchelbow.experiment.protocol import run_stretch

    kwargs = dict(backend=args.backend, plant=plant, trajectory=trajectory, law=law, dtype=dtype, device=device)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught, \
            StepBar(f"simulating {len(trials)} trials ({args.backend})", enabled=not args.no_progress) as bar:
        warnings.simplefilter("always")
        if _accepts_progress(run_stretch):
            kwargs["progress"] = bar
        result = run_stretch(trials, protocol, **kwargs)
    return result, time.perf_counter() - t0, [str(w.message) for w in caught]


def analyze_and_write(result, args: argparse.Namespace, plant, *, out: Path, info: dict, trajectory=None,
                      draw: Callable | None = None, n_figures: int = 0):
    """Analyse ``result`` and write all outputs of the run into ``out`` (atomically). ``draw(an, folder,
    on_figure)`` draws the figures and returns ``(files, extra info)``. Returns ``(analysis, files by
    name, figure paths, extra)`` with paths as they lie in ``out`` once the run is complete."""
    from torchelbow.app.outputs import write_outputs
    from torchelbow.experiment.analysis import analyze

    plain = args.plain_reflex_torque
    n_parts = 1 + (0 if args.no_timeseries else len(result.trials)) + (0 if args.no_figures else n_figures) + 1
    with PhaseBar(n_parts, enabled=not args.no_progress) as bar, RunDir(out, info) as run:
        bar.phase("analysing")
        an = analyze(result, subtract_inertial=not plain, subtract_viscous=not plain,
                     onset_fraction=args.onset_fraction, min_reflex_torque_nm=args.min_reflex_torque_nm,
                     trajectory=trajectory, plant=plant)
        bar.advance()
        figs, extra = [], {}
        if draw is not None and not args.no_figures:
            bar.phase("drawing figures")
            figs, extra = draw(an, run.path, lambda name: bar.advance())
        bar.phase("writing tables" if args.no_timeseries else "writing timeseries.parquet")
        files = write_outputs(an, run.path, timeseries=not args.no_timeseries, on_trial=lambda b: bar.advance(),
                              extra={**info, **{k: v for k, v in extra.items() if not k.startswith("_")}, "figures": [Path(f).name for f in figs]})
        bar.advance()
    files = {k: run.final_path(Path(v).name) for k, v in files.items()}
    figs = [run.final_path(Path(f).name) for f in figs]
    return an, files, figs, extra


def print_report(an, files: dict, figs: Sequence[Path], out: Path, wall_s: float, caught: Sequence[str], *,
                 compact: bool, notes: Sequence[str] = ()) -> None:
    from torchelbow.app.outputs import format_report

    print(format_report(an, compact=compact))
    print()
    for msg in caught:
        print(f"torchelbow: warning: {msg}", file=sys.stderr)
    sat = [m for m in an.metrics if m.saturated]
    if sat:
        print(f"{len(sat)} of {len(an.metrics)} trials reached the robot's torque limit "
              f"(±{an.result.torque_limit_nm:g} N·m; 'saturated' in summary.csv)")
    for note in notes:
        print(note)
    r = an.result
    h_ms = 1000.0 * float(r.record.time[0, 1] - r.record.time[0, 0]) if r.record.time.shape[1] > 1 else float("nan")
    print(f"simulated {len(r.trials)} trials in {wall_s:.1f} s ({r.backend} backend, {str(r.record.q.dtype)[6:]}, "
          f"{r.record.q.device}; up to {int(r.n_steps.max())} steps of {h_ms:g} ms)")
    print(f"summary: {files['summary']}  (table: {files['summary_table']})")
    if "timeseries" in files:
        print(f"time series: {files['timeseries']}")
    print(f"velocity dependence: {files['velocity_dependence']}; viscous estimate: {files['viscous']}")
    if figs:
        print(f"figures in {out}/: " + ", ".join(Path(f).name for f in figs))
