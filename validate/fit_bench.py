"""Benchmark: gradient fit (``torchelbow.experiment.fitting``) vs a gradient-free baseline (CMA-ES), side by side.

``python -m validate.fit_bench`` fits two problems with both optimisers on the *same loss*
(:class:`torchelbow.experiment.fitting.StretchLoss`, the RMSE of the reflex torque ``T_s``) and prints, in one
run, the wall time, the number of simulated parameter sets and the final RMSE of each:

* ``mcpherson`` — the paper's case: the hybrid model's ``G`` and ``λ`` (2 parameters, bounds
  ``[0, 10] × [0, 1]``) fitted to the McPherson et al. 2019 curve at 90 °/s, full protocol;
  both start at the paper's hand-picked ``G = 2, λ = 0.35`` (its RMSE is printed too, and the
  RMSE on a (G, λ) grid, which shows the gain–threshold valley; ``--no-landscape`` skips it).
* ``many`` — 18 parameters: per-muscle gains and thresholds of all three feedbacks (6 fields × 3
  reflex muscles) fitted to curves that torchelbow generates from known parameters at the nine
  velocities 10…90 °/s; both start at the defaults (gains 1, thresholds 0.2). Not all 18 are
  identifiable from torque (see tests/test_fitting.py), so the RMSE is the measure, not the
  parameter error (printed for information).

Budget: **the same wall time**. The gradient fit runs first (L-BFGS, ``--restarts`` as one batch,
``--iterations``); CMA-ES (``cma`` package, on the parameters normalised to ``[0, 1]`` with the
same bounds, ``sigma0 = 0.2``, from the same start) then gets as many seconds as the gradient
fit took (restarting with a doubled population, IPOP, whenever it stops by itself with budget
left; ``--cma-time-factor F``: F times as many, so that a goal such as "the gradient fit
reaches its RMSE in a fifth of CMA-ES's time" can be decided; its RMSE at the gradient fit's wall
time is reported too, ``rmse_at_gradient_wall_nm``, and when it first reached the gradient fit's RMSE,
``s_to_gradient_rmse``), each generation's population evaluated as one
batch through the loss (no gradient).
Both include their own compilation (``--compile aot``, the default: ahead-of-time builds, the
gradient by forward mode for the McPherson case's 2 parameters and by reverse mode through a build
pair for the 18-parameter case, :mod:`torchelbow.sim.aot_vjp`; ``step`` or ``scan``:
``torch.compile``; ``--no-compile`` for eager). ``--budget evals`` instead gives CMA-ES as many
simulated parameter sets as the gradient fit used (each gradient evaluation of ``R`` restarts
counts ``R``; a backward costs ≈ 2× a forward, so this favours CMA-ES in time).

Seeds: ``--seeds 0,1,2`` runs every case once per seed (the seed draws the gradient fit's random
restarts and CMA-ES's samples) and prints the spread over the seeds (median, min, max, std of the
RMSE and the wall time; the first seed's gradient time includes compiling the rollout, later
seeds reuse it). The McPherson rows also report the fit's ``rmse_grid_nm`` (81–148° grid) and the
hand-picked G = 2, λ = 0.35's.

The 18-parameter case runs the full paper protocol (the 10 °/s trial lasts 9.3 s, 4651 steps; one
loss + gradient evaluation of 2 restarts × 9 velocities takes ≈ 1.2 s through the ``aot`` build pair,
≈ 7 s with ``step``);
``--many-protocol short`` uses 80°→130° with 0.2 s holds (2701 steps) instead. Sizes are flags;
the default run takes ≈ 15–20 min on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchelbow.experiment.fitting import (
    FitConfig,
    ReferenceCurve,
    StretchLoss,
    default_fit_parameters,
    fit_reflex,
    load_reference_csv,
)
from torchelbow.experiment.protocol import PAPER_VELOCITIES_DEG_S, StretchProtocol
from torchelbow.control.reflex import spasticity_preset
from .report import write_json

__all__ = ["main", "run_cma", "landscape", "mcpherson_problem", "many_problem", "MANY_TRUTH"]

MCPHERSON = Path(__file__).resolve().parents[1] / "assets" / "mcpherson2019_reflex_torque.csv"
FIELDS6 = ("gain_length", "gain_velocity", "gain_force", "threshold_length", "threshold_velocity", "threshold_force")
#: known per-muscle parameters (BIClong, BICshort, BRA) of the 18-parameter case: a hybrid-like
#: patient with muscle-specific gains and thresholds and a weak force feedback
MANY_TRUTH = {
    "gain_length": (1.5, 1.0, 2.0), "gain_velocity": (1.0, 1.5, 0.5), "gain_force": (0.5, 0.3, 0.2),
    "threshold_length": (0.3, 0.2, 0.35), "threshold_velocity": (0.3, 0.25, 0.2), "threshold_force": (0.1, 0.15, 0.1),
}


@contextlib.contextmanager
def _compiled_as(loss: StretchLoss, compile: bool | str):
    """``loss`` with its rollouts' ``compile`` set to ``compile`` inside the block, restored after."""
    before, loss.compile = loss.compile, compile
    try:
        yield loss
    finally:
        loss.compile = before


