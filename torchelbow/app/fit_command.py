"""``torchelbow fit``: fit gains/thresholds (and optionally the delay) of a spasticity model to
reference reflex-torque curves (CSV ``angle_deg,torque_nm``) by backprop through the stretch
rollouts; writes ``fit.json``, ``fit.png`` and ``manifest.json`` into ``--out``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import fields, replace

from torchelbow.app.options import (
    CLIError,
    add_output_options,
    add_protocol_options,
    blame,
    describe_profile,
    protocol_from_args,
    resolve_dtype_device,
)

__all__ = ["register", "FIT_OPTIONS", "PROFILE_DEFAULT"]

#: a virtual patient is fitted with the paper's text by default (30 ms delay, reflex every step, smooth
#: ramp): those settings are physiological quantities; ``--profile published`` fits under the settings of
#: the published figures (with ``--trajectory`` the recording of the measurement)
PROFILE_DEFAULT = "physiological"

#: ``--option`` → :class:`~torchelbow.experiment.fitting.FitConfig` field (defaults read from the dataclass)
FIT_OPTIONS: dict[str, tuple[str, type]] = {
    "--optimizer": ("optimizer", str), "--iterations": ("iterations", int), "--tolerance": ("tolerance", float),
    "--learning-rate": ("learning_rate", float), "--restarts": ("restarts", int), "--seed": ("seed", int)}


def register(subparsers) -> None:
    from torchelbow.experiment.fitting import FitConfig

    defaults = {f.name: f.default for f in fields(FitConfig)}
    f = subparsers.add_parser("fit", help="fit reflex parameters to measured torque-angle curves by gradient",
                              description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    r = f.add_argument_group("references and model")
    r.add_argument("--reference", action="append", required=True, metavar="FILE.csv",
                   help="reference curve (repeat for several; pair each with a --velocity)")
    r.add_argument("--velocity", action="append", type=float, required=True, metavar="DEG_S",
                   help="stretch velocity of each reference, deg/s")
    r.add_argument("--trajectory", action="append", default=None, metavar="FILE.csv",
                   help="the robot trajectory the reference was measured with (CSV time_s,angle_deg, e.g. "
                        "assets/robot_trajectories/stretch_90_deg_s.csv); give one per --reference, in the same "
                        "order (default: the profile's ramp or recording of each velocity)")
    r.add_argument("--model", choices=("length", "velocity", "force", "hybrid"), default="hybrid",
                   help="spasticity model (default hybrid)")
    r.add_argument("--params", default=None,
                   help="comma-separated ReflexParams fields to fit each on its own (default: the model's "
                        "gain and threshold; the hybrid ties length and velocity)")
    r.add_argument("--per-muscle", action="store_true", help="one value per reflex muscle")
    r.add_argument("--fit-delay", action="store_true", help="also fit the reflex delay")
    r.add_argument("--initial", default=None, metavar="NAME=VALUE,...",
                   help="initial values, e.g. gain=2,threshold=0.35 (default: each parameter's own)")
    o = f.add_argument_group("optimiser (defaults: torchelbow.experiment.fitting.FitConfig)")
    o.add_argument("--optimizer", choices=("adam", "lbfgs"), default=None,
                   help=f"default {defaults['optimizer']}")
    o.add_argument("--iterations", type=int, default=None, help=f"maximum iterations (default {defaults['iterations']})")
    o.add_argument("--tolerance", type=float, default=None,
                   help=f"relative improvement to stop at (default {defaults['tolerance']:g})")
    o.add_argument("--learning-rate", type=float, default=None,
                   help=f"Adam learning rate (default {defaults['learning_rate']:g})")
    o.add_argument("--restarts", type=int, default=None,
                   help=f"random restarts run as one batch (default {defaults['restarts']})")
    o.add_argument("--seed", type=int, default=None, help=f"seed of the restarts (default {defaults['seed']})")
    engine = o.add_mutually_exclusive_group()  # --no-compile and an engine contradict each other
    engine.add_argument("--no-compile", action="store_true", help="run the rollouts eagerly (no torch.compile)")
    engine.add_argument("--compile", choices=("aot", "step", "scan"), default="aot",
                        help="the compiled engine: aot (default: the gradient by forward mode, one tangent per "
                             "fitted parameter, through an ahead-of-time build of the step and its tangent, built "
                             "once per machine and fit layout and loaded in milliseconds; best for a few "
                             "parameters), step (reverse mode, each step one graph, built once per machine and "
                             "cached on disk) or scan (reverse mode, the whole rollout one graph: faster per step, "
                             "built again in every process)")
    o.add_argument("--checkpoint-every", type=int, default=None, metavar="STEPS",
                   help="gradient checkpointing every STEPS plant steps, ≥ 1 (less memory, more compute)")
    add_protocol_options(f, velocities=None, backend=False, profile_default=PROFILE_DEFAULT)
    add_output_options(f, out_default="torchelbow_fit")
    f.set_defaults(func=run)


def parse_initial(text: str | None) -> dict[str, float]:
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


def fit_config(args: argparse.Namespace):
    """FitConfig of the options given, each checked by the dataclass on its own (to name it)."""
    from torchelbow.experiment.fitting import FitConfig

    changes = {}
    for option, (field, _) in FIT_OPTIONS.items():
        value = getattr(args, field)
        if value is not None:
            with blame(option, value):
                FitConfig(**{field: value})
            changes[field] = value
    return FitConfig(**changes, progress=not args.no_progress)


def fit_parameters(args: argparse.Namespace, protocol):
    """The fitted parameters with the ``--initial`` values, each checked against its bounds."""
    from torchelbow.experiment import fitting

    fields_ = [f.strip() for f in args.params.split(",")] if args.params else None
    with blame("--params" if args.params else "--model", args.params or args.model):
        params = fitting.default_fit_parameters(args.model, per_muscle=args.per_muscle, fit_delay=args.fit_delay,
                                                fields=fields_, muscles=tuple(protocol.reflex.muscles))
    initial = parse_initial(args.initial)
    names = [p.name for p in params]
    unknown = sorted(set(initial) - set(names))
    if unknown:
        raise CLIError(f"--initial names unknown parameter(s) {unknown}; fitted: {names}")
    out = []
    for p in params:
        if p.name in initial:
            with blame("--initial", f"{p.name}={initial[p.name]:g}"):
                p = replace(p, initial=initial[p.name])
        out.append(p)
    return out


def run(args: argparse.Namespace) -> int:
    import torch

    from torchelbow.app.figures import plot_fit
    from torchelbow.app.rundir import RunDir, check_out_dir
    from torchelbow.app.run import run_info
    from torchelbow.control.reflex import spasticity_preset
    from torchelbow.experiment import fitting
    from torchelbow.sim.plant import ElbowPlant

    # every option is checked before the first simulation
    out = check_out_dir(args.out, overwrite=args.overwrite)
    dtype, device = resolve_dtype_device(args)
    if len(args.reference) != len(args.velocity):
        raise CLIError(f"give one --velocity per --reference (got {len(args.reference)} references and "
                       f"{len(args.velocity)} velocities)")
    curves = [fitting.load_reference_csv(path, v) for path, v in zip(args.reference, args.velocity)]
    if args.checkpoint_every is not None and not args.no_compile and args.compile == "aot":
        raise CLIError("--checkpoint-every applies to gradients by autograd (--compile step or scan, or --no-compile); "
                       "--compile aot (the default) takes them by forward mode, which keeps no graph to checkpoint")
    trajectories = None
    if args.trajectory is not None:
        from torchelbow.control.trajectory import RecordedTrajectory

        if len(args.trajectory) != len(args.reference):
            raise CLIError(f"give one --trajectory per --reference (got {len(args.trajectory)} trajectories and "
                           f"{len(args.reference)} references)")
        trajectories = []
        for path in args.trajectory:
            with blame("--trajectory", path):
                trajectories.append(RecordedTrajectory.from_csv(path))
    protocol = protocol_from_args(args)
    config = fit_config(args)
    params = fit_parameters(args, protocol)
    plant = ElbowPlant(gravity=protocol.gravity, dtype=dtype, device=device)
    for c in curves:
        with blame("--velocity", f"{c.velocity_deg_s:g}"):
            protocol.check_velocity(c.velocity_deg_s)

    t0 = time.perf_counter()
    # StretchLoss checks the protocol, the trajectories and checkpoint_every before any simulation
    extra = {} if trajectories is None else {"trajectories": trajectories}
    loss = fitting.StretchLoss(curves, params, spasticity_preset(args.model, 0.0), protocol, plant=plant,
                               dtype=dtype, device=device, compile=False if args.no_compile else args.compile,
                               checkpoint_every=args.checkpoint_every, **extra)
    if loss.n_excluded:
        print(f"note: {loss.n_excluded} of {loss.n_used + loss.n_excluded} reference points lie outside the "
              f"stretch range [{protocol.start_deg:g}, {protocol.end_deg:g}] deg and are not fitted")
    if not args.no_compile and not args.no_progress:
        how = "ahead of time, forward mode" if args.compile == "aot" else f"torch.compile, {args.compile}"
        print(f"torchelbow: compiled rollouts ({how}): the first iteration takes longest "
              "(it builds them, or loads them from the compile cache)", file=sys.stderr)
    info = {**run_info(args), "profile": describe_profile(protocol)}
    try:
        result = fitting.fit_reflex(loss, config)
    except fitting.FitDivergedError as exc:
        print(f"torchelbow: fit diverged: {exc} (nothing written to {out})", file=sys.stderr)
        return 1
    initial = {p.name: p.initial for p in params}
    with RunDir(out, info) as run_dir:
        doc = result.to_json()
        doc["wall_s"] = time.perf_counter() - t0  # includes the passive baseline runs and compilation
        doc.update(profile=protocol.profile, profile_description=describe_profile(protocol),
                   model=args.model, optimizer=config.optimizer, restarts=config.restarts,
                   references=[{"file": str(c.source), "velocity_deg_s": c.velocity_deg_s,
                                "trajectory": None if args.trajectory is None else args.trajectory[i]}
                               for i, c in enumerate(curves)],
                   protocol=dict(start_deg=protocol.start_deg, end_deg=protocol.end_deg,
                                 normalizers=protocol.normalizers if isinstance(protocol.normalizers, str)
                                 else "custom",
                                 reflex_delay_ms=1000.0 * float(protocol.reflex.delay_s),
                                 reflex_period_ms=None if protocol.reflex.period_s is None
                                 else 1000.0 * protocol.reflex.period_s),
                   reflex_torque_definition=protocol.reflex_torque + " (docs/physics.md §5.2, "
                                                                     "torchelbow.experiment.analysis.reflex_torque)")
        (run_dir.path / "fit.json").write_text(json.dumps(doc, indent=2))
        best = torch.tensor([[result.params[p.name] for p in params]], dtype=dtype, device=device)
        start = torch.tensor([[initial[p.name] for p in params]], dtype=dtype, device=device)
        # both parameter sets in one rollout (its cost is per step, nearly not per trial)
        both = loss.reflex_curves(torch.cat([best, start]))
        plot_fit(curves, both[:len(curves)], both[len(curves):], result, run_dir.path / "fit.png",
                 profile=protocol.profile)
    print(f"fitted {', '.join(f'{k} = {v:.4g}' for k, v in result.params.items())}: RMSE {result.rmse_nm:.3f} N·m "
          f"(initial {result.initial_rmse_nm:.3f}) in {result.iterations} iterations, {doc['wall_s']:.1f} s")
    print(f"wrote {out / 'fit.json'} and {out / 'fit.png'}")
    return 0
