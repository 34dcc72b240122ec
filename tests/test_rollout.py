"""The rollout's API and machinery: progress callback, input checks (steps, dtypes), scoped compile
switches, and a compiled batch of one with gradients (issue 11 item 2: it used to fall off the
compiled path with ``Expected init and carry to have same metadata ... stride (1, 6) vs (1, 1)``).
"""

from __future__ import annotations

import gc
import math
import warnings

import pytest
import torch

import torchelbow
from torchelbow.control.reflex import ReflexParams
from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch
from torchelbow.sim import compiled as sim_compiled
from torchelbow.sim.rollout import MAX_STEPS, rollout

F64 = torch.float64


def _open_loop(plant, B: int, T: int):
    state = plant.initial_state(torch.full((B,), 1.2, dtype=plant.dtype), 0.0, 0.1)
    ctrl = plant.make_ctrl(torch.full((B, plant.n_muscles), 0.2, dtype=plant.dtype),
                           torch.full((B,), 0.05, dtype=plant.dtype))
    return state, ctrl[:, None].expand(B, T, -1).contiguous()


# ----------------------------------------------------------------------------- progress
def test_progress_is_called_after_each_chunk_and_at_the_end(plant):
    state, controls = _open_loop(plant, 2, 250)
    calls: list[tuple[int, int]] = []
    ref = rollout(plant, state, controls, record=("q",))
    rec = rollout(plant, state, controls, record=("q",), progress=lambda done, n: calls.append((done, n)))
    assert calls == [(100, 250), (200, 250), (250, 250)]
    assert torch.equal(rec.q, ref.q)  # reporting progress does not change the rollout
    calls.clear()
    rec = rollout(plant, state, controls, record=("q",), checkpoint_every=60,
                  progress=lambda done, n: calls.append((done, n)))
    assert calls == [(60, 250), (120, 250), (180, 250), (240, 250), (250, 250)]
    assert torch.equal(rec.q, ref.q)


def test_an_exception_in_progress_ends_the_rollout(plant):
    state, controls = _open_loop(plant, 1, 250)
    seen = []

    def stop(done, n):
        seen.append(done)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        rollout(plant, state, controls, progress=stop)
    assert seen == [100]
    with pytest.raises(TypeError, match="progress must be a callable"):
        rollout(plant, state, controls, progress=3)


# ----------------------------------------------------------------------------- input checks
@pytest.mark.parametrize("n_steps", [0, -3, MAX_STEPS + 1])
def test_n_steps_outside_its_range_is_refused_by_name(plant, n_steps):
    state, _ = _open_loop(plant, 1, 1)
    with pytest.raises(ValueError, match=rf"n_steps must be an integer in \[1, {MAX_STEPS}\].*got {n_steps}"):
        rollout(plant, state, controller=lambda obs: plant.make_ctrl(batch_size=1), n_steps=n_steps)


def test_non_integer_n_steps_and_empty_controls_are_refused(plant):
    state, controls = _open_loop(plant, 1, 3)
    with pytest.raises(TypeError, match="n_steps must be an integer"):
        rollout(plant, state, controller=lambda obs: plant.make_ctrl(batch_size=1), n_steps=2.5)
    with pytest.raises(ValueError, match="n_steps .* is required"):
        rollout(plant, state, controller=lambda obs: plant.make_ctrl(batch_size=1))
    with pytest.raises(ValueError, match=r"at least one step.*\(1, 0, 7\)"):
        rollout(plant, state, controls[:, :0])


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int32, torch.int64, torch.complex64])
def test_only_float32_and_float64_plants(model, dtype):
    with pytest.raises(TypeError, match=r"dtype=torch\.\w+ is not supported; choose torch.float32 or torch.float64"):
        torchelbow.ElbowPlant(model, dtype=dtype)
    if dtype.is_floating_point:  # a plant converted afterwards (nn.Module.to) is refused by the rollout
        plant = torchelbow.ElbowPlant(model, dtype=torch.float32).to(dtype)
        state = torchelbow.PlantState(*(torch.zeros(s, dtype=dtype) + 1.0 for s in ((1,), (1,), (1, 6))))
        with pytest.raises(TypeError, match=r"the plant's dtype=torch\.\w+ is not supported; choose torch.float32 or"):
            rollout(plant, state, controller=lambda obs: torch.zeros(1, 7, dtype=dtype), n_steps=2)
    with pytest.raises(TypeError, match="dtype=torch\\.\\w+ is not supported; choose torch.float32 or torch.float64"):
        run_stretch([Trial(ReflexParams(model="none"), 90.0)], dtype=dtype)


