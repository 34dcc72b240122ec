"""The ``"aot"`` engine (torchelbow.sim.aot): keys, verification, fallback, and one real build that a
second process loads without compiling anything."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import pytest
import torch

from torchelbow.control.reflex import ReflexParams
from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch
from torchelbow.sim import aot, compiled as sim_compiled, engine
from torchelbow.sim.plant import ElbowPlant
from torchelbow.sim.rollout import rollout

F64 = torch.float64
SHORT = StretchProtocol(start_deg=80.0, end_deg=85.0, hold_before_s=0.01, hold_after_s=0.0)


def _params(gain: float = 2.0) -> ReflexParams:
    return ReflexParams(gain_length=gain, gain_velocity=2.0, threshold_length=0.1, threshold_velocity=0.1,
                        model="hybrid")


def _captured(trials, protocol=SHORT):
    """The first chunk's inputs of ``run_stretch(trials, protocol)``: what rollout hands its engine."""
    seen = {}

    def capture(plant, ctl, state, ctl_state, monitor, times, controls, fields, step=None):
        seen.update(plant=plant, ctl=ctl, state=state, ctl_state=ctl_state, monitor=monitor, times=times,
                    controls=controls, fields=fields)
        raise _Captured

    original = engine.stepwise_chunk
    engine.stepwise_chunk = capture
    try:
        with torch.no_grad(), pytest.raises(_Captured):
            run_stretch(trials, protocol, record=("q", "motor_torque"))
    finally:
        engine.stepwise_chunk = original
    return seen


class _Captured(Exception):
    pass


def _key(c) -> str:
    return aot.fingerprint(c["plant"], c["ctl"], c["state"], c["ctl_state"], c["monitor"], c["fields"], c["controls"])


# ----------------------------------------------------------------------------- keys
def test_the_key_follows_every_value_and_the_batch():
    base = _key(_captured([Trial(_params(), 90.0), Trial(_params(), 60.0)]))
    assert base == _key(_captured([Trial(_params(), 90.0), Trial(_params(), 60.0)]))  # rebuilt alike
    assert base != _key(_captured([Trial(_params(2.5), 90.0), Trial(_params(), 60.0)]))  # one gain
    assert base != _key(_captured([Trial(_params(), 90.0), Trial(_params(), 50.0)]))  # one velocity
    assert base != _key(_captured([Trial(_params(), 90.0)] * 3))  # the batch
    longer = StretchProtocol(start_deg=80.0, end_deg=85.0, hold_before_s=0.02, hold_after_s=0.0)
    assert base != _key(_captured([Trial(_params(), 90.0), Trial(_params(), 60.0)], longer))  # a Python float



def test_a_rollout_with_tangents_is_keyed_apart_from_a_plain_one():
    """A forward-mode rollout (dual tensors in its configuration, or only in its starting state) is a
    build of other inputs: its key differs from the plain rollout's."""
    from torch.autograd import forward_ad

    c = _captured([Trial(_params(), 90.0), Trial(_params(), 60.0)])
    plain = _key(c)
    with forward_ad.dual_level():
        state = c["state"]._replace(q=forward_ad.make_dual(c["state"].q, torch.ones_like(c["state"].q)))
        slots = []
        dual_state = aot.fingerprint(c["plant"], c["ctl"], state, c["ctl_state"], c["monitor"], c["fields"],
                                     c["controls"], slots)
        assert slots == [] and aot.is_forward_mode(slots, state, c["ctl_state"], c["monitor"])
    assert dual_state != plain
    assert not aot.is_forward_mode([], c["state"], c["ctl_state"], c["monitor"])


def test_small_batches_build_serial_code_whose_key_ignores_the_thread_count(monkeypatch):
    """Below MIN_BATCH_PER_THREAD trials per thread a build is serial (no OpenMP barriers), so one
    build serves every thread count; a parallel build's key names its threads."""
    n = aot.MIN_BATCH_PER_THREAD
    assert aot.build_threads(1) == aot.build_threads(n - 1) == 1
    assert aot.build_threads(10**9) == torch.get_num_threads()
    small = _captured([Trial(_params(), 90.0), Trial(_params(), 60.0)])
    keys = {}
    for threads in (1, 2):
        monkeypatch.setattr(torch, "get_num_threads", lambda t=threads: t)
        keys[threads] = _key(small)
        assert aot._inductor_options(2 * n)["cpp.threads"] == threads
    assert keys[1] == keys[2]
    monkeypatch.setattr(aot, "MIN_BATCH_PER_THREAD", 1)  # the same batch now builds on the threads it has
    assert _key(small) != keys[1]

