"""``torchelbow paper``: the paper's Table I sweep (4 models × G = 1, 2, 3, the hybrid variants,
reflexes off at every velocity), its figures (Fig. 3–5) and a summary table."""

from __future__ import annotations

import argparse

from torchelbow.app.options import (
    add_output_options,
    add_protocol_options,
    blame,
    parse_velocities,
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
    add_protocol_options(p, velocities=DEFAULT_VELOCITIES, normalizers_default="paper")
    add_law_option(p)
    add_analysis_options(p)
    add_output_options(p, out_default="torchelbow_paper")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from torchelbow.app.run import analyze_and_write, print_report, run_info, simulate
    from torchelbow.app.rundir import check_out_dir
    from torchelbow.experiment.protocol import paper_trials
    from torchelbow.sim.plant import ElbowPlant

    out = check_out_dir(args.out, overwrite=args.overwrite)
    dtype, device = resolve_dtype_device(args)
    check_analysis_options(args)
    velocities = parse_velocities(args.velocities if args.velocities is not None else DEFAULT_VELOCITIES)
    protocol = protocol_from_args(args)
    plant = ElbowPlant(gravity=protocol.gravity, dtype=dtype, device=device)
    protocol.check(plant.q_range)
    for v in velocities:
        with blame("--velocities", f"{v:g}"):
            protocol.check_velocity(v)
    law = None
    if args.reflex_checkpoint:
        from torchelbow.control.neural import load_reflex_checkpoint

        with blame("--reflex-checkpoint", args.reflex_checkpoint):
            law = load_reflex_checkpoint(args.reflex_checkpoint, dtype=dtype, device=device)
    trials = paper_trials(velocities)
    result, wall, caught = simulate(trials, protocol, args, plant, dtype, device, None, law)

    def draw(an, folder, on_figure):
        from torchelbow.app.figures import paper_figures

        info = paper_figures(an, folder, on_figure=on_figure, dpi=args.dpi)
        extra = {"hybrid_vs_mcpherson_rmse_nm": info["rmse_nm"], "hybrid_vs_mcpherson_points": info["rmse_points"],
                 "hybrid_vs_mcpherson_skipped": info["rmse_skipped"]}
        return info["files"], {**extra, "_hybrid_trial": info["hybrid_trial"]}

    info = {**run_info(args), "simulation_wall_s": wall}
    an, files, figs, extra = analyze_and_write(result, args, plant, out=out, info=info, draw=draw, n_figures=4)
    notes = []
    if MCPHERSON_VELOCITY_DEG_S not in velocities:
        notes.append(f"McPherson et al. 2019 comparison skipped: it is made at {MCPHERSON_VELOCITY_DEG_S:g} °/s "
                     f"only (the velocity of the patient data), which is not among --velocities")
    elif extra.get("hybrid_vs_mcpherson_rmse_nm") is not None:
        m = an.metrics[extra["_hybrid_trial"]]
        notes.append(f"hybrid (G=2, λ=0.35, {m.velocity_deg_s:g} °/s) reflex torque vs McPherson et al. 2019: "
                     f"RMSE = {extra['hybrid_vs_mcpherson_rmse_nm']:.2f} N·m over "
                     f"{extra['hybrid_vs_mcpherson_points']} reference points")
    print_report(an, files, figs, out, wall, caught, compact=True, notes=notes)
    return 0
