"""Smoke test of ``python -m validate bench`` at its tiny ``--quick`` size.

No timing is asserted (timings are the benchmark's output, not a property of the code); the test
checks that every section runs, that the JSON has the documented keys, and that the controllers
the MuJoCo paths use (plain Python per step, numpy vectorised) produce the torch path's robot
torque trace, and the compiled rollout the eager one: otherwise the benchmark would time
different work on each path.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from validate.__main__ import main


@pytest.fixture(scope="module")
def quick(tmp_path_factory) -> dict:
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    assert main(["bench", "--quick", "--json", str(path)]) == 0
    return json.loads(path.read_text())


def test_json_has_the_documented_keys(quick):
    ps = quick["paper_sweep"]
    assert {"mujoco_s", "mujoco_batch_s", "torch_s", "speedup", "speedup_vs_batch"} <= set(ps)
    assert ps["speedup"] == pytest.approx(ps["mujoco_s"] / ps["torch_s"])
    assert ps["speedup_vs_batch"] == pytest.approx(ps["mujoco_batch_s"] / ps["torch_s"])
    assert ps["torch_s"] == min(ps["torch_variants_s"].values())
    rows = quick["throughput"]
    assert [r["batch"] for r in rows] == [1, 4]
    assert all({"batch", "torch_steps_per_s", "mujoco_steps_per_s"} <= set(r) for r in rows)
    assert all(r["torch_steps_per_s"] > 0 and r["mujoco_steps_per_s"] > 0 for r in rows)
    bw = quick["backward"]
    head = bw["variants"][bw["variant"]]
    assert quick["backward_ratio"] == pytest.approx(head["forward_backward_s"] / head["forward_s"])
    mem = quick["memory"]
    assert {"no_checkpoint_mb", "checkpoint_mb"} <= set(mem) and all(math.isfinite(mem[k]) for k in
                                                                    ("no_checkpoint_mb", "checkpoint_mb"))
    assert set(quick["targets"]) and all(isinstance(v, bool) for v in quick["targets"].values())
    assert quick["sections"] == ["paper_sweep", "throughput", "backward_ratio", "memory", "end_to_end"]
    e2e = quick["end_to_end"]
    assert e2e["velocities"] == [90.0]
    assert all(e2e[k] > 0 for k in ("paper_cold_s", "paper_warm_s", "paper_step_cold_s", "paper_step_warm_s",
                                     "mujoco_sequential_s"))
    assert e2e["runs"]["mujoco"]["argv"][-3:-1] == ["mujoco", "--out"]
    # both simulators run the same steps in the throughput rows
    assert all(r["torch_steps"] == r["mujoco_steps"] for r in rows)
    assert ps["mujoco_batch_setup_s"] > 0 and all(r["mujoco_setup_s"] > 0 for r in rows)


def test_markdown_tables_render_from_the_json(quick):
    from validate.bench import markdown_tables

    md = markdown_tables(quick)
    assert md.startswith("Measured by `python -m validate bench --quick --json "), md[:120]  # the run's own command
    assert "| paper sweep (2 stretches" in md and "| batch | steps (both) |" in md
    assert "forward+backward / forward" in md and "Targets:" in md


def test_the_timed_backward_computes_the_gradient(quick):
    """What ``backward_ratio`` times is the real gradient: the benchmark's gradient of its loss
    (mean squared robot torque over the first steps, w.r.t. each trial's reflex length+velocity
    gains) equals a central difference of the same loss computed on the MuJoCo backend."""
    from torchelbow.control.reflex import ReflexParams, spasticity_preset
    from torchelbow.experiment.protocol import Trial, run_stretch

    bw = quick["backward"]
    grad = torch.tensor(bw["variants"][bw["variant"]]["grad"], dtype=torch.float64)  # (B, R)
    B, R = grad.shape
    T = bw["steps"]
    from dataclasses import replace

    from validate.bench import BENCH_PROTOCOL

    protocol = replace(BENCH_PROTOCOL, hold_before_s=bw["hold_before_s"])  # the benchmark's (step) ramp
    presets = [spasticity_preset(m, g) for m in ("length", "velocity", "force", "hybrid") for g in (1.0, 2.0, 3.0)]

    def loss(gains: torch.Tensor) -> float:
        trials = [Trial(ReflexParams(gain_length=gains[b].tolist(), gain_velocity=gains[b].tolist(),
                                     gain_force=presets[b].gain_force, threshold_length=presets[b].threshold_length,
                                     threshold_velocity=presets[b].threshold_velocity,
                                     threshold_force=presets[b].threshold_force), 90.0) for b in range(B)]
        res = run_stretch(trials, protocol, backend="mujoco", record=("motor_torque",))
        return float((res.record.motor_torque[:, :T] ** 2).mean())

    eps = 1e-5
    fd = torch.zeros(B, R, dtype=torch.float64)
    for b in range(B):
        for r in range(R):
            e = torch.zeros(B, R, dtype=torch.float64)
            e[b, r] = eps
            fd[b, r] = (loss(2.0 + e) - loss(2.0 - e)) / (2 * eps)
    print(f"benchmark gradient {grad.tolist()}\nMuJoCo central difference {fd.tolist()}")
    assert float(fd.abs().max()) > 1e-3  # the loss depends on the gains in these steps
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=1e-7)


def test_all_paths_run_the_same_stretch(quick):
    c = quick["paper_sweep"]["checks"]
    assert c["trials_in_joint_range"] == 2
    # float64 everywhere: MuJoCo vs torch parity is ~1e-11 N·m on a ±30 N·m trace (tests/test_protocol.py)
    assert c["mujoco_vs_torch_all_in_range_max_abs_nm"] <= 1e-9
    assert c["mujoco_batch_vs_torch_all_in_range_max_abs_nm"] <= 1e-9
    assert c["step_float64_vs_eager_float64_max_abs_nm"] <= 1e-9  # the quick run's compiled variant
    # float32: round-off of a 30 N·m torque through a closed loop; the 50 °/s ramp ends on the step
    # grid (5.06 N·m apart there with a float32 clock; tests/test_protocol.py measures the rest)
    assert c["eager_float32_vs_eager_float64_max_abs_nm"] <= 1e-2


def test_throughput_runs_past_the_trials_end_on_both_sides():
    """The throughput section gives both simulators the same number of steps, also more than the
    trial's own length (the reference then holds its last value on both sides; the MuJoCo path's
    reference was once sampled only up to the trial's end and failed with an IndexError)."""
    from dataclasses import replace

    from torchelbow.sim.plant import ElbowPlant
    from validate.bench import BENCH_PROTOCOL, QUICK, _batch_trials, bench_throughput, throughput_steps
    from torchelbow.conventions import n_steps

    trial_steps = n_steps(float(BENCH_PROTOCOL.hold_before_s + 80.0 / _batch_trials(1)[0].velocity_deg_s
                                + BENCH_PROTOCOL.hold_after_s), 0.002)
    cfg = replace(QUICK, throughput_batches=(1,), throughput_steps=trial_steps + 50, throughput_sim_steps=10 ** 6)
    assert throughput_steps(cfg, 1) > trial_steps
    plants = {dt: ElbowPlant(gravity=BENCH_PROTOCOL.gravity, dtype=dt) for dt in (torch.float32, torch.float64)}
    row = bench_throughput(cfg, plants)["rows"][0]
    assert row["torch_steps"] == row["mujoco_steps"] == trial_steps + 50
    assert row["torch_steps_per_s"] > 0 and row["mujoco_steps_per_s"] > 0