def test_stack_buffers_are_kept_within_their_budget(tmp_path, monkeypatch):
    """``compile_package``: a small batch's intermediate buffers are arrays on the stack, counted from
    the package's generated code, also after a build with per-call buffers in the same process (Inductor
    picks its CPU wrapper class at its first compilation); one that would declare more than STACK_MAX_BYTES is compiled
    again with per-call buffers; both give the same numbers. Above STACK_MAX_BATCH trials the
    buffers are allocated per call from the start, and so are they where the batch's expected bytes
    exceed the budget."""
    import torch._inductor

    class Step(torch.nn.Module):
        def forward(self, x, w):
            s = torch.sin(x).sum(dim=0)  # a reduction whose result a second loop reads: a buffer
            return torch.cos(x * s) * s.max() + w.sum()

    x = torch.randn(8, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    w = torch.ones(5, 5, dtype=torch.float64)
    exported = torch.export.export(Step(), (x, w), strict=False)
    large, on_stack, on_heap = tmp_path / "large.pt2", tmp_path / "stack.pt2", tmp_path / "heap.pt2"
    # first a build with per-call buffers (as a process' first compilation can be: Inductor then picks
    # its CPU wrapper for good), then one on the stack
    aot.compile_package(exported, large, aot.STACK_MAX_BATCH + 1, 64)
    assert aot.stack_bytes(large) == 0
    aot.compile_package(exported, on_stack, 8, 64)
    size = aot.stack_bytes(on_stack)
    assert size is not None and size >= 5 * 8, size  # at least the (5,) float64 sums
    monkeypatch.setattr(aot, "STACK_MAX_BYTES", size - 1)
    aot.compile_package(exported, on_heap, 8, 64)
    assert aot.stack_bytes(on_heap) == 0
    expected = Step()(x, w)
    for package in (large, on_stack, on_heap):
        torch.testing.assert_close(torch._inductor.aoti_load_package(str(package))(x, w), expected,
                                   rtol=1e-12, atol=1e-12)
    n = aot.STACK_MAX_BATCH
    assert aot.stack_first(n, aot.STACK_MAX_BYTES // n) and not aot.stack_first(n + 1, 1)
    assert not aot.stack_first(n, aot.STACK_MAX_BYTES // n + 1)  # expected over the budget: heap at once


def test_the_key_covers_the_sources_the_step_runs_not_the_cli(monkeypatch, tmp_path):
    """An edit to the step's parts (sim, model, control, and the parts whose code the configuration
    holds) is a new key; an edit to the CLI, the figures or the outputs is not."""
    c = _captured([Trial(_params(), 90.0), Trial(_params(), 60.0)])
    seen = []
    digest = aot._source_digest.__wrapped__
    monkeypatch.setattr(aot, "_source_digest", lambda parts: seen.append(parts) or digest(parts))
    _key(c)
    assert {"sim", "model", "control", "conventions"} <= seen[0] and "app" not in seen[0], seen
    # the digest reads the files: a copy of the package with one step file changed digests differently
    import shutil
    import torchelbow

    root = tmp_path / "torchelbow"
    shutil.copytree(os.path.dirname(torchelbow.__file__), root)
    monkeypatch.setattr(aot, "__file__", str(root / "sim" / "aot.py"))
    before = digest(seen[0])
    (root / "app" / "figures.py").write_text("# edited\n", encoding="utf-8")
    assert digest(seen[0]) == before
    (root / "sim" / "muscle.py").write_text("# edited\n", encoding="utf-8")
    assert digest(seen[0]) != before


_KEY_CHILD = """
import sys
sys.path.insert(0, {tests!r})
from test_aot import _captured, _key, _params
from torchelbow.experiment.protocol import Trial
print("KEY " + _key(_captured([Trial(_params(), 90.0), Trial(_params(), 60.0)])))
"""


def test_the_key_is_the_same_in_processes_with_other_string_hashing():
    """Sets (e.g. a module's buffer names) iterate in an order that follows PYTHONHASHSEED."""
    keys = []
    for seed in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=seed, PYTHONWARNINGS="ignore")
        proc = subprocess.run([sys.executable, "-c", _KEY_CHILD.format(tests=os.path.dirname(__file__))],
                              capture_output=True, text=True, env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
        keys.append(next(x for x in proc.stdout.splitlines() if x.startswith("KEY "))[4:])
    assert keys[0] == keys[1]


def _users_drive(obs):  # a function from outside torchelbow: its code is not in any key
    return torch.zeros_like(obs.muscle_length)


def test_code_from_outside_the_package_is_not_built_and_runs_eagerly():
    trials = [Trial(_params(), 90.0), Trial(_params(), 60.0)]
    with torch.no_grad():
        ref = run_stretch(trials, SHORT, drive=_users_drive, record=("q", "motor_torque"))
        with pytest.warns(UserWarning, match=r"compile='aot': .*_users_drive.*running eagerly"):
            res = run_stretch(trials, SHORT, drive=_users_drive, compile="aot", record=("q", "motor_torque"))
    assert torch.equal(res.record.motor_torque, ref.record.motor_torque)


def test_gradients_aot_does_not_build_run_eagerly_saying_why(model):
    """Differentiable rollouts are built for closed loops whose controller holds what requires grad
    (``torchelbow.sim.aot_vjp``); open-loop controls that require grad, or a plant buffer that does,
    run eagerly after a warning naming the reason (``aot_fallback=False``: raised), with eager's
    gradients, and nothing is built."""
    from torchelbow.sim.rollout import AotFallbackWarning, AotUnavailable

    plant = ElbowPlant(model, dtype=F64)
    state = plant.initial_state(0.5, batch_size=2)
    controls = torch.full((2, 3, plant.n_actuators), 0.2, dtype=F64, requires_grad=True)
    (ref,) = torch.autograd.grad(rollout(plant, state, controls).q.sum(), controls)
    with pytest.warns(AotFallbackWarning, match=r"differentiable rollouts are built for closed loops only.*eagerly"):
        res = rollout(plant, state, controls, compile="aot")
    (grad,) = torch.autograd.grad(res.q.sum(), controls)
    assert torch.equal(grad, ref) and float(grad.abs().max()) > 0
    with pytest.raises(AotUnavailable, match=r"closed loops only"):
        rollout(plant, state, controls, compile="aot", aot_fallback=False)
    with pytest.raises(ValueError, match=r"checkpoint_every applies to autograd graphs.*compile='aot' keeps none"):
        rollout(plant, state, controls, compile="aot", checkpoint_every=2)
    grad_plant = ElbowPlant(model, gravity=SHORT.gravity, dtype=F64)
    grad_plant.fpmax.requires_grad_(True)
    trials = [Trial(_params(), 90.0)]
    with pytest.warns(AotFallbackWarning, match=r"tensors outside the controller .* require grad.*eagerly"):
        res = run_stretch(trials, SHORT, plant=grad_plant, compile="aot", record=("q", "motor_torque"))
    (grad,) = torch.autograd.grad(res.record.motor_torque.sum(), grad_plant.fpmax)
    ref = run_stretch(trials, SHORT, plant=grad_plant, record=("q", "motor_torque"))
    assert torch.equal(grad, torch.autograd.grad(ref.record.motor_torque.sum(), grad_plant.fpmax)[0])


def test_compile_names_the_aot_engine(model):
    plant = ElbowPlant(model, dtype=F64)
    state = plant.initial_state(0.5, batch_size=2)
    with pytest.raises(ValueError, match=r"one of \('step', 'scan', 'aot'\)"):
        rollout(plant, state, torch.zeros(2, 3, plant.n_actuators, dtype=F64), compile="ahead")


def test_cache_dir_is_inductors_without_importing_it(monkeypatch):
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    assert sim_compiled.cache_dir() == default_cache_dir()
    assert aot.aot_dir() == __import__("pathlib").Path(default_cache_dir()) / "torchelbow-aot"


# ----------------------------------------------------------------------------- verification
class _Perturbed:
    """A stand-in for a loaded build: the eager step, with one recorded output moved by ``delta``."""

    def __init__(self, c, delta: float):
        self.c, self.delta, self.layout = c, delta, aot._layout(c["ctl_state"], False)

    def __call__(self, inputs):
        c = self.c
        carry, k, times, controls, outs = aot._split(self.layout, inputs)
        j = int(k)
        state, ctl_state, monitor = aot._uncarry(self.layout, carry)
        state, ctl_state, monitor, rec = engine.kept_step(c["plant"], c["ctl"], state, ctl_state, monitor, times[j],
                                                          None, c["fields"])
        for out, x in zip(outs, rec):  # in place, as a build: the rows, then the state, then the counter
            out[j] = x
        outs[-1][j] += self.delta
        for old, new in zip(carry, aot._carry(self.layout, state, ctl_state, monitor)):
            old.copy_(new)
        k += 1


@pytest.mark.parametrize("delta, ok", [(0.0, True), (1e-13, True), (1e-3, False)])
def test_a_build_further_from_eager_than_round_off_is_refused(delta, ok):
    c = _captured([Trial(_params(), 90.0), Trial(_params(), 60.0)])
    fake = _Perturbed(c, delta)
    carry = aot._carry(fake.layout, c["state"], c["ctl_state"], c["monitor"])
    args = (fake, c["plant"], c["ctl"], fake.layout, carry, c["times"], None, c["fields"])
    if ok:
        info = aot._verify(*args)
        assert info["bitwise"] == (delta == 0.0) and info["verified_steps"] == min(aot.VERIFY_STEPS, len(c["times"]))
        assert info["max_abs_diff"] == pytest.approx(delta, rel=0.01, abs=0)
    else:
        with pytest.raises(aot.AotUnavailable, match="differs from the eager step by 0.001 at step 0"):
            aot._verify(*args)


def test_a_failed_build_is_recorded_and_not_tried_again(tmp_path, monkeypatch):
    """A configuration whose build fails runs eagerly; later rollouts of it read why instead of
    spending the build's time again, until the record is deleted."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))
    tries = []

    def failing(*args):
        tries.append(1)
        raise aot.AotUnavailable("the step could not be compiled ahead of time (RuntimeError: no compiler)")

    monkeypatch.setattr(aot, "_build", failing)
    trials = [Trial(_params(), 90.0), Trial(_params(), 60.0)]
    with torch.no_grad():
        ref = run_stretch(trials, SHORT, record=("q", "motor_torque"))
        with pytest.warns(UserWarning, match=r"compile='aot': .*no compiler\); running eagerly"):
            first = run_stretch(trials, SHORT, compile="aot", record=("q", "motor_torque"))
        with pytest.warns(UserWarning, match=r"no compiler\) \(recorded .* delete that file to try the build again\)"):
            again = run_stretch(trials, SHORT, compile="aot", record=("q", "motor_torque"))
        assert len(tries) == 1
        records = list((tmp_path / "cache" / "torchelbow-aot").glob("*.refused.json"))
        assert len(records) == 1 and "no compiler" in json.loads(records[0].read_text())["reason"]
        records[0].unlink()
        with pytest.warns(UserWarning, match="no compiler"):
            run_stretch(trials, SHORT, compile="aot", record=("q", "motor_torque"))
    assert len(tries) == 2
    assert torch.equal(first.record.motor_torque, ref.record.motor_torque)
    assert torch.equal(again.record.motor_torque, ref.record.motor_torque)


def test_without_a_stored_build_aot_build_false_builds_nothing(tmp_path, monkeypatch):
    """``aot_build=False`` only loads: without a stored build the rollout raises
    :class:`AotBuildMissing` (``aot_fallback=False``) or runs eagerly after saying so (the default),
    and never builds; ``aot_fallback=False`` raises where a build was refused before."""
    from torchelbow.backends.simulator import TorchSimulator
    from torchelbow.sim.rollout import AotBuildMissing, AotFallbackWarning, AotUnavailable

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))

    def no_build(*args):
        raise AssertionError("built")

    monkeypatch.setattr(aot, "_build", no_build)
    trials = [Trial(_params(), 90.0), Trial(_params(), 60.0)]

    plant = ElbowPlant(gravity=SHORT.gravity, dtype=F64)

    def run(**options):
        sim = TorchSimulator(plant, compile="aot", **options)
        return run_stretch(trials, SHORT, simulator=sim, plant=plant, record=("q", "motor_torque"))

    with torch.no_grad():
        ref = run_stretch(trials, SHORT, record=("q", "motor_torque"))
        with pytest.raises(AotBuildMissing, match=r"no stored build of this configuration in .*torchelbow-aot"):
            run(aot_build=False, aot_fallback=False)
        with pytest.warns(AotFallbackWarning, match=r"no stored build .*\(aot_build=False\); running eagerly"):
            eager = run(aot_build=False)
        assert torch.equal(eager.record.motor_torque, ref.record.motor_torque)
        monkeypatch.setattr(aot, "_build", lambda *a: (_ for _ in ()).throw(aot.AotUnavailable("test: refused")))
        with pytest.warns(AotFallbackWarning, match="test: refused"):
            run()  # the refusal is recorded
        with pytest.raises(AotUnavailable, match=r"test: refused \(recorded") as caught:
            run(aot_fallback=False)
        assert not isinstance(caught.value, AotBuildMissing)


# ----------------------------------------------------------------------------- one real build
_BUILD_CHILD = """
import json, sys, torch
from torchelbow.control.reflex import ReflexParams
from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch
p = ReflexParams(gain_length=2.0, gain_velocity=2.0, threshold_length=0.1, threshold_velocity=0.1, model="hybrid")
trials = [Trial(p, 90.0), Trial(p, 60.0), Trial(p, 30.0)]
protocol = StretchProtocol(start_deg=80.0, end_deg=85.0, hold_before_s=0.01, hold_after_s=0.05)
with torch.no_grad():
    res = run_stretch(trials, protocol, compile="aot", record=("q", "motor_torque", "muscle_force"))
inductor = "torch._inductor" in sys.modules
with torch.no_grad():
    ref = run_stretch(trials, protocol, record=("q", "motor_torque", "muscle_force"))
print("RESULT " + json.dumps({"inductor_imported": inductor, "torque": res.record.motor_torque.tolist(),
                             "force": res.record.muscle_force.tolist(), "eager_torque": ref.record.motor_torque.tolist(),
                             "eager_force": ref.record.muscle_force.tolist()}))
"""


def test_a_build_is_made_once_loaded_by_a_new_process_without_compiling_and_matches_eager(tmp_path,
                                                                                          fresh_processes):
    """The point of the "aot" engine: the first process builds (and verifies) the step, a second
    process with the same cache folder loads it without importing Inductor and gets the same
    results bit for bit; both equal eager to round-off."""
    runs = fresh_processes(_BUILD_CHILD)
    builds = sorted((tmp_path / "cache" / "torchelbow-aot").iterdir())
    assert [p.suffix for p in builds] == [".json", ".pt2"], builds
    info = json.loads(builds[0].read_text())
    n_steps = len(runs[0]["torque"][0])
    assert info["verified_steps"] == min(aot.VERIFY_STEPS, n_steps) and info["batch"] == 3
    assert 0 <= info["max_abs_diff"] < 1e-9
    assert 0 < info["stack_bytes"] <= aot.STACK_MAX_BYTES  # its buffers on the stack (a batch of 3)
    assert runs[0]["inductor_imported"] and not runs[1]["inductor_imported"]
    assert runs[1]["torque"] == runs[0]["torque"] and runs[1]["force"] == runs[0]["force"]
    torch.testing.assert_close(torch.tensor(runs[1]["torque"]), torch.tensor(runs[1]["eager_torque"]),
                               rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(torch.tensor(runs[1]["force"]), torch.tensor(runs[1]["eager_force"]),
                               rtol=1e-10, atol=1e-9)
    assert runs[1]["torque"] != [[0.0] * len(runs[1]["torque"][0])] * 3  # the robot pushed


def test_an_open_loop_build_matches_eager(tmp_path, monkeypatch, model):
    """Open loop: the controls are the step's input (one build per batch size and length of T's
    column, not per control values), the results equal eager to round-off."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))
    plant = ElbowPlant(model, dtype=F64)
    state = plant.initial_state(torch.linspace(0.4, 1.6, 4, dtype=F64))
    gen = torch.Generator().manual_seed(0)
    controls = torch.rand(4, 150, plant.n_actuators, dtype=F64, generator=gen)
    given = [x.clone() for x in (state.q, state.qdot, state.act)]
    with torch.no_grad():
        ref = rollout(plant, state, controls)
        res = rollout(plant, state, controls, compile="aot")
    # the build writes each step's state into its carry: copies, never the rollout's inputs
    assert all(torch.equal(a, b) for a, b in zip(given, (state.q, state.qdot, state.act)))
    with torch.no_grad():
        again = rollout(plant, state, controls.flip(1), compile="aot")  # other controls: the same build
        ref_again = rollout(plant, state, controls.flip(1))
    assert len(list((tmp_path / "cache" / "torchelbow-aot").glob("*.pt2"))) == 1
    for name in ("q", "qdot", "act", "muscle_force", "actuator_force"):
        torch.testing.assert_close(getattr(res, name), getattr(ref, name), rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(getattr(again, name), getattr(ref_again, name), rtol=1e-10, atol=1e-10)
    assert not torch.equal(res.q, again.q)