def _eager_rmse(loss: StretchLoss, values: torch.Tensor) -> torch.Tensor:
    """The loss without gradient and without compiling (one-off evaluations)."""
    with _compiled_as(loss, False), torch.no_grad():
        return loss(values)


def mcpherson_problem(compile: bool | str = True, profile: str = "custom"):
    """(loss, initial values) of the McPherson case under a protocol profile (``custom``: the step ramp,
    ``StretchProtocol(ramp="step")``; ``published`` replays the 90 °/s robot recording)."""
    curve = load_reference_csv(MCPHERSON, 90.0)
    # custom: the step ramp, on which the README's numbers were measured (re-measure before moving it to
    # the library's smooth default)
    protocol = StretchProtocol(ramp="step") if profile == "custom" else profile
    loss = StretchLoss([curve], default_fit_parameters("hybrid"), spasticity_preset("hybrid", 0.0), protocol,
                       compile=compile)
    return loss, {"gain": 2.0, "threshold": 0.35}


def many_problem(protocol: StretchProtocol, compile: bool | str = True, velocities=PAPER_VELOCITIES_DEG_S):
    """(loss, initial values, true values) of the 18-parameter case; references generated by
    torchelbow (T_s exactly as the loss extracts it) at every 2° inside the stretch."""
    params = default_fit_parameters("hybrid", per_muscle=True, fields=list(FIELDS6))
    angles = np.arange(protocol.start_deg + 4.0, protocol.end_deg - 1.0, 2.0)
    zero = [ReferenceCurve(float(v), angles, np.zeros_like(angles)) for v in velocities]
    base = spasticity_preset("hybrid", 0.0)
    gen = StretchLoss(zero, params, base, protocol, compile=False)
    muscles = ("BIClong", "BICshort", "BRA")
    truth = {f"{f}[{m}]": MANY_TRUTH[f][i] for f in FIELDS6 for i, m in enumerate(muscles)}
    x = torch.tensor([[truth[p.name] for p in params]], dtype=torch.float64)
    with torch.no_grad():
        ref = gen.predict(x)[0].numpy()
    curves = [ReferenceCurve(c.velocity_deg_s, angles, ref[i]) for i, c in enumerate(zero)]
    loss = StretchLoss(curves, params, base, protocol, plant=gen.plant, compile=compile, passive=gen.passive)
    return loss, {}, truth


def landscape(loss: StretchLoss, gains=np.linspace(0.5, 4.0, 8), thresholds=np.linspace(0.05, 0.95, 10)):
    """RMSE on a (G, λ) grid of a 2-parameter loss, one eager no-grad batch: (gains, thresholds, (G, λ) array)."""
    X = torch.tensor([[g, t] for g in gains for t in thresholds], dtype=loss.plant.dtype, device=loss.plant.device)
    return gains, thresholds, _eager_rmse(loss, X).cpu().numpy().reshape(len(gains), len(thresholds))


