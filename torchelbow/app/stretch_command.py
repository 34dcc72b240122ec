"""``torchelbow stretch``: one spasticity model / reflex parameter set over several velocities
(reflexes-off trials at the same velocities are added for the baseline)."""

from __future__ import annotations

import argparse
import contextlib
from dataclasses import replace

import numpy as np

from torchelbow.app.options import (
    CLIError,
    add_output_options,
    add_protocol_options,
    blame,
    parse_velocities,
    describe_profile,
    protocol_from_args,
    resolve_dtype_device,
)

__all__ = ["register", "MODELS", "DEFAULT_VELOCITIES", "DEFAULT_GAIN", "add_analysis_options", "add_law_option"]

MODELS = ("none", "length", "velocity", "force", "hybrid")
DEFAULT_VELOCITIES = "10:90:10"
DEFAULT_GAIN = 2.0
#: like ``paper``, so that one parameter set here draws the same curves as in the paper sweep
PROFILE_DEFAULT = "published"
#: the hybrid's default threshold: the paper's best match to patient data (G = 2, λ = 0.35)
HYBRID_THRESHOLD = 0.35


def add_analysis_options(p: argparse.ArgumentParser) -> None:
    from torchelbow.app.figures import DPI

    a = p.add_argument_group("analysis and figures")
    a.add_argument("--onset-fraction", type=float, default=0.1,
                   help="reflex onset = first ramp angle where T_s reaches this fraction of its peak, (0, 1] "
                        "(default 0.1)")
    a.add_argument("--min-reflex-torque-nm", type=float, default=0.1,
                   help="a trial has a reflex when its peak T_s reaches this, N·m ≥ 0 (default 0.1)")
    a.add_argument("--plain-reflex-torque", action="store_true",
                   help="T_s = T_total - T_e only (docs/physics.md §5.2), without removing the measured viscous and "
                        "inertial torques")
    a.add_argument("--no-timeseries", action="store_true", help="do not write timeseries.parquet")
    a.add_argument("--no-figures", action="store_true", help="do not draw the PNG figures")
    a.add_argument("--dpi", type=int, default=DPI, help=f"resolution of the PNG figures, 30–600 (default {DPI})")


def add_law_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reflex-checkpoint", default=None, metavar="PATH",
                   help="use a trained neural reflex (python -m train.reflex) instead of the equations")


