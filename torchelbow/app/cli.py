"""Command line: ``torchelbow stretch`` (one parameter set over velocities) and ``torchelbow paper``
(the paper's Table I sweep with its figures).

Both simulate all trials as one batch, analyse them (:mod:`torchelbow.experiment.analysis`), write
``summary.csv``, ``timeseries.parquet``, ``velocity_dependence.csv``, ``viscous.csv``,
``summary.txt``, ``analysis.json`` and PNG figures into ``--out`` (see :mod:`torchelbow.app.outputs`,
:mod:`torchelbow.app.figures`) and print a compact summary table.

Bad input (a velocity the robot cannot track, thresholds outside [0, 1], negative gains, angles
outside the joint range, unknown muscles, malformed trajectory files, ...) prints
``torchelbow: error: <message>`` naming the option and its allowed range, and exits with status 2.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

__all__ = ["main", "build_parser", "parse_velocities", "CLIError"]

MODELS = ("none", "length", "velocity", "force", "hybrid")
DEFAULT_VELOCITIES = "10:90:10"
MAX_TRIALS = 2000


class CLIError(ValueError):
    """Bad command-line input (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # noqa: D401 - argparse API
        sys.stderr.write(f"usage: {self.prog} ... (see {self.prog} --help)\n")
        self.exit(2, f"torchelbow: error: {message}\n")


# ---------------------------------------------------------------------------------------------- parsing
def parse_velocities(text: str, option: str = "--velocities") -> list[float]:
    """``"10:90:10"`` (start:stop:step, stop included), ``"10,30,90"`` or ``"90"`` → velocities (°/s)."""
    text = str(text).strip()
    usage = f"{option} expects a list like 10,30,90 or a range start:stop:step like 10:90:10 (°/s), got {text!r}"
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise CLIError(usage)
            start, stop, step = parts
            if not all(math.isfinite(x) for x in parts):
                raise CLIError(f"{option}: start, stop and step must be finite numbers, got {text!r}")
            if step <= 0:
                raise CLIError(f"{option}: the step must be > 0 °/s, got {step:g}")
            if stop < start:
                raise CLIError(f"{option}: the range's stop ({stop:g}) must not be below its start ({start:g})")
            n = int(math.floor((stop - start) / step + 1e-9)) + 1
            if n > MAX_TRIALS:
                raise CLIError(f"{option}: {n} velocities requested, at most {MAX_TRIALS} allowed")
            values = [round(start + k * step, 10) for k in range(n)]
        else:
            values = [float(p) for p in text.split(",") if p.strip()]
    except ValueError as exc:
        if isinstance(exc, CLIError):
            raise
        raise CLIError(usage) from None
    if not values:
        raise CLIError(usage)
    if len(set(values)) != len(values):
        raise CLIError(f"{option} contains duplicate velocities: {text!r}")
    return values


def _finite(name: str, value: float | None) -> None:
    if value is not None and not math.isfinite(value):
        raise CLIError(f"{name} must be a finite number, got {value}")


def _check_gain(name: str, value: float | None) -> None:
    _finite(name, value)
    if value is not None and value < 0:
        raise CLIError(f"{name} must be ≥ 0 (allowed range [0, inf)), got {value:g}")


def _check_threshold(name: str, value: float | None) -> None:
    _finite(name, value)
    if value is not None and not 0.0 <= value <= 1.0:
        raise CLIError(f"{name} must lie in [0, 1] (a fraction of the normaliser), got {value:g}")


# ---------------------------------------------------------------------------------------------- parser
def _common(p: argparse.ArgumentParser, *, out_default: str, normalizers_default: str) -> None:
    g = p.add_argument_group("simulation")
    g.add_argument("--velocities", default=None,
                   help=f"stretch velocities in °/s: start:stop:step (stop included) or a list 10,30,90 "
                        f"(default {DEFAULT_VELOCITIES})")
    g.add_argument("--backend", choices=("torch", "mujoco"), default="torch",
                   help="torch (this package) or mujoco (reference path, float64 CPU) (default torch)")
    g.add_argument("--dtype", choices=("float32", "float64"), default="float64", help="default float64")
    g.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    g.add_argument("--normalizers", choices=("derived", "paper"), default=normalizers_default,
                   help="reflex normalisers l_0, l_r, v_max, f_max: derived from the model and the protocol, "
                        f"or the paper's published table (default {normalizers_default})")
    g.add_argument("--reflex-delay-ms", type=float, default=30.0,
                   help="reflex feedback delay in ms, [0, 200] (default 30)")
    g.add_argument("--reflex-period-ms", type=float, default=None,
                   help="reflex update period in ms with zero-order hold, a multiple of the 2 ms time step "
                        "(default: every step; the published MyoSuite code used 20 ms and no delay)")
    g.add_argument("--reflex-muscles", default=None,
                   help="comma-separated reflex muscles (default BIClong,BICshort,BRA, the paper's LHB, SHB, BRD)")
    g.add_argument("--hold-before-s", type=float, default=0.8, help="hold before the ramp, s (default 0.8)")
    g.add_argument("--hold-after-s", type=float, default=0.5, help="hold after the ramp, s (default 0.5)")
    g.add_argument("--reflex-checkpoint", default=None, metavar="PATH",
                   help="use a trained neural reflex (python -m train.reflex) instead of the equations")
    g.add_argument("--torque-limit-nm", type=float, default=30.0, help="robot torque limit, N·m (default 30)")
    a = p.add_argument_group("analysis and output")
    a.add_argument("--out", default=out_default, help=f"output directory (default {out_default})")
    a.add_argument("--onset-fraction", type=float, default=0.1,
                   help="reflex onset = first ramp angle where T_s reaches this fraction of its peak (default 0.1)")
    a.add_argument("--min-reflex-torque-nm", type=float, default=0.1,
                   help="a trial has a reflex when its peak T_s reaches this, N·m (default 0.1)")
    a.add_argument("--plain-reflex-torque", action="store_true",
                   help="T_s = T_total - T_e only (docs/physics.md §5.2), without removing the measured viscous and "
                        "inertial torques")
    a.add_argument("--no-timeseries", action="store_true", help="do not write timeseries.parquet")
    a.add_argument("--no-figures", action="store_true", help="do not draw the PNG figures")
    a.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="torchelbow", description="Stretch a (spastic) MyoSuite elbow with a rehabilitation robot.")
    parser.add_argument("--version", action="version", version=f"torchelbow {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="{stretch,paper,fit}", parser_class=_Parser)
    sub.required = True

    s = sub.add_parser("stretch", help="one model or parameter set over a list of velocities",
                       description="Stretch one spasticity model / reflex parameter set at several velocities "
                                   "(reflexes-off trials at the same velocities are added for the baseline).")
    m = s.add_argument_group("reflex parameters (paper Table I)")
    m.add_argument("--model", choices=MODELS, default="hybrid", help="spasticity model (default hybrid)")
    m.add_argument("--gain", type=float, default=2.0, help="gain G of the model, ≥ 0 (default 2)")
    m.add_argument("--threshold", type=float, default=None,
                   help="threshold λ of the model in [0, 1] (default: 0.35 for hybrid, the paper's best match to "
                        "patient data; 0.1 for the others, as in Table I)")
    for kind in ("length", "velocity", "force"):
        m.add_argument(f"--gain-{kind}", type=float, default=None, help=f"override G_{kind[0]} (≥ 0)")
        m.add_argument(f"--threshold-{kind}", type=float, default=None, help=f"override λ_{kind[0]} in [0, 1]")
    r = s.add_argument_group("stretch")
    r.add_argument("--start-angle", type=float, default=None,
                   help="start elbow angle, deg (clinical, 180 = extended; default 80)")
    r.add_argument("--end-angle", type=float, default=None, help="end elbow angle, deg (default 160)")
    r.add_argument("--trajectory", default=None, metavar="FILE.csv",
                   help="recorded trajectory (CSV with header time_s,angle_deg) instead of the ramp")
    _common(s, out_default="torchelbow_stretch", normalizers_default="derived")
    s.set_defaults(func=_cmd_stretch)

    p = sub.add_parser("paper", help="the paper's Table I sweep, its figures and a summary table",
                       description="4 models × G = 1, 2, 3 (λ = 0.1) × velocities, hybrid G = 2 λ = 0.35, and "
                                   "reflexes off at every velocity; writes the paper's figures.")
    _common(p, out_default="torchelbow_paper", normalizers_default="paper")
    p.set_defaults(func=_cmd_paper)

    f = sub.add_parser("fit", help="fit reflex parameters to measured torque-angle curves by gradient",
                       description="Fit gains/thresholds (and optionally the delay) of a spasticity model to "
                                   "reference reflex-torque curves (CSV angle_deg,torque_nm) by backprop through "
                                   "the stretch rollouts. Writes DIR/fit.json and DIR/fit.png.")
    f.add_argument("--reference", action="append", required=True, metavar="FILE.csv",
                   help="reference curve (repeat for several; pair each with a --velocity)")
    f.add_argument("--velocity", action="append", type=float, required=True, metavar="DEG_S",
                   help="stretch velocity of each reference, deg/s")
    f.add_argument("--model", choices=MODELS[1:], default="hybrid", help="spasticity model (default hybrid)")
    f.add_argument("--params", default=None,
                   help="comma-separated ReflexParams fields to fit each on its own (default: the model's "
                        "gain and threshold; the hybrid ties length and velocity)")
    f.add_argument("--per-muscle", action="store_true", help="one value per reflex muscle")
    f.add_argument("--fit-delay", action="store_true", help="also fit the reflex delay")
    f.add_argument("--initial", default=None, metavar="NAME=VALUE,...",
                   help="initial values, e.g. gain=2,threshold=0.35 (default gain 1, threshold 0.2)")
    f.add_argument("--optimizer", choices=("adam", "lbfgs"), default="lbfgs", help="default lbfgs")
    f.add_argument("--iterations", type=int, default=30, help="maximum iterations (default 30)")
    f.add_argument("--tolerance", type=float, default=1e-4, help="relative improvement to stop at (default 1e-4)")
    f.add_argument("--learning-rate", type=float, default=0.1, help="Adam learning rate (default 0.1)")
    f.add_argument("--restarts", type=int, default=4, help="random restarts run as one batch (default 4)")
    f.add_argument("--seed", type=int, default=0, help="seed of the restarts (default 0)")
    f.add_argument("--start-angle", type=float, default=80.0, help="start elbow angle, deg (default 80)")
    f.add_argument("--end-angle", type=float, default=160.0, help="end elbow angle, deg (default 160)")
    f.add_argument("--normalizers", choices=("derived", "paper"), default="derived", help="default derived")
    f.add_argument("--reflex-delay-ms", type=float, default=30.0, help="reflex delay, ms (default 30)")
    f.add_argument("--reflex-period-ms", type=float, default=None, help="reflex update period, ms (default every step)")
    f.add_argument("--hold-before-s", type=float, default=0.8, help="hold before the ramp, s (default 0.8)")
    f.add_argument("--hold-after-s", type=float, default=0.5, help="hold after the ramp, s (default 0.5)")
    f.add_argument("--dtype", choices=("float32", "float64"), default="float64", help="default float64")
    f.add_argument("--device", default="cpu", help="torch device (default cpu)")
    f.add_argument("--no-compile", action="store_true", help="run the rollouts eagerly (no torch.compile)")
    f.add_argument("--checkpoint-every", type=int, default=None, metavar="STEPS",
                   help="gradient checkpointing every STEPS plant steps (less memory, more compute)")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    f.add_argument("--out", default="torchelbow_fit", help="output directory (default torchelbow_fit)")
    f.set_defaults(func=_cmd_fit)
    return parser


# ---------------------------------------------------------------------------------------------- helpers
def _setup(args):
    """Validate the shared options; return (torch dtype, device, plant, protocol kwargs)."""
    import torch

    from torchelbow.sim.plant import ElbowPlant
    from torchelbow.control.reflex import DEFAULT_REFLEX_MUSCLES, ReflexConfig
    from torchelbow.control.robot import RobotGains

    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    try:
        device = torch.device(args.device)
    except (RuntimeError, TypeError):
        raise CLIError(f"--device {args.device!r} is not a torch device (e.g. cpu, cuda, cuda:0)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CLIError(f"--device {args.device}: CUDA is not available on this machine (use --device cpu)")
    if args.backend == "mujoco" and (dtype != torch.float64 or device.type != "cpu"):
        raise CLIError("--backend mujoco runs in float64 on the CPU: use --dtype float64 --device cpu")
    for name, v in (("--reflex-delay-ms", args.reflex_delay_ms), ("--hold-before-s", args.hold_before_s),
                    ("--hold-after-s", args.hold_after_s), ("--torque-limit-nm", args.torque_limit_nm),
                    ("--onset-fraction", args.onset_fraction), ("--min-reflex-torque-nm", args.min_reflex_torque_nm)):
        _finite(name, v)
    if not 0.0 <= args.reflex_delay_ms <= 200.0:
        raise CLIError(f"--reflex-delay-ms must lie in [0, 200] ms, got {args.reflex_delay_ms:g}")
    for name, v in (("--hold-before-s", args.hold_before_s), ("--hold-after-s", args.hold_after_s)):
        if v < 0:
            raise CLIError(f"{name} must be ≥ 0 s, got {v:g}")
    if args.torque_limit_nm <= 0:
        raise CLIError(f"--torque-limit-nm must be > 0 N·m, got {args.torque_limit_nm:g}")
    if not 0 < args.onset_fraction <= 1:
        raise CLIError(f"--onset-fraction must lie in (0, 1], got {args.onset_fraction:g}")
    if args.min_reflex_torque_nm < 0:
        raise CLIError(f"--min-reflex-torque-nm must be ≥ 0 N·m, got {args.min_reflex_torque_nm:g}")
    plant = ElbowPlant(gravity=False, dtype=dtype, device=device)
    h_ms = plant.timestep * 1000.0
    period_s = None
    if args.reflex_period_ms is not None:
        _finite("--reflex-period-ms", args.reflex_period_ms)
        ratio = args.reflex_period_ms / h_ms
        if args.reflex_period_ms <= 0 or abs(ratio - round(ratio)) > 1e-6:
            raise CLIError(f"--reflex-period-ms must be a positive multiple of the plant time step {h_ms:g} ms, "
                           f"got {args.reflex_period_ms:g}")
        period_s = round(ratio) * plant.timestep
    muscles = DEFAULT_REFLEX_MUSCLES
    if args.reflex_muscles is not None:
        muscles = tuple(m.strip() for m in args.reflex_muscles.split(",") if m.strip())
        known = plant.model.muscles.names
        bad = [m for m in muscles if m not in known]
        if bad or not muscles:
            raise CLIError(f"--reflex-muscles: unknown muscle(s) {bad or [args.reflex_muscles]}; "
                           f"choose from {', '.join(known)}")
        if len(set(muscles)) != len(muscles):
            raise CLIError(f"--reflex-muscles names a muscle twice: {args.reflex_muscles}")
    if args.normalizers == "paper" and tuple(muscles) != DEFAULT_REFLEX_MUSCLES:
        raise CLIError(f"--normalizers paper exists for the reflex muscles {','.join(DEFAULT_REFLEX_MUSCLES)} only; "
                       "use --normalizers derived with --reflex-muscles")
    reflex = ReflexConfig(delay_s=args.reflex_delay_ms / 1000.0, period_s=period_s, muscles=muscles)
    kwargs = dict(hold_before_s=args.hold_before_s, hold_after_s=args.hold_after_s, reflex=reflex,
                  normalizers=args.normalizers, robot=RobotGains(torque_limit_nm=args.torque_limit_nm))
    return dtype, device, plant, kwargs


def _joint_range_deg(plant) -> tuple[float, float]:
    lo, hi = plant.q_range
    return 180.0 - math.degrees(hi), 180.0 - math.degrees(lo)


def _check_velocities(velocities, protocol) -> None:
    for v in velocities:
        if not (math.isfinite(v) and 0 < v <= protocol.max_velocity_deg_s):
            raise CLIError(f"--velocities: {v:g} °/s is outside (0, {protocol.max_velocity_deg_s:g}] °/s "
                           "(the stretch velocities the robot can track)")


class _ProgressDrive:
    """The relaxed supraspinal drive (C = 0) that also ticks a progress bar once per plant step."""

    def __init__(self, bar):
        self.bar = bar

    def __call__(self, obs):
        import torch

        self.bar.update(1)
        return torch.zeros_like(obs.act)


def _simulate(trials, protocol, args, plant, dtype, device, trajectory=None, n_steps_hint: int | None = None):
    """Run the batch with a progress bar; returns (result, wall seconds, warnings)."""
    from tqdm import tqdm

    from torchelbow.experiment.protocol import run_stretch

    bar = tqdm(total=n_steps_hint, desc=f"simulating {len(trials)} trials ({args.backend})", unit="step",
               disable=args.no_progress, file=sys.stderr, mininterval=0.5, leave=False)
    drive = None if args.no_progress else _ProgressDrive(bar)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            law = None
            if getattr(args, "reflex_checkpoint", None):
                from torchelbow.control.neural import load_reflex_checkpoint

                law = load_reflex_checkpoint(args.reflex_checkpoint, dtype=dtype, device=device)
            result = run_stretch(trials, protocol, backend=args.backend, plant=plant, trajectory=trajectory,
                                 law=law, drive=drive, dtype=dtype, device=device)
        finally:
            bar.close()
    return result, time.perf_counter() - t0, [str(w.message) for w in caught]


def _n_steps(protocol, velocities, timestep: float, trajectory=None) -> int:
    if trajectory is not None:
        duration = float(trajectory.time_s[-1])
    else:
        ramp = abs(protocol.end_deg - protocol.start_deg) / min(velocities)
        duration = protocol.hold_before_s + ramp + protocol.hold_after_s
    return int(math.ceil(duration / timestep - 1e-9)) + 1


def _finish(an, args, out: Path, wall_s: float, caught: list[str], figure_files, extra: dict, compact: bool,
            notes: tuple[str, ...] = ()) -> int:
    from torchelbow.app.outputs import format_report, write_outputs

    files = write_outputs(an, out, timeseries=not args.no_timeseries,
                          extra={**extra, "simulation_wall_s": wall_s, "figures": [str(f) for f in figure_files]})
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
    if figure_files:
        print(f"figures in {out}/: " + ", ".join(Path(f).name for f in figure_files))
    return 0


def _analyze(result, args, plant, trajectory=None):
    from torchelbow.experiment.analysis import analyze

    plain = args.plain_reflex_torque
    return analyze(result, subtract_inertial=not plain, subtract_viscous=not plain,
                   onset_fraction=args.onset_fraction, min_reflex_torque_nm=args.min_reflex_torque_nm,
                   trajectory=trajectory, plant=plant)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("torchelbow")
    except PackageNotFoundError:
        return "unknown"


def _run_info(args) -> dict:
    import torch

    return {"command": args.command, "arguments": {k: v for k, v in vars(args).items() if k != "func"},
            "torchelbow": _version(), "torch": torch.__version__, "python": platform.python_version()}


# ---------------------------------------------------------------------------------------------- commands
def _cmd_stretch(args) -> int:
    from torchelbow.experiment.protocol import StretchProtocol, Trial
    from torchelbow.control.reflex import ReflexParams, spasticity_preset
    from torchelbow.control.trajectory import RecordedTrajectory, TrajectoryError

    _check_gain("--gain", args.gain)
    _check_threshold("--threshold", args.threshold)
    for kind in ("length", "velocity", "force"):
        _check_gain(f"--gain-{kind}", getattr(args, f"gain_{kind}"))
        _check_threshold(f"--threshold-{kind}", getattr(args, f"threshold_{kind}"))
    dtype, device, plant, kwargs = _setup(args)
    lo, hi = _joint_range_deg(plant)

    trajectory = None
    if args.trajectory is not None:
        if args.start_angle is not None or args.end_angle is not None or args.velocities is not None:
            raise CLIError("--trajectory replaces the ramp: do not combine it with --start-angle, --end-angle "
                           "or --velocities")
        try:
            trajectory = RecordedTrajectory.from_csv(args.trajectory)
        except TrajectoryError as exc:
            raise CLIError(f"--trajectory: {exc}") from None
        ang = np.asarray(trajectory.angle_deg)
        if ang.min() < lo or ang.max() > hi:
            raise CLIError(f"--trajectory: angles must lie in the joint range [{lo:.2f}, {hi:.2f}] deg (clinical, "
                           f"180 = extended); the file spans [{ang.min():g}, {ang.max():g}]")
        start, end = float(ang[0]), float(ang.max())
        if not end > start:
            raise CLIError("--trajectory must stretch (extend) the elbow: its angle must rise above its first "
                           f"sample ({start:g} deg)")
        t = np.asarray(trajectory.time_s)
        moving = np.abs(np.diff(ang)) > 1e-12
        speed = float(np.abs(np.diff(ang))[moving].sum() / np.diff(t)[moving].sum())
        velocities = [round(speed, 6)]
    else:
        start = 80.0 if args.start_angle is None else args.start_angle
        end = 160.0 if args.end_angle is None else args.end_angle
        for name, v in (("--start-angle", start), ("--end-angle", end)):
            _finite(name, v)
            if not lo <= v <= hi:
                raise CLIError(f"{name} {v:g} deg is outside the joint range [{lo:.2f}, {hi:.2f}] deg "
                               "(clinical angle, 180 = extended)")
        if not start < end:
            raise CLIError(f"--start-angle ({start:g}) must be smaller than --end-angle ({end:g}): "
                           "a stretch extends the elbow")
        velocities = parse_velocities(args.velocities or DEFAULT_VELOCITIES)
    protocol = StretchProtocol(start_deg=start, end_deg=end, **kwargs)
    if trajectory is None:
        _check_velocities(velocities, protocol)

    threshold = args.threshold if args.threshold is not None else (0.35 if args.model == "hybrid" else 0.1)
    preset = spasticity_preset(args.model, args.gain, threshold)
    values = {k: getattr(preset, k) for k in ReflexParams.GAINS + ReflexParams.THRESHOLDS}
    overridden = False
    for kind in ("length", "velocity", "force"):
        for prefix in ("gain", "threshold"):
            v = getattr(args, f"{prefix}_{kind}")
            if v is not None:
                values[f"{prefix}_{kind}"] = v
                overridden = True
    params = ReflexParams(**values, model="custom" if overridden else preset.model)
    trials = [Trial(params, v, params.model) for v in velocities]
    if not (params.model == "none" or all(float(values[g]) == 0 for g in ReflexParams.GAINS)):
        trials += [Trial(spasticity_preset("none"), v, "reflex-off") for v in velocities]

    hint = _n_steps(protocol, velocities, plant.timestep, trajectory)
    result, wall, caught = _simulate(trials, protocol, args, plant, dtype, device, trajectory, hint)
    an = _analyze(result, args, plant, trajectory)
    out = Path(args.out)
    figs = []
    if not args.no_figures:
        from torchelbow.app.figures import stretch_figures

        figs = stretch_figures(an, out)
    return _finish(an, args, out, wall, caught, figs, _run_info(args), compact=len(trials) > 40)


def _cmd_paper(args) -> int:
    from torchelbow.experiment.protocol import StretchProtocol, paper_trials

    dtype, device, plant, kwargs = _setup(args)
    velocities = parse_velocities(args.velocities or DEFAULT_VELOCITIES)
    protocol = StretchProtocol(**kwargs)
    _check_velocities(velocities, protocol)
    trials = paper_trials(velocities)
    hint = _n_steps(protocol, velocities, plant.timestep)
    result, wall, caught = _simulate(trials, protocol, args, plant, dtype, device, None, hint)
    an = _analyze(result, args, plant)
    out = Path(args.out)
    figs, extra = [], {}
    if not args.no_figures:
        from torchelbow.app.figures import paper_figures

        info = paper_figures(an, out)
        figs = info["files"]
        extra = {"hybrid_vs_mcpherson_rmse_nm": info["rmse_nm"], "hybrid_vs_mcpherson_points": info["rmse_points"]}
    notes = []
    if extra.get("hybrid_vs_mcpherson_rmse_nm") is not None:
        m = an.metrics[info["hybrid_trial"]]
        notes.append(f"hybrid (G=2, λ=0.35, {m.velocity_deg_s:g} °/s) reflex torque vs McPherson et al. 2019: "
                     f"RMSE = {info['rmse_nm']:.2f} N·m over {info['rmse_points']} reference points")
    return _finish(an, args, out, wall, caught, figs, {**_run_info(args), **extra}, compact=True, notes=tuple(notes))


def _parse_initial(text: str | None) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in (text or "").split(","):
        if not item.strip():
            continue
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise CLIError(f"--initial expects NAME=VALUE pairs separated by commas, got {item!r}")
    return out


def _cmd_fit(args) -> int:
    import json
    import time as _time

    import torch

    from torchelbow.experiment import fitting
    from torchelbow.app.figures import plot_fit
    from torchelbow.experiment.protocol import StretchProtocol
    from torchelbow.control.reflex import ReflexConfig, spasticity_preset

    if len(args.reference) != len(args.velocity):
        raise CLIError(f"give one --velocity per --reference (got {len(args.reference)} references and "
                       f"{len(args.velocity)} velocities)")
    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    curves = [fitting.load_reference_csv(path, v) for path, v in zip(args.reference, args.velocity)]
    fields = [f.strip() for f in args.params.split(",")] if args.params else None
    period_s = None if args.reflex_period_ms is None else args.reflex_period_ms / 1000.0
    protocol = StretchProtocol(start_deg=args.start_angle, end_deg=args.end_angle, hold_before_s=args.hold_before_s,
                               hold_after_s=args.hold_after_s, normalizers=args.normalizers,
                               reflex=ReflexConfig(delay_s=args.reflex_delay_ms / 1000.0, period_s=period_s))
    initial = _parse_initial(args.initial)
    params = fitting.default_fit_parameters(args.model, per_muscle=args.per_muscle, fit_delay=args.fit_delay,
                                            fields=fields)
    unknown = set(initial) - {p.name for p in params}
    if unknown:
        raise CLIError(f"--initial names unknown parameter(s) {sorted(unknown)}; fitted: {[p.name for p in params]}")
    config = fitting.FitConfig(optimizer=args.optimizer, iterations=args.iterations, tolerance=args.tolerance,
                               learning_rate=args.learning_rate, restarts=args.restarts, seed=args.seed,
                               progress=not args.no_progress)
    t0 = _time.perf_counter()
    loss = fitting.StretchLoss(curves, params, spasticity_preset(args.model, 0.0), protocol, dtype=dtype,
                               device=args.device, compile=not args.no_compile,
                               checkpoint_every=args.checkpoint_every)
    if loss.n_excluded:
        print(f"note: {loss.n_excluded} of {loss.n_used + loss.n_excluded} reference points lie outside the "
              f"stretch range [{protocol.start_deg:g}, {protocol.end_deg:g}] deg and are not fitted")
    try:
        result = fitting.fit_reflex(loss, config, initial)
    except fitting.FitDivergedError as exc:
        print(f"torchelbow: fit diverged: {exc}", file=sys.stderr)
        return 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = result.to_json()
    doc["wall_s"] = _time.perf_counter() - t0  # includes the passive baseline runs and compilation
    doc.update(model=args.model, optimizer=args.optimizer, restarts=args.restarts,
               references=[{"file": str(c.source), "velocity_deg_s": c.velocity_deg_s} for c in curves],
               protocol=dict(start_deg=protocol.start_deg, end_deg=protocol.end_deg, normalizers=args.normalizers,
                             reflex_delay_ms=args.reflex_delay_ms, reflex_period_ms=args.reflex_period_ms),
               reflex_torque_definition="T_s = T_total - T_i - T_v - T_e(theta), see torchelbow.experiment.analysis")
    (out / "fit.json").write_text(json.dumps(doc, indent=2))
    best = torch.tensor([[result.params[p.name] for p in params]], dtype=dtype, device=args.device)
    start = torch.tensor([[initial.get(p.name, p.initial) for p in params]], dtype=dtype, device=args.device)
    plot_fit(curves, loss.reflex_curves(best), loss.reflex_curves(start), result, out / "fit.png")
    print(f"fitted {', '.join(f'{k} = {v:.4g}' for k, v in result.params.items())}: RMSE {result.rmse_nm:.3f} N·m "
          f"(initial {result.initial_rmse_nm:.3f}) in {result.iterations} iterations, {doc['wall_s']:.1f} s")
    print(f"wrote {out / 'fit.json'} and {out / 'fit.png'}")
    return 0


# ---------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``torchelbow`` console script; returns the exit status."""
    from torchelbow.control.trajectory import TrajectoryError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help / --version (0) or a usage error (2, message already printed)
        return int(exc.code or 0)
    try:
        return args.func(args)
    except BrokenPipeError:  # e.g. `torchelbow paper | head`: stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except (CLIError, TrajectoryError, ValueError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        print(f"torchelbow: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