def _print_landscape(g, t, r, log=print) -> None:
    log("   RMSE [N·m] on a grid (rows G, columns λ); the valley runs from small G/small λ to large G/late λ:")
    log("   G\\λ " + "".join(f"{x:6.2f}" for x in t))
    for gi, row in zip(g, r):
        log(f"   {gi:4.2f} " + "".join(f"{min(x, 99.99):6.2f}" for x in row))
    i, j = np.unravel_index(np.argmin(r), r.shape)
    log(f"   grid minimum: G = {g[i]:.2f}, λ = {t[j]:.2f}: RMSE {r[i, j]:.4f} N·m")


def run_cma(loss: StretchLoss, initial: dict[str, float], *, time_budget_s: float | None = None,
            eval_budget: int | None = None, popsize: int | None = None, sigma0: float = 0.2, seed: int = 0) -> dict:
    """CMA-ES on ``loss`` in normalised coordinates (bounds = the parameters' ranges); each
    population is one batch. Runs until the time or evaluation budget (whichever is given) is
    spent. When CMA-ES stops by its own criteria (e.g. ``tolfun``, a converged local search) with
    budget left, it restarts from the same start with twice the population (IPOP-CMA-ES, Auger &
    Hansen 2005), as ``cma.fmin(..., restarts=, incpopsize=2)`` would: a budget is then a budget,
    not the first search's end. The result lists each search's stop reasons (``stops``)."""
    try:
        import cma
    except ImportError as exc:  # a test extra, not a dependency of the package
        raise SystemExit("python -m validate.fit_bench needs the 'cma' package: pip install -e '.[test]'") from exc
    if time_budget_s is None and eval_budget is None:
        raise ValueError("run_cma needs time_budget_s or eval_budget")

    params = loss.parameters
    lo = np.array([p.lower for p in params])
    hi = np.array([p.upper for p in params])
    x0 = np.array([(initial.get(p.name, p.initial) - p.lower) / (p.upper - p.lower) for p in params])

    def search(size: int | None, k: int):
        opts = {"bounds": [0.0, 1.0], "seed": seed + 1 + 1000 * k, "verbose": -9, "tolfun": 1e-12, "tolx": 1e-12,
                "tolstagnation": 10**9, "tolflatfitness": 10**9}
        if size:
            opts["popsize"] = size
        return cma.CMAEvolutionStrategy(x0, sigma0, opts)

    es = search(popsize, 0)
    first_popsize = es.popsize
    t0 = time.perf_counter()
    best, best_x, n_sets, gens, hist, hist_t, stops = math.inf, x0, 0, 0, [], [], []
    while True:
        elapsed = time.perf_counter() - t0
        if time_budget_s is not None and elapsed >= time_budget_s:
            break
        if eval_budget is not None and n_sets + es.popsize > eval_budget:
            break
        if es.stop():
            stops.append({"after_s": elapsed, "popsize": es.popsize, "reasons": sorted(str(k) for k in es.stop())})
            es = search(2 * es.popsize, len(stops))
            continue
        X = es.ask()
        vals = torch.tensor(lo + (hi - lo) * np.asarray(X), dtype=loss.plant.dtype, device=loss.plant.device)
        with torch.no_grad():
            f = loss(vals).cpu().numpy()
        f = np.where(np.isfinite(f), f, 1e6)  # a diverged rollout is just a bad point to CMA-ES
        es.tell(X, f.tolist())
        n_sets += len(X)
        gens += 1
        k = int(np.argmin(f))
        if f[k] < best:
            best, best_x = float(f[k]), np.asarray(X[k])
        hist.append(best)
        hist_t.append(time.perf_counter() - t0)
    values = lo + (hi - lo) * best_x
    return dict(rmse_nm=best, params={p.name: float(v) for p, v in zip(params, values)}, wall_s=time.perf_counter() - t0,
                parameter_sets=n_sets, generations=gens, popsize=first_popsize, restarts=len(stops), stops=stops,
                history=hist, history_wall_s=hist_t)