def register(subparsers) -> None:
    s = subparsers.add_parser("stretch", help="one model or parameter set over a list of velocities",
                              description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    m = s.add_argument_group("reflex parameters (paper Table I)")
    m.add_argument("--model", choices=MODELS, default="hybrid", help="spasticity model (default hybrid)")
    m.add_argument("--gain", type=float, default=None, help=f"gain G of the model, ≥ 0 (default {DEFAULT_GAIN:g})")
    m.add_argument("--threshold", type=float, default=None,
                   help=f"threshold λ of the model in [0, 1] (default: {HYBRID_THRESHOLD} for hybrid, the paper's "
                        "best match to patient data; 0.1 for the others, as in Table I)")
    for kind in ("length", "velocity", "force"):
        m.add_argument(f"--gain-{kind}", type=float, default=None, help=f"override G_{kind[0]} (≥ 0)")
        m.add_argument(f"--threshold-{kind}", type=float, default=None, help=f"override λ_{kind[0]} in [0, 1]")
    add_law_option(m)
    s.add_argument("--trajectory", default=None, metavar="FILE.csv",
                   help="recorded trajectory (CSV with header time_s,angle_deg) instead of the ramp")
    add_protocol_options(s, velocities=DEFAULT_VELOCITIES, profile_default=PROFILE_DEFAULT)
    add_analysis_options(s)
    add_output_options(s, out_default="torchelbow_stretch")
    s.set_defaults(func=run)


def check_analysis_options(args) -> None:
    from torchelbow.experiment.analysis import check_analysis_settings

    if not 30 <= args.dpi <= 600:
        raise CLIError(f"--dpi must lie in [30, 600], got {args.dpi}")
    try:
        check_analysis_settings(onset_fraction=args.onset_fraction, min_reflex_torque_nm=args.min_reflex_torque_nm)
    except ValueError as exc:
        option = "--onset-fraction" if "onset_fraction" in str(exc) else "--min-reflex-torque-nm"
        raise CLIError(f"{option}: {exc}") from None


def reflex_params(args):
    """The parameter set of ``--model``/``--gain``/``--threshold`` and the per-feedback overrides."""
    from torchelbow.control.reflex import ReflexParams, spasticity_preset

    if args.model == "none" and (args.gain is not None or args.threshold is not None):
        given = "--gain" if args.gain is not None else "--threshold"
        raise CLIError(f"{given} does not apply to --model none (reflexes off); drop it or choose a model, or set "
                       "one feedback with --gain-length/--gain-velocity/--gain-force")
    if args.model == "none":  # reflexes off: no gain or threshold to pass (the preset refuses them)
        preset = spasticity_preset("none")
    else:
        gain = DEFAULT_GAIN if args.gain is None else args.gain
        threshold = args.threshold if args.threshold is not None else (HYBRID_THRESHOLD if args.model == "hybrid"
                                                                       else None)
        with blame("--gain" if args.threshold is None else "--gain/--threshold"):
            preset = spasticity_preset(args.model, gain, threshold)
    values = {k: getattr(preset, k) for k in ReflexParams.GAINS + ReflexParams.THRESHOLDS}
    overridden = False
    for kind in ("length", "velocity", "force"):
        for prefix in ("gain", "threshold"):
            v = getattr(args, f"{prefix}_{kind}")
            if v is not None:
                values[f"{prefix}_{kind}"] = v
                overridden = True
                with blame(f"--{prefix}-{kind}", f"{v:g}"):
                    ReflexParams(**values)
    return ReflexParams(**values, model="custom" if overridden else preset.model)


def run(args: argparse.Namespace) -> int:
    from torchelbow.app.run import analyze_and_write, print_report, run_info, simulate
    from torchelbow.app.rundir import check_out_dir
    from torchelbow.control.reflex import ReflexParams, spasticity_preset
    from torchelbow.control.trajectory import RecordedTrajectory, TrajectoryError
    from torchelbow.experiment.protocol import Trial, validate_stretch
    from torchelbow.sim.plant import ElbowPlant

    # everything a user typed is checked before any simulation: out folder, numerics, protocol, model
    out = check_out_dir(args.out, overwrite=args.overwrite)
    dtype, device = resolve_dtype_device(args)
    check_analysis_options(args)
    params = reflex_params(args)
    trajectory = None
    if args.trajectory is not None:
        if args.start_angle is not None or args.end_angle is not None or args.velocities is not None:
            raise CLIError("--trajectory replaces the ramp: do not combine it with --start-angle, --end-angle "
                           "or --velocities")
        try:
            trajectory = RecordedTrajectory.from_csv(args.trajectory)
        except TrajectoryError as exc:
            raise CLIError(f"--trajectory: {exc}") from None
        velocities = [_mean_speed(trajectory)]
    else:
        velocities = parse_velocities(args.velocities if args.velocities is not None else DEFAULT_VELOCITIES)
    protocol = protocol_from_args(args)
    if trajectory is not None:  # the protocol's angles follow the file
        ang = np.asarray(trajectory.angle_deg)
        with blame("--trajectory", args.trajectory):
            if not float(ang.max()) > float(ang[0]):
                raise ValueError("the trajectory must stretch (extend) the elbow: its angle must rise above its "
                                 f"first sample ({float(ang[0]):g} deg)")
            protocol = replace(protocol, start_deg=float(ang.min()), end_deg=float(ang.max()))
    plant = ElbowPlant(gravity=protocol.gravity, dtype=dtype, device=device)
    trials = [Trial(params, v, params.model) for v in velocities]
    if not (params.model == "none" or all(float(getattr(params, g)) == 0 for g in ReflexParams.GAINS)):
        trials += [Trial(spasticity_preset("none"), v, "reflex-off") for v in velocities]
    with blame("--trajectory", args.trajectory) if trajectory is not None else contextlib.nullcontext():
        validate_stretch(trials, protocol, plant, trajectory=trajectory)
    law = None
    if args.reflex_checkpoint:
        from torchelbow.control.neural import load_reflex_checkpoint

        with blame("--reflex-checkpoint", args.reflex_checkpoint):
            law = load_reflex_checkpoint(args.reflex_checkpoint, dtype=dtype, device=device)

    result, wall, caught = simulate(trials, protocol, args, plant, dtype, device, trajectory, law)
    info = {**run_info(args), "profile": describe_profile(protocol)}

    def draw(an, folder, on_figure):
        from torchelbow.app.figures import stretch_figures

        return stretch_figures(an, folder, on_figure=on_figure, dpi=args.dpi), {}

    an, files, figs, _ = analyze_and_write(result, args, plant, out=out, info={**info, "simulation_wall_s": wall},
                                           trajectory=trajectory, draw=draw, n_figures=3)
    print_report(an, files, figs, out, wall, caught, compact=len(trials) > 40)
    return 0


def _mean_speed(trajectory) -> float:
    """Mean speed while moving, °/s (the trial's velocity label)."""
    ang = np.asarray(trajectory.angle_deg)
    t = np.asarray(trajectory.time_s)
    step = np.abs(np.diff(ang))
    moving = step > 1e-12
    return round(float(step[moving].sum() / np.diff(t)[moving].sum()), 6)