# ----------------------------------------------------------------------------- scoped switches
def _switches():
    from torch.fx.experimental import _config as fx_config

    return (torch.get_num_threads(), gc.isenabled(), torch._dynamo.config.capture_scalar_outputs,
            torch._dynamo.config.recompile_limit, torch._dynamo.config.specialize_float, fx_config.use_duck_shape)


def test_compiled_run_context_sets_and_restores_every_switch():
    before = _switches()
    threads = 1 if before[0] > 1 else 2
    with sim_compiled.compiled_run_context(threads):
        inside = _switches()
    assert inside == (threads, False, True, max(before[3], sim_compiled.MIN_RECOMPILE_LIMIT), True, False)
    assert _switches() == before


def test_compiled_run_context_restores_after_an_exception():
    before = _switches()
    with pytest.raises(RuntimeError, match="boom"):
        with sim_compiled.compiled_run_context(1 if before[0] > 1 else 2):
            raise RuntimeError("boom")
    assert _switches() == before
    with pytest.raises(ValueError, match="threads must be >= 1"):
        with sim_compiled.compiled_run_context(0):
            pass
    assert _switches() == before


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    assert sim_compiled.cache_dir() == str(tmp_path)


# ----------------------------------------------------------------------------- compiled batch of one
def test_compiled_batch_of_one_with_gradients_stays_compiled_and_matches_eager():
    """run_stretch([one trial], compile="scan") + backward: no fallback warning, the eager
    gradient, no process-wide switch left changed, Inductor's global decomposition table untouched."""
    from torch._inductor import decomposition as inductor_decomposition

    protocol = StretchProtocol(hold_before_s=0.02, hold_after_s=0.02)
    table_before = dict(inductor_decomposition.decompositions)
    switches_before = _switches()

    def grad(compile: bool | str):
        gains = [torch.tensor([2.0, 2.0, 2.0], dtype=F64, requires_grad=True) for _ in range(2)]
        params = ReflexParams(gain_length=gains[0], gain_velocity=gains[1], threshold_length=0.1,
                              threshold_velocity=0.1, model="hybrid")
        res = run_stretch([Trial(params, 90.0)], protocol, compile=compile, record=("q", "motor_torque"))
        loss = (res.record.motor_torque ** 2).mean()
        return loss.detach(), torch.cat(torch.autograd.grad(loss, gains))

    loss_eager, grad_eager = grad(False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loss_c, grad_c = grad("scan")
    fallback = [str(w.message) for w in caught if "could not be compiled" in str(w.message)]
    assert not fallback, fallback
    assert float(grad_eager.abs().min()) > 0
    torch.testing.assert_close(loss_c, loss_eager, rtol=1e-12, atol=0)
    torch.testing.assert_close(grad_c, grad_eager, rtol=1e-9, atol=0)
    assert _switches() == switches_before
    assert dict(inductor_decomposition.decompositions) == table_before
    assert math.isfinite(float(loss_c))


def test_one_compiled_build_serves_other_batch_sizes_and_lengths():
    """Issue 13: the compiled scan is built once per dtype / grad mode / structure: later batch
    sizes (≥ 2, sizes equal to a static dimension such as the 3 reflex muscles included) and other
    lengths reuse it without compiling again, and each agrees with eager. Counted by dynamo's
    own graph counter. (Python-float settings the step reads, e.g. ``hold_before_s``, stay
    constants of the build: changing one builds again.)"""
    from torch._dynamo.utils import counters

    params = ReflexParams(gain_length=2.0, gain_velocity=2.0, threshold_length=0.1, threshold_velocity=0.1,
                          model="hybrid")
    runs = [(2, StretchProtocol(start_deg=80.0, end_deg=90.0, hold_before_s=0.02, hold_after_s=0.02)),
            (3, StretchProtocol(start_deg=80.0, end_deg=95.0, hold_before_s=0.02, hold_after_s=0.04)),
            (7, StretchProtocol(start_deg=80.0, end_deg=88.0, hold_before_s=0.02, hold_after_s=0.0))]
    compiled_frames = []
    with torch.no_grad():
        for batch, protocol in runs:
            trials = [Trial(params, 60.0 + 5.0 * i) for i in range(batch)]
            with warnings.catch_warnings():
                warnings.filterwarnings("error", message=".*could not be compiled.*")
                res = run_stretch(trials, protocol, compile="scan", record=("q", "motor_torque"))
            compiled_frames.append(counters["stats"]["unique_graphs"])
            ref = run_stretch(trials, protocol, record=("q", "motor_torque"))
            assert res.record.q.shape == ref.record.q.shape
            torch.testing.assert_close(res.record.motor_torque, ref.record.motor_torque, rtol=0, atol=1e-11)
    assert compiled_frames[1] == compiled_frames[0] and compiled_frames[2] == compiled_frames[0], compiled_frames


# ----------------------------------------------------------------------------- the "step" engine
def test_compile_takes_false_true_or_an_engine_name(plant):
    state, controls = _open_loop(plant, 2, 3)
    for bad in ("fast", "Step", 1, 0.0):
        with pytest.raises(ValueError, match=r"compile must be False, True \(= 'step'\) or one of \('step', 'scan', 'aot'\)"):
            rollout(plant, state, controls, compile=bad)
    from torchelbow.backends.simulator import TorchSimulator

    with pytest.raises(ValueError, match="compile must be"):
        TorchSimulator(plant, compile="fused")
    assert sim_compiled.compile_mode(True) == "step" and sim_compiled.compile_mode(False) is None


def test_step_engine_matches_eager_with_one_graph_per_grad_mode():
    """compile=True (the "step" engine): loss and gradient equal eager's to round-off, and the run
    builds exactly one forward graph — none at step 1 (the robot controller's initial state holds
    one zero tensor in six fields; a compiled step guards on its inputs' aliasing, so before
    ``engine.unaliased`` step 1 built a second graph), and a second run of the same structure
    builds none."""
    from torch._dynamo.utils import counters

    protocol = StretchProtocol(start_deg=80.0, end_deg=90.0, hold_before_s=0.02, hold_after_s=0.02)

    def grad(compile):
        gains = [torch.tensor([2.0, 2.0, 2.0], dtype=F64, requires_grad=True) for _ in range(2)]
        params = ReflexParams(gain_length=gains[0], gain_velocity=gains[1], threshold_length=0.1,
                              threshold_velocity=0.1, model="hybrid")
        res = run_stretch([Trial(params, 90.0), Trial(params, 60.0)], protocol, compile=compile,
                          record=("q", "motor_torque"))
        loss = (res.record.motor_torque ** 2).mean()
        return loss.detach(), torch.cat(torch.autograd.grad(loss, gains))

    loss_eager, grad_eager = grad(False)
    before = counters["stats"]["unique_graphs"]
    loss_c, grad_c = grad(True)
    built = counters["stats"]["unique_graphs"] - before
    loss_again, _ = grad("step")
    assert built == 1, f"{built} graphs built for one rollout"
    assert counters["stats"]["unique_graphs"] - before == 1, "a second rollout of the same structure built again"
    assert float(grad_eager.abs().min()) > 0
    torch.testing.assert_close(loss_c, loss_eager, rtol=1e-12, atol=0)
    torch.testing.assert_close(grad_c, grad_eager, rtol=1e-9, atol=0)
    assert torch.equal(loss_again, loss_c)


def test_needing_grad_promotes_exactly_the_floating_tensors_that_do_not_require_grad():
    """engine._needing_grad walks tuples, named tuples, lists and dicts itself and other pytree
    nodes by tree_map: the same tree back, each floating tensor that did not require grad now a
    detached copy that does (same values), every other leaf the same object."""
    from dataclasses import dataclass

    from torch.utils._pytree import register_dataclass, tree_flatten

    from torchelbow.control.robot import PositionControllerState
    from torchelbow.sim.engine import _needing_grad
    from torchelbow.sim.state import PlantState

    @dataclass
    class Custom:  # a pytree node the fast path does not know
        hidden: torch.Tensor

    register_dataclass(Custom, field_names=["hidden"], drop_field_names=[])
    B = 3
    grad_x = torch.ones(B, dtype=F64, requires_grad=True) * 2.0  # requires grad, non-leaf
    plain = torch.arange(B, dtype=F64)
    state = PlantState(grad_x, plain, torch.zeros(6, B, dtype=torch.float32))
    ctl = (PositionControllerState(*(torch.full((B,), float(i), dtype=F64) for i in range(6)), torch.tensor(True)),
           [torch.tensor(3), {"buf": torch.zeros(4, B, dtype=F64)}, None, 1.5], Custom(torch.ones(2, B, dtype=F64)))
    tree = (state, ctl, (plain, torch.zeros(B, dtype=torch.long)))
    out = _needing_grad(tree)
    flat_in, spec_in = tree_flatten(tree)
    flat_out, spec_out = tree_flatten(out)
    assert spec_out == spec_in
    assert isinstance(out[0], PlantState) and isinstance(out[1][0], PositionControllerState)
    assert isinstance(out[1][2], Custom)
    promoted = 0
    for a, b in zip(flat_in, flat_out):
        if isinstance(a, torch.Tensor) and a.is_floating_point() and not a.requires_grad:
            assert b is not a and b.requires_grad and b.is_leaf and torch.equal(b.detach(), a)
            promoted += 1
        else:
            assert b is a
    assert promoted == 11  # qdot, act, the 6 PID fields, the dict's buffer, Custom.hidden, the monitor's first
    assert not plain.requires_grad  # the input is untouched


_STEP_CHILD = """
import json, torch
from torch._dynamo.utils import counters
from torchelbow.control.reflex import ReflexParams
from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch
p = ReflexParams(gain_length=2.0, gain_velocity=2.0, threshold_length=0.1, threshold_velocity=0.1, model="hybrid")
with torch.no_grad():
    res = run_stretch([Trial(p, 90.0), Trial(p, 60.0)], StretchProtocol(start_deg=80.0, end_deg=85.0, hold_before_s=0.01,
                      hold_after_s=0.0), compile="step", record=("motor_torque",))
print("RESULT " + json.dumps({"hit": counters["inductor"]["fxgraph_cache_hit"],
                             "miss": counters["inductor"]["fxgraph_cache_miss"],
                             "torque": res.record.motor_torque.tolist()}))
"""


def test_step_engine_is_loaded_from_the_disk_cache_by_a_new_process(fresh_processes):
    """The point of the "step" engine: a second process with the same cache folder compiles
    nothing (Inductor's FX-graph cache: a hit, no miss) and gets the same torques bit for bit."""
    runs = fresh_processes(_STEP_CHILD)
    assert runs[0]["miss"] >= 1 and runs[0]["hit"] == 0, runs[0]
    assert runs[1]["miss"] == 0 and runs[1]["hit"] >= 1, runs[1]
    assert runs[1]["torque"] == runs[0]["torque"]