def _bench(name: str, loss: StretchLoss, initial: dict, cfg: FitConfig, args, truth: dict | None = None,
           log=print) -> dict:
    log(f"\n== {name}, seed {cfg.seed}: {len(loss.parameters)} parameters, {len(loss.curves)} curve(s), "
        f"{loss.n_used} points; gradient: {cfg.optimizer} {cfg.restarts} restarts × ≤ {cfg.iterations} iterations")
    t0 = time.perf_counter()
    grad = fit_reflex(loss, cfg, initial)
    grad_wall = time.perf_counter() - t0
    grad_sets = grad.n_evaluations * cfg.restarts
    log(f"   gradient: RMSE {grad.rmse_nm:.4f} N·m (start {grad.initial_rmse_nm:.4f}) in {grad_wall:.1f} s, "
        f"{grad.iterations} iterations, {grad.n_evaluations} evaluations × {cfg.restarts} = {grad_sets} parameter sets")
    factor = args.cma_time_factor
    budget = dict(time_budget_s=factor * grad_wall) if args.budget == "time" else dict(eval_budget=grad_sets)
    # CMA-ES evaluates large no-grad batches many times: it runs on its own best engine (the scan,
    # vectorised along the batch; its build counts in its time)
    cma_compile = args.cma_compile if loss.compile else False
    with _compiled_as(loss, cma_compile):
        cma_res = run_cma(loss, initial, popsize=args.popsize, seed=cfg.seed, **budget)
    cma_res["compile"] = cma_compile
    # read from its per-generation history: its best RMSE by the time the gradient fit had
    # finished, and when it first reached the gradient fit's RMSE (None: never within its budget)
    history = list(zip(cma_res["history"], cma_res["history_wall_s"]))
    at_grad = [f for f, t in history if t <= grad_wall]
    cma_res["rmse_at_gradient_wall_nm"] = at_grad[-1] if at_grad else math.inf
    cma_res["s_to_gradient_rmse"] = next((t for f, t in history if f <= grad.rmse_nm), None)
    log(f"   CMA-ES:   RMSE {cma_res['rmse_nm']:.4f} N·m in {cma_res['wall_s']:.1f} s, {cma_res['generations']} "
        f"generations (population {cma_res['popsize']}, {cma_res['restarts']} IPOP restarts) = "
        f"{cma_res['parameter_sets']} parameter sets")
    row = dict(case=name, seed=cfg.seed, n_parameters=len(loss.parameters), budget=args.budget,
               cma_time_factor=factor if args.budget == "time" else None,
               gradient=dict(rmse_nm=grad.rmse_nm, initial_rmse_nm=grad.initial_rmse_nm, wall_s=grad_wall,
                             rmse_grid_nm=grad.rmse_grid_nm, hand_picked_rmse_grid_nm=grad.hand_picked_rmse_grid_nm,
                             iterations=grad.iterations, evaluations=grad.n_evaluations, parameter_sets=grad_sets,
                             params=grad.params, history=grad.history),
               cma=cma_res)
    if truth is not None:
        for key, res in (("gradient", grad.params), ("cma", cma_res["params"])):
            err = {k: res[k] - truth[k] for k in truth}
            row[key]["max_abs_param_error"] = max(abs(v) for v in err.values())
            row[key]["param_error"] = err
    return row


