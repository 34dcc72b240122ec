"""The steps ``stretch`` and ``paper`` share: simulate the batch with a step bar, then analyse and
write every output into a staging folder that becomes ``--out`` only when all of it is written
(:class:`~torchelbow.app.rundir.RunDir`), with a bar over the post-simulation work."""

from __future__ import annotations

import argparse
import platform
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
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


def simulate(trials, protocol, args: argparse.Namespace, plant, dtype, device, trajectory=None, law=None):
    """Run the batch (``run_stretch``) with a step bar; returns ``(result, wall seconds, warnings)``."""
    from torchelbow.experiment.protocol import run_stretch

    import torch

    t0 = time.perf_counter()
    # no autograd: nothing here is differentiated (with it, every step's graph would be kept)
    with torch.no_grad(), warnings.catch_warnings(record=True) as caught, \
            StepBar(f"simulating {len(trials)} trials ({args.backend})", enabled=not args.no_progress) as bar:
        warnings.simplefilter("always")
        # torch's compile machinery calling torch's own deprecated APIs (e.g. torch.jit.script_method,
        # once per graph with --compile step) is nothing a user can act on
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch(\.|$)")
        compile = False if args.compile == "off" else args.compile  # only "off" with --backend mujoco (options)
        result = run_stretch(trials, protocol, simulator=args.backend, plant=plant, trajectory=trajectory, law=law,
                             dtype=dtype, device=device, progress=bar, compile=compile)
    return result, time.perf_counter() - t0, [str(w.message) for w in caught]


def analyze_and_write(result, args: argparse.Namespace, plant, *, out: Path, info: dict, trajectory=None,
                      draw: Callable | None = None, n_figures: int = 0, extra: Callable | None = None):
    """Analyse ``result`` and write all outputs of the run into ``out`` (atomically). ``draw(an, folder,
    on_figure)`` draws the figures and returns ``(files, extra info)``. Returns ``(analysis, files by
    name, figure paths, extra)`` with paths as they lie in ``out`` once the run is complete. ``extra(an)``:
    more entries for ``analysis.json``."""
    from torchelbow.app.outputs import write_outputs, write_timeseries
    from torchelbow.experiment.analysis import analyze

    plain = args.plain_reflex_torque
    n_parts = 1 + (0 if args.no_timeseries else len(result.trials)) + (0 if args.no_figures else n_figures) + 1
    with PhaseBar(n_parts, enabled=not args.no_progress) as bar, RunDir(out, info) as run:
        bar.phase("analysing")
        an = analyze(result, subtract_inertial=not plain, subtract_viscous=not plain,
                     onset_fraction=args.onset_fraction, min_reflex_torque_nm=args.min_reflex_torque_nm,
                     trajectory=trajectory, plant=plant)
        bar.advance()
        more = {} if extra is None else dict(extra(an))
        figs = []
        # the Parquet file is written on a second thread while the figures are drawn: its encoding and
        # compression run in Arrow's C++ without the GIL (measured: ~0.9 s of ~1.3 s for the paper's figures)
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="torchelbow-parquet") as pool:
            series = None
            if not args.no_timeseries:
                series = pool.submit(write_timeseries, an, run.path / "timeseries.parquet",
                                     on_trial=lambda b: bar.advance())
            if draw is not None and not args.no_figures:
                bar.phase("drawing figures" if series is None else "drawing figures, writing timeseries.parquet")
                figs, drawn = draw(an, run.path, lambda name: bar.advance())
                more.update(drawn)
            bar.phase("writing tables" if series is None else "writing timeseries.parquet")
            files = write_outputs(an, run.path, extra={**info, **more, "figures": [Path(f).name for f in figs]})
            if series is not None:
                files["timeseries"] = series.result()
        bar.advance()
    files = {k: run.final_path(Path(v).name) for k, v in files.items()}
    figs = [run.final_path(Path(f).name) for f in figs]
    return an, files, figs, more


def excluded_notes(an) -> list[str]:
    """The trials whose metrics are left empty (honest metrics), counted by condition."""
    excluded = [m for m in an.metrics if m.reason]
    if not excluded:
        return []
    counts = {name: sum(bool(getattr(m, attr)) for m in excluded)
              for name, attr in (("robot saturated", "saturated"), ("stalled", "stalled"), ("clonus", "clonus"),
                                 ("left the joint range", "left_joint_range"))}
    why = ", ".join(f"{name} {n}" for name, n in counts.items() if n)
    return [f"{len(excluded)} of {len(an.metrics)} trials have empty reflex metrics ({why}): the numbers would "
            "mislead (e.g. a reflex torque the robot could not apply); see the 'reason' column of summary.csv; they "
            "are left out of velocity_dependence.csv"]


def trajectory_notes(result) -> list[str]:
    """Which velocities replayed a recorded robot trajectory and which used a generated ramp."""
    by_source: dict[str, set[float]] = {}
    for t, src in zip(result.trials, result.trajectory_source):
        key = "recorded robot trajectory" if src.startswith("recorded:") else src
        by_source.setdefault(key, set()).add(float(t.velocity_deg_s))
    parts = [f"{src} at {', '.join(f'{v:g}' for v in sorted(vs))} °/s" for src, vs in by_source.items()]
    return [f"trajectories ({result.profile} profile): " + "; ".join(parts)] if parts else []


def print_report(an, files: dict, figs: Sequence[Path], out: Path, wall_s: float, caught: Sequence[str], *,
                 compact: bool, notes: Sequence[str] = ()) -> None:
    from torchelbow.app.outputs import format_report

    print(format_report(an, compact=compact))
    print()
    for msg in caught:
        print(f"torchelbow: warning: {msg}", file=sys.stderr)
    r = an.result
    for note in (*excluded_notes(an), *trajectory_notes(r), *notes):
        print(note)
    h_ms = 1000.0 * float(r.record.time[0, 1] - r.record.time[0, 0]) if r.record.time.shape[1] > 1 else float("nan")
    print(f"simulated {len(r.trials)} trials in {wall_s:.1f} s ({r.backend} backend, {str(r.record.q.dtype)[6:]}, "
          f"{r.record.q.device}; up to {int(r.n_steps.max())} steps of {h_ms:g} ms)")
    print(f"summary: {files['summary']}  (table: {files['summary_table']})")
    if "timeseries" in files:
        print(f"time series: {files['timeseries']}")
    print(f"velocity dependence: {files['velocity_dependence']}; viscous estimate: {files['viscous']}")
    if figs:
        print(f"figures in {out}/: " + ", ".join(Path(f).name for f in figs))
