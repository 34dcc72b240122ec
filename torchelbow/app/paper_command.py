"""``torchelbow paper``: the paper's Table I sweep (4 models × G = 1, 2, 3, the hybrid variants,
reflexes off at every velocity), its figures (Fig. 3–5) and a summary table."""

from __future__ import annotations

import argparse

from torchelbow.app.options import (
    add_output_options,
    add_protocol_options,
    blame,
    parse_velocities,
    describe_profile,
    protocol_from_args,
    resolve_dtype_device,
)
from torchelbow.app.stretch_command import DEFAULT_VELOCITIES, add_analysis_options, add_law_option, \
    check_analysis_options

__all__ = ["register", "MCPHERSON_VELOCITY_DEG_S"]

#: McPherson et al. 2019's curve was measured at 90 °/s: the comparison is made there only
MCPHERSON_VELOCITY_DEG_S = 90.0


def register(subparsers) -> None:
    p = subparsers.add_parser("paper", help="the paper's Table I sweep, its figures and a summary table",
                              description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    add_protocol_options(p, velocities=DEFAULT_VELOCITIES, profile_default="published")
    add_law_option(p)
    add_analysis_options(p)
    add_output_options(p, out_default="torchelbow_paper")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from torchelbow.app.run import analyze_and_write, print_report, run_info, simulate
    from torchelbow.app.rundir import check_out_dir
    from torchelbow.experiment.analysis import mcpherson_comparison
    from torchelbow.experiment.protocol import paper_trials, validate_stretch
    from torchelbow.sim.plant import ElbowPlant

    out = check_out_dir(args.out, overwrite=args.overwrite)
    dtype, device = resolve_dtype_device(args)
    check_analysis_options(args)
    velocities = parse_velocities(args.velocities if args.velocities is not None else DEFAULT_VELOCITIES)
    protocol = protocol_from_args(args)
    plant = ElbowPlant(gravity=protocol.gravity, dtype=dtype, device=device)
    for v in velocities:
        with blame("--velocities", f"{v:g}"):
            protocol.check_velocity(v)
    trials = paper_trials(velocities, profile=protocol)
    validate_stretch(trials, protocol, plant)
    law = None
    if args.reflex_checkpoint:
        from torchelbow.control.neural import load_reflex_checkpoint

        with blame("--reflex-checkpoint", args.reflex_checkpoint):
            law = load_reflex_checkpoint(args.reflex_checkpoint, dtype=dtype, device=device)
    result, wall, caught = simulate(trials, protocol, args, plant, dtype, device, None, law)

    def draw(an, folder, on_figure):
        from torchelbow.app.figures import paper_figures

        info = paper_figures(an, folder, on_figure=on_figure, dpi=args.dpi)
        return info["files"], {"fig5_hybrid_variants": info["variants"]}

    info = {**run_info(args), "profile": describe_profile(protocol), "simulation_wall_s": wall}
    an, files, figs, extra = analyze_and_write(result, args, plant, out=out, info=info, draw=draw, n_figures=4,
                                               extra=lambda an: _mcpherson(mcpherson_comparison(an)))
    notes = []
    cmp = mcpherson_comparison(an)
    if MCPHERSON_VELOCITY_DEG_S not in velocities:
        notes.append(f"McPherson et al. 2019 comparison skipped: it is made at {MCPHERSON_VELOCITY_DEG_S:g} °/s "
                     f"only (the velocity of the patient data), which is not among --velocities")
    elif cmp.rmse_nm is None:
        notes.append(f"McPherson et al. 2019 comparison: {cmp.reason}")
    else:
        notes.append(f"hybrid (G=2, λ=0.35, 90 °/s) reflex torque vs McPherson et al. 2019: RMSE = {cmp.rmse_nm:.2f} "
                     f"N·m over {cmp.n_points} reference points ({protocol.profile} profile)")
    print_report(an, files, figs, out, wall, caught, compact=True, notes=notes)
    return 0


def _mcpherson(cmp) -> dict[str, object]:
    return {"hybrid_vs_mcpherson_rmse_nm": cmp.rmse_nm, "hybrid_vs_mcpherson_points": cmp.n_points,
            "hybrid_vs_mcpherson_skipped": cmp.reason or None}