def test_the_five_times_cma_goal_is_decided_per_seed_or_undecided():
    """≥ 5× less wall than CMA-ES: met when every seed's CMA-ES reached the gradient fit's RMSE no
    sooner than 5× its time, or never within a budget of ≥ 5×; not met when one seed's did sooner;
    undecided when CMA-ES's budget was shorter than 5× and it did not reach that RMSE."""
    from validate.bench import _five_times_less_than_cma

    def fit(factor, *to_same):
        return {"cma_time_factor": factor,
                "many_runs": [{"gradient_wall_s": 100.0, "cma_s_to_same_rmse": t} for t in to_same]}

    assert _five_times_less_than_cma(fit(5.0, None, None, 510.0)) is True
    assert _five_times_less_than_cma(fit(5.0, None, 499.0)) is False
    assert _five_times_less_than_cma(fit(1.0, None, None)) is None
    assert _five_times_less_than_cma(fit(1.0, None, 90.0)) is False
    assert _five_times_less_than_cma({"many_runs": [{"gradient_wall_s": 1.0, "cma_s_to_same_rmse": None}]}) is None


def test_the_18_parameter_goal_reads_the_first_run_and_the_later_ones_apart():
    """The goal "≤ 60 s first run": the first seed's fit (it makes the builds) decides it, not the
    median over the seeds, whose later fits load them; the later seeds decide "again"."""
    from validate.bench import _targets

    runs = [{"seed": s, "gradient_wall_s": t, "cma_s_to_same_rmse": None} for s, t in ((0, 83.4), (1, 25.9), (2, 23.4))]
    fit = {"mcpherson_cold_s": 60.0, "mcpherson_warm_s": 7.0, "many_s": 25.9, "many_runs": runs, "cma_time_factor": 5.0}
    targets = _targets({"fit": fit})
    assert targets["18-parameter fit first run <= 60 s"] is False
    assert targets["18-parameter fit again <= 60 s"] is True
    assert targets["18-parameter fit >= 5x less wall than CMA-ES"] is True


def test_cma_baseline_restarts_until_its_budget_is_spent():
    """CMA-ES (the gradient-free baseline of validate.fit_bench) on a cheap stand-in loss whose minimum
    it finds long before the budget ends: it restarts with twice the population (IPOP) instead of
    stopping early, records why each search stopped, reaches the minimum and keeps to the budget."""
    import types

    from validate.fit_bench import run_cma

    params = [types.SimpleNamespace(name=f"p{i}", lower=0.0, upper=2.0, initial=1.0) for i in range(3)]

    class Distance:  # RMSE-like: the distance to (0.6, 0.6, 0.6) in parameter units
        parameters = params
        plant = types.SimpleNamespace(dtype=torch.float64, device="cpu")

        def __call__(self, values):
            return ((values - 0.6) ** 2).sum(1).sqrt()

    res = run_cma(Distance(), {}, eval_budget=3000, seed=0)
    assert res["restarts"] >= 1 and len(res["stops"]) == res["restarts"]
    assert [s["popsize"] for s in res["stops"]] == [res["popsize"] * 2**k for k in range(res["restarts"])]
    assert all(s["reasons"] for s in res["stops"])
    assert res["rmse_nm"] < 1e-6 and res["parameter_sets"] <= 3000
    assert res["history"] == sorted(res["history"], reverse=True)
    with pytest.raises(ValueError, match="budget"):
        run_cma(Distance(), {})