def _table(rows: list[dict]) -> str:
    head = (f"{'case':<10} {'seed':>4} {'P':>3} {'optimiser':<10} {'wall [s]':>9} {'param sets':>10} "
            f"{'RMSE [N·m]':>11} {'start':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        g, c = r["gradient"], r["cma"]
        lines.append(f"{r['case']:<10} {r['seed']:>4} {r['n_parameters']:>3} {'L-BFGS':<10} {g['wall_s']:>9.1f} "
                     f"{g['parameter_sets']:>10d} {g['rmse_nm']:>11.4f} {g['initial_rmse_nm']:>8.3f}")
        lines.append(f"{'':<10} {'':>4} {'':>3} {'CMA-ES':<10} {c['wall_s']:>9.1f} {c['parameter_sets']:>10d} "
                     f"{c['rmse_nm']:>11.4f} {g['initial_rmse_nm']:>8.3f}")
        if "hand_picked_rmse_nm" in r:
            lines.append(f"{'':<10} {'':>3} {'hand-picked G=2, λ=0.35':<36} {r['hand_picked_rmse_nm']:>11.4f}")
    return "\n".join(lines)


def spread(rows: list[dict]) -> list[dict]:
    """Per case and optimiser, over the seeds: median, min and max of the RMSE and the wall time."""
    out = []
    for case in dict.fromkeys(r["case"] for r in rows):
        rs = [r for r in rows if r["case"] == case]
        for key, label in (("gradient", "L-BFGS"), ("cma", "CMA-ES")):
            entry = dict(case=case, optimiser=label, seeds=[r["seed"] for r in rs])
            for q in ("rmse_nm", "wall_s"):
                xs = np.array([r[key][q] for r in rs], dtype=np.float64)
                entry[q] = dict(median=float(np.median(xs)), min=float(xs.min()), max=float(xs.max()),
                                std=float(xs.std(ddof=1)) if xs.size > 1 and np.isfinite(xs).all() else
                                (0.0 if xs.size == 1 else float("nan")))
            out.append(entry)
    return out


def _spread_table(entries: list[dict]) -> str:
    head = f"{'case':<10} {'optimiser':<10} {'seeds':>5} {'RMSE median [min, max] (std) N·m':>44} {'wall median [min, max] s':>28}"
    lines = [head, "-" * len(head)]
    for e in entries:
        r, w = e["rmse_nm"], e["wall_s"]
        lines.append(f"{e['case']:<10} {e['optimiser']:<10} {len(e['seeds']):>5} "
                     f"{r['median']:>12.4f} [{r['min']:.4f}, {r['max']:.4f}] ({r['std']:.2g}){'':>6}"
                     f"{w['median']:>10.1f} [{w['min']:.1f}, {w['max']:.1f}]")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m validate.fit_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default="mcpherson,many", help="comma-separated: mcpherson, many (default both)")
    p.add_argument("--restarts", type=int, default=4, help="McPherson: gradient restarts (default 4)")
    p.add_argument("--iterations", type=int, default=30, help="McPherson: L-BFGS iterations (default 30)")
    p.add_argument("--many-restarts", type=int, default=2, help="18 parameters: restarts (default 2)")
    p.add_argument("--many-iterations", type=int, default=20, help="18 parameters: iterations (default 20)")
    p.add_argument("--many-protocol", choices=("short", "full"), default="full",
                   help="18 parameters: the paper protocol (default) or 80→130° with 0.2 s holds")
    p.add_argument("--optimizer", choices=("lbfgs", "adam"), default="lbfgs")
    p.add_argument("--profile", choices=("custom", "published", "physiological"), default="custom",
                   help="McPherson: the protocol profile (default custom: StretchProtocol(ramp='step'), the step ramp)")
    p.add_argument("--budget", choices=("time", "evals"), default="time",
                   help="CMA-ES budget: the gradient fit's wall time (default) or its number of parameter sets")
    p.add_argument("--cma-time-factor", type=float, default=1.0,
                   help="with --budget time: CMA-ES gets this many times the gradient fit's wall time (default 1)")
    p.add_argument("--popsize", type=int, default=None, help="CMA-ES population (default 4 + 3 ln P)")
    p.add_argument("--seed", type=int, default=0, help="seed of the restarts and of CMA-ES (default 0)")
    p.add_argument("--seeds", default=None,
                   help="several seeds, comma-separated (e.g. 0,1,2): each case runs once per seed and the spread "
                        "(median, min, max, std of RMSE and wall time) is printed; overrides --seed")
    engine = p.add_mutually_exclusive_group()  # --no-compile and an engine contradict each other
    engine.add_argument("--no-compile", action="store_true", help="eager rollouts")
    engine.add_argument("--compile", choices=("step", "scan", "aot"), default="aot",
                        help="the gradient fit's compiled engine (rollout's compile=): aot (the default: ahead-of-time "
                             "builds, the gradient by forward mode for up to 4 parameters, else by reverse mode through "
                             "a build pair), step (cached on disk) or scan")
    p.add_argument("--cma-compile", choices=("step", "scan"), default="scan",
                   help="CMA-ES's compiled engine (default scan: faster for its large no-grad batches)")
    p.add_argument("--progress", action="store_true", help="progress bar of the gradient fit")
    p.add_argument("--no-landscape", action="store_true", help="skip the McPherson (G, λ) grid")
    p.add_argument("--json", default=None, help="write the results to this file")
    args = p.parse_args(argv)
    if not args.cma_time_factor > 0:
        p.error(f"--cma-time-factor must be > 0, got {args.cma_time_factor}")
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = set(cases) - {"mcpherson", "many"}
    if unknown:
        p.error(f"unknown case(s) {sorted(unknown)}")
    try:
        seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else [args.seed]
    except ValueError:
        p.error(f"--seeds expects comma-separated integers, got {args.seeds!r}")
    if len(set(seeds)) != len(seeds) or any(x < 0 for x in seeds):
        p.error(f"--seeds must be distinct integers ≥ 0, got {seeds}")
    compile = False if args.no_compile else args.compile
    rows = []
    t_all = time.perf_counter()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, compile={compile}, budget={args.budget}")
    if "mcpherson" in cases:
        loss, initial = mcpherson_problem(compile, args.profile)
        hand = float(_eager_rmse(loss, torch.tensor([[2.0, 0.35]], dtype=torch.float64))[0])
        print(f"McPherson 90 °/s ({args.profile} profile): hand-picked hybrid G = 2, λ = 0.35: RMSE {hand:.4f} N·m")
        if not args.no_landscape:
            t0 = time.perf_counter()
            g, t, r = landscape(loss)
            _print_landscape(g, t, r)
            print(f"   ({r.size} parameter sets in one eager batch, {time.perf_counter() - t0:.1f} s; not part of the budget)")
        for seed in seeds:
            cfg = FitConfig(optimizer=args.optimizer, iterations=args.iterations, restarts=args.restarts, seed=seed,
                            progress=args.progress)
            row = _bench("mcpherson", loss, initial, cfg, args)
            row["hand_picked_rmse_nm"] = hand
            rows.append(row)
    if "many" in cases:
        # the step ramp: the workload the README's numbers were measured on (re-measure before moving
        # to the library's smooth default)
        protocol = (StretchProtocol(start_deg=80.0, end_deg=130.0, hold_before_s=0.2, hold_after_s=0.2, ramp="step")
                    if args.many_protocol == "short" else StretchProtocol(ramp="step"))
        t0 = time.perf_counter()
        loss, initial, truth = many_problem(protocol, compile)
        print(f"\n18-parameter references ({args.many_protocol} protocol {protocol.start_deg:g}→{protocol.end_deg:g}°, "
              f"9 velocities) generated in {time.perf_counter() - t0:.1f} s")
        for seed in seeds:
            cfg = FitConfig(optimizer=args.optimizer, iterations=args.many_iterations, restarts=args.many_restarts,
                            seed=seed, progress=args.progress, report_grid=False)
            rows.append(_bench("many", loss, initial, cfg, args, truth))
    budget_text = (f"{args.cma_time_factor:g} x the gradient fit's wall time" if args.budget == "time"
                   else "as many parameter sets as the gradient fit")
    print(f"\nbudget: CMA-ES gets {budget_text}"
          f"; total {time.perf_counter() - t_all:.0f} s\n")
    print(_table(rows))
    if len(seeds) > 1:
        print(f"\nspread over seeds {seeds} (the first seed's gradient wall time includes compiling the rollout; "
              "later seeds reuse it):\n")
        print(_spread_table(spread(rows)))
    for r in rows:
        if "max_abs_param_error" in r["gradient"]:
            print(f"\n{r['case']}: max |parameter error| gradient {r['gradient']['max_abs_param_error']:.3f}, "
                  f"CMA-ES {r['cma']['max_abs_param_error']:.3f} (not all 18 are identifiable from torque)")
    if args.json:
        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
