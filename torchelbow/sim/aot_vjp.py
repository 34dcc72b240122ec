"""Reverse-mode gradients through ahead-of-time builds: the ``"aot"`` engine with autograd.

A rollout whose configuration holds tensors that require grad (e.g. a fit's reflex gains made from
the fitted values) runs, with ``compile="aot"``, through two builds made together:

* the **forward step**: :func:`~torchelbow.sim.engine.kept_step` with those tensors (the *slots*) as
  inputs, which also writes the state it starts from into a store (one row per step);
* the **adjoint step** (vector-Jacobian product): from a stored state and the cotangents of the
  next state and of the recorded fields, the cotangents of the state before and, added up, of the
  slots — the step's own forward recomputed inside, then its backward, in one generated kernel.

The rollout is one autograd node (:class:`_ReverseRollout`): forward, every step through the
forward build; backward, the steps in reverse through the adjoint build. No autograd graph is kept
per step (a rollout of ``T`` steps is two loops of ``T`` calls into generated C++, and a store of
``T`` states), so the cost of a gradient does not grow with the number of parameters, as forward
mode's does (:mod:`torchelbow.sim.aot_jvp`: one pass per parameter).

The slots are keyed by their layout, not their values (:func:`~torchelbow.sim.aot.fingerprint`
with ``slots``): one build pair serves every value of the fitted parameters. Everything else is
baked in as for :mod:`torchelbow.sim.aot` (same key rules, cache folder, refusal records). How it
is traced: ``make_fx`` records the step (and, for the adjoint, ``torch.autograd.grad`` of it) as
plain aten operations, then ``torch.export`` and AOTInductor, as for a forward-mode build.

With a second core the adjoint step is compiled in a child process while this one compiles the
forward step (:class:`~torchelbow.sim.child.ChildProcess`; best effort: where the child cannot
start or fails, it is compiled here after the forward step). Both builds are checked before they
are stored, on the first :data:`~torchelbow.sim.aot.VERIFY_STEPS` steps of the rollout they are
built for: the forward step against the eager step (every output,
and the stored state), the adjoint step against ``torch.autograd.grad`` of the eager step at the
same states with seeded random cotangents (every cotangent it returns).

Limits: closed loops only (open-loop controls that require grad run eagerly), tensors of the
controller only (a plant buffer that requires grad runs eagerly), floating recorded fields only;
the gradient is first order (``create_graph`` is refused).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from torchelbow.sim import aot, engine
from torchelbow.sim import aot_jvp
from torchelbow.sim.child import ChildProcess
from torchelbow.sim.state import PlantState

__all__ = ["build", "find_builds", "check_slots", "vjp_rollout", "AotReverseSteps"]

#: stack bytes per trial of the forward step's and the adjoint step's buffers (measured 2.9 and 12.1 KB
#: at batch 18, float64): see :func:`torchelbow.sim.aot.stack_first`
FORWARD_STACK_BYTES_PER_TRIAL, ADJOINT_STACK_BYTES_PER_TRIAL = 3072, 12288


# ----------------------------------------------------------------------------- the traced steps
class _Layout(aot_jvp._SlotLayout):
    """Positions of the two builds' flat inputs.

    forward: the carry, the slots, the step counter, the chunk's times, one buffer per recorded
    field, one store per carry entry (rows: the state each step starts from);
    adjoint: the stores, the slots, the step counter, the chunk's times, one cotangent buffer per
    recorded field, the carry's floating entries' cotangents (in: of the next state; out: of the
    state before) and the slots' cotangents (added to)."""

    def forward_inputs(self, carry, slots, k, times, outs, store) -> list[torch.Tensor]:
        return [*carry, *slots, k, times, *outs, *store]

    def adjoint_inputs(self, store, slots, k, times, d_outs, d_carry, d_slots) -> list[torch.Tensor]:
        return [*store, *slots, k, times, *d_outs, *d_carry, *d_slots]

    def split_forward(self, flat):
        take = self.taker(flat)
        carry, slots = take(self.n_carry), take(self.n_slots)
        (k,), (times,) = take(1), take(1)
        return carry, slots, k, times, take(self.n_fields), take(self.n_carry)

    def split_adjoint(self, flat):
        take = self.taker(flat)
        store, slots = take(self.n_carry), take(self.n_slots)
        (k,), (times,) = take(1), take(1)
        return store, slots, k, times, take(self.n_fields), take(len(self.floating)), take(self.n_slots)


def _forward_step(plant, rebuild: aot_jvp._Rebuild, layout: _Layout, fields: tuple[str, ...]) -> Callable:
    """The forward build's function: step ``k`` of the chunk, its starting state into row ``k`` of
    the stores, its recorded values into row ``k`` of the buffers, the next state into the carry."""
    base = layout.base

    def step(*flat):
        carry, slots, k, times, outs, store = layout.split_forward(flat)
        at = k.reshape(1)
        t = times.index_select(0, at).reshape(())
        for buf, x in zip(store, carry):
            buf.index_copy_(0, at, x.unsqueeze(0))
        state, ctl_state, monitor = aot._uncarry(base, carry)
        state, ctl_state, monitor, rec = engine.kept_step(plant, rebuild(slots), state, ctl_state, monitor, t, None,
                                                          fields)
        for buf, x in zip(outs, rec):
            buf.index_copy_(0, at, x.unsqueeze(0))
        for old, new in zip(carry, aot._carry(base, state, ctl_state, monitor)):
            old.copy_(new)
        k.add_(1)
        return ()

    return step


def _step_vjp(plant, rebuild: aot_jvp._Rebuild, layout: _Layout, fields, carry, slots, t, d_next, d_rec):
    """Cotangents ``(of the carry's floating entries, of the slots)`` of one step from ``carry``
    (``torch.autograd.grad`` of :func:`~torchelbow.sim.engine.kept_step`), given those of its next
    state's floating entries ``d_next`` and of its recorded values ``d_rec``; zeros where a value
    has no path to the step's results. The adjoint build traces this; its check runs it eagerly."""
    base = layout.base
    with torch.enable_grad():
        x = list(carry)
        for i in layout.floating:
            x[i] = carry[i].detach().requires_grad_(True)
        s = [p.detach().requires_grad_(True) for p in slots]
        state, ctl_state, monitor = aot._uncarry(base, x)
        state, ctl_state, monitor, rec = engine.kept_step(plant, rebuild(s), state, ctl_state, monitor, t, None,
                                                          fields)
        nxt = aot._carry(base, state, ctl_state, monitor)
        outputs = [nxt[i] for i in layout.floating] + list(rec)
        cotangents = list(d_next) + list(d_rec)
        pairs = [(y, c) for y, c in zip(outputs, cotangents) if y.requires_grad]
        wrt = [x[i] for i in layout.floating] + s
        grads = torch.autograd.grad([y for y, _ in pairs], wrt, [c for _, c in pairs],
                                    allow_unused=True) if pairs else [None] * len(wrt)
    grads = [torch.zeros_like(w) if g is None else g for g, w in zip(grads, wrt)]
    n = len(layout.floating)
    return grads[:n], grads[n:]


def _adjoint_step(plant, rebuild: aot_jvp._Rebuild, layout: _Layout, fields: tuple[str, ...]) -> Callable:
    """The adjoint build's function: step ``k`` of the chunk backwards: the carry's cotangents
    become those of the state step ``k`` started from (row ``k`` of the stores), the slots'
    cotangents are added to, and ``k`` counts down."""

    def step(*flat):
        store, slots, k, times, d_outs, d_carry, d_slots = layout.split_adjoint(flat)
        at = k.reshape(1)
        t = times.index_select(0, at).reshape(())
        carry = [buf.index_select(0, at)[0] for buf in store]
        d_rec = [buf.index_select(0, at)[0] for buf in d_outs]
        d_before, d_s = _step_vjp(plant, rebuild, layout, fields, carry, slots, t, d_carry, d_rec)
        for old, new in zip(d_carry, d_before):
            old.copy_(new)
        for acc, g in zip(d_slots, d_s):
            acc.add_(g)
        k.sub_(1)
        return ()

    return step


# ----------------------------------------------------------------------------- build, verify, load
class AotReverseSteps:
    """A loaded build pair: ``forward`` and ``adjoint`` (:class:`~torchelbow.sim.aot.AotStep`),
    ``layout`` (:class:`_Layout`) and ``records``: each recorded field's (shape, dtype) per step."""

    def __init__(self, forward: aot.AotStep, adjoint: aot.AotStep, layout: _Layout):
        self.forward, self.adjoint, self.layout = forward, adjoint, layout
        self.records = forward.records
        self.path = forward.path


def _adjoint_path(key: str) -> Path:
    return aot.aot_dir() / f"{key}.adjoint.pt2"


def _start(state, ctl_state, monitor) -> tuple[aot._Layout, list[torch.Tensor]]:
    base = aot._layout(ctl_state, False)
    return base, [aot._dense(x.detach()) for x in aot._carry(base, state, ctl_state, monitor)]


def find_builds(key: str, state, ctl_state: Any, monitor, n_slots: int, device: torch.device) -> AotReverseSteps | None:
    """The stored build pair of ``key``, loaded, or ``None`` (raises
    :class:`~torchelbow.sim.aot.AotUnavailable` where an earlier build was refused, as
    :func:`~torchelbow.sim.aot.find_build` does)."""
    forward = aot.find_build(key, ctl_state, False, device)
    adjoint = _adjoint_path(key)
    if forward is None or not adjoint.is_file() or not forward.info.get("reverse_mode"):
        return None
    base, carry = _start(state, ctl_state, monitor)
    return AotReverseSteps(forward, aot.AotStep(adjoint, base, device, forward.info),
                           _Layout(base, carry, n_slots, len(forward.records)))


#: what a build pair is called where its recorded fields are refused
_WHAT = "a build with gradients"


def check_slots(ctl, slots: list[torch.Tensor]) -> None:
    """Raise :class:`~torchelbow.sim.aot.AotUnavailable` unless every slot is the controller's (the
    builds rebuild the controller around their inputs; a plant tensor would be baked in as a constant)."""
    rebuild = aot_jvp._Rebuild(ctl, slots)
    if len(rebuild.used_slots) != len(slots):
        raise aot.AotUnavailable("tensors outside the controller (e.g. the plant's buffers) require grad; "
                                 "the builds with gradients take the controller's tensors only")


def build(key: str, plant, ctl, state: PlantState, ctl_state: Any, monitor, times: torch.Tensor,
          fields: tuple[str, ...], slots: list[torch.Tensor]) -> AotReverseSteps:
    """Trace, compile, verify and store the forward and adjoint steps of this rollout under ``key``
    (its tensors that require grad, ``slots``, the builds' inputs); returns them loaded.

    Raises:
        AotUnavailable: they cannot be traced or compiled, or differ from eager by more than round-off
            (recorded beside the builds, as for :func:`torchelbow.sim.aot.build`).
    """
    try:
        return _build(key, plant, ctl, state, ctl_state, monitor, times, fields, slots)
    except aot.AotUnavailable as exc:
        aot._record_refusal(key, str(exc))
        raise


def _compile(fn: Callable, example: list[torch.Tensor], package: Path, batch: int, bytes_per_trial: int) -> None:
    """``fn`` of ``example`` traced (``make_fx``), exported and compiled by AOTInductor into ``package``
    (:func:`~torchelbow.sim.aot.compile_package`: a ``batch``-trial build)."""
    from torch.fx.experimental.proxy_tensor import make_fx

    graph = make_fx(fn)(*[x.clone() for x in example])  # make_fx writes into its (real) example: copies
    graph.graph.eliminate_dead_code()  # autograd's own checks answered while tracing: nodes without users
    graph.recompile()
    exported = torch.export.export(graph, tuple(example), strict=False)
    aot.compile_package(exported, package, batch, bytes_per_trial)


def _compile_adjoint(job: tuple) -> None:
    """A child process' work (:class:`~torchelbow.sim.child.ChildProcess`): the adjoint step's
    package, compiled while the parent compiles the forward step."""
    plant, rebuild, layout, fields, carry, slot_values, times, example, package, batch = job
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # one eager step first, as in the parent: it fills the plant's term caches (not pickled), which
        # the trace then reads as constants instead of deriving them from values
        aot_jvp._records(plant, rebuild(slot_values), layout.base, carry, times, fields, _WHAT)
        _compile(_adjoint_step(plant, rebuild, layout, fields), example, Path(package), batch,
                 ADJOINT_STACK_BYTES_PER_TRIAL)


def _build(key, plant, ctl, state, ctl_state, monitor, times, fields, slots) -> AotReverseSteps:
    base, carry = _start(state, ctl_state, monitor)
    layout = _Layout(base, carry, len(slots), len(fields))
    slot_values = [aot._dense(x.detach()) for x in slots]
    records = aot_jvp._records(plant, ctl, base, carry, times, fields, _WHAT)
    recorded = [[list(shape), str(dtype)] for shape, dtype in records]  # as the record and the loader keep them
    n = aot.CHUNK_STEPS
    dev = state.q.device
    step_times = aot._padded(times, n)
    k = torch.zeros((), dtype=torch.long, device=dev)

    def buffers(like):
        return [torch.zeros((n, *shape), dtype=dtype, device=dev) for shape, dtype in like]

    carry_meta = [(tuple(x.shape), x.dtype) for x in carry]
    forward_example = layout.forward_inputs([x.clone() for x in carry], slot_values, k, step_times, buffers(records),
                                            buffers(carry_meta))
    adjoint_example = layout.adjoint_inputs(buffers(carry_meta), slot_values, k, step_times, buffers(records),
                                            [torch.zeros_like(carry[i]) for i in layout.floating],
                                            [torch.zeros_like(x) for x in slot_values])
    package, meta = aot._paths(key)
    adjoint = _adjoint_path(key)
    package.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rebuild = aot_jvp._Rebuild(ctl, slots)
            batch = int(state.q.shape[0])
            with tempfile.TemporaryDirectory(dir=package.parent) as tmp:
                tmp_forward, tmp_adjoint = Path(tmp) / "forward.pt2", Path(tmp) / "adjoint.pt2"
                # each compilation is mostly one thread: with a second core the adjoint is compiled in a
                # child meanwhile (best effort: where it cannot, it is compiled here after the forward)
                child = None
                if (os.cpu_count() or 1) > 1:
                    job = (plant, rebuild, layout, fields, carry, slot_values, times[:1], adjoint_example,
                           str(tmp_adjoint), batch)
                    child = ChildProcess.start(_compile_adjoint, job, "the adjoint step")
                _compile(_forward_step(plant, rebuild, layout, fields), forward_example, tmp_forward, batch,
                         FORWARD_STACK_BYTES_PER_TRIAL)
                forward_s = time.perf_counter() - t0
                in_child = child is not None and child.wait() and tmp_adjoint.is_file()
                if not in_child:
                    _compile(_adjoint_step(plant, rebuild, layout, fields), adjoint_example, tmp_adjoint, batch,
                             ADJOINT_STACK_BYTES_PER_TRIAL)
                steps = AotReverseSteps(aot.AotStep(tmp_forward, base, dev, {"records": recorded}),
                                        aot.AotStep(tmp_adjoint, base, dev, {}), layout)
                info = _verify(steps, plant, ctl, rebuild, layout, carry, slot_values, times, fields)
                info.update(stack_bytes=aot.stack_bytes(tmp_forward), adjoint_stack_bytes=aot.stack_bytes(tmp_adjoint))
                os.replace(tmp_adjoint, adjoint)
                os.replace(tmp_forward, package)
    except aot.AotUnavailable:
        raise
    except Exception as exc:  # the rollout falls back, saying why
        raise aot._compile_failure(exc, "the steps with gradients") from exc
    info.update(built_s=time.perf_counter() - t0, forward_built_s=forward_s, adjoint_in_child=in_child,
                torch=torch.__version__,
                batch=int(state.q.shape[0]), dtype=str(state.q.dtype), device=str(dev), fields=list(fields),
                reverse_mode=True, slots=len(slots), records=recorded,
                built=time.strftime("%Y-%m-%dT%H:%M:%S"))
    meta.write_text(json.dumps(info, indent=1))  # last: a pair without its record is not found
    return find_builds(key, state, ctl_state, monitor, len(slots), dev)


def _verify(steps: AotReverseSteps, plant, ctl, rebuild: aot_jvp._Rebuild, layout: _Layout, carry, slot_values, times,
            fields) -> dict:
    """The first :data:`~torchelbow.sim.aot.VERIFY_STEPS` steps of both builds against eager: the
    forward step's carry, records and stored state against :func:`~torchelbow.sim.engine.kept_step`;
    the adjoint step at each of those states, with seeded random cotangents, against
    :func:`_step_vjp` run eagerly. Raises :class:`~torchelbow.sim.aot.AotUnavailable` where one
    differs by more than :data:`~torchelbow.sim.aot.VERIFY_RTOL`."""
    n = min(aot.VERIFY_STEPS, aot.CHUNK_STEPS, times.shape[0])
    rtol = aot.VERIFY_RTOL[carry[0].dtype]
    dev = carry[0].device
    N = aot.CHUNK_STEPS
    base = layout.base
    outs = [torch.empty((N, *shape), dtype=dtype, device=dev) for shape, dtype in steps.records]
    store = [torch.empty((N, *x.shape), dtype=x.dtype, device=dev) for x in carry]
    k = torch.zeros((), dtype=torch.long, device=dev)
    compiled = [x.clone() for x in carry]
    step_times = aot._padded(times, N)
    inputs = layout.forward_inputs(compiled, slot_values, k, step_times, outs, store)
    eager_ctl = rebuild(slot_values)
    eager, worst = list(carry), 0.0
    starts = []
    with torch.no_grad():
        for j in range(n):
            starts.append(eager)
            state, ctl_state, monitor = aot._uncarry(base, eager)
            state, ctl_state, monitor, rec = engine.kept_step(plant, eager_ctl, state, ctl_state, monitor, times[j],
                                                              None, fields)
            eager = aot._carry(base, state, ctl_state, monitor)
            steps.forward(inputs)
            if int(k) != j + 1:
                raise aot.AotUnavailable(f"the compiled forward step counted {int(k)} steps after {j + 1}")
            worst = max(worst, aot._compare_outputs(eager + list(rec) + starts[j],
                                                    compiled + [o[j] for o in outs] + [s[j] for s in store], j, rtol,
                                                    "forward step (with gradients)")[0])
    gen = torch.Generator(device=dev).manual_seed(0)

    def noise(x):
        return torch.randn(x.shape, generator=gen, dtype=x.dtype, device=x.device)

    d_outs = [noise(o) for o in outs]
    for j in range(n):
        d_next = [noise(carry[i]) for i in layout.floating]
        e_carry, e_slots = _step_vjp(plant, rebuild, layout, fields, starts[j], slot_values, times[j], d_next,
                                     [d[j] for d in d_outs])
        c_carry = [x.clone() for x in d_next]
        c_slots = [torch.zeros_like(x) for x in slot_values]
        k.fill_(j)
        steps.adjoint(layout.adjoint_inputs(store, slot_values, k, step_times, d_outs, c_carry, c_slots))
        if int(k) != j - 1:
            raise aot.AotUnavailable(f"the compiled adjoint step counted to {int(k)} from {j}")
        worst = max(worst, aot._compare_outputs(e_carry + e_slots, c_carry + c_slots, j, rtol, "adjoint step")[0])
    return {"verified_steps": n, "max_abs_diff": worst}


# ----------------------------------------------------------------------------- the rollout
class _ReverseRollout(torch.autograd.Function):
    """The whole rollout as one autograd node of ``(*slots, *initial floating carry)``: its outputs
    the recorded fields (T, B, ...) and the final floating carry."""

    @staticmethod
    def forward(ctx, run: "_Run", *inputs):
        ys, final = run.forward()
        ctx.run = run
        ctx.n_outs = len(ys)
        return (*ys, *final)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grads):
        run: _Run = ctx.run
        d_ys, d_final = grads[:ctx.n_outs], grads[ctx.n_outs:]
        d_slots, d_initial = run.backward(d_ys, d_final)
        ctx.run = None  # its store: freed with the graph
        return (None, *d_slots, *d_initial)


class _Run:
    """One rollout through a build pair: the forward pass fills the store; the backward reads it."""

    def __init__(self, steps: AotReverseSteps, carry: list[torch.Tensor], slots: list[torch.Tensor],
                 times: torch.Tensor, progress):
        self.steps, self.layout = steps, steps.layout
        self.carry = [x.detach().clone(memory_format=torch.contiguous_format) for x in carry]
        self.slots = [aot._dense(x.detach()) for x in slots]
        self.T = times.shape[0]
        self.padded = -(-self.T // aot.CHUNK_STEPS) * aot.CHUNK_STEPS
        self.times = aot._padded(times, self.padded)
        self.progress = progress
        self.dev = self.carry[0].device

    def forward(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        T, N, P = self.T, aot.CHUNK_STEPS, self.padded
        outs = [torch.empty((P, *shape), dtype=dtype, device=self.dev) for shape, dtype in self.steps.records]
        self.store = [torch.empty((P, *x.shape), dtype=x.dtype, device=self.dev) for x in self.carry]
        k = torch.zeros((), dtype=torch.long, device=self.dev)
        carry = self.carry
        for k0 in range(0, T, N):
            k.zero_()
            rows = slice(k0, k0 + N)
            inputs = self.layout.forward_inputs(carry, self.slots, k, self.times[rows], [o[rows] for o in outs],
                                                [s[rows] for s in self.store])
            for _ in range(min(N, T - k0)):
                self.steps.forward(inputs)
            if self.progress is not None:
                self.progress(min(T, k0 + N), T)
        self.final = carry
        return [o[:T] for o in outs], [carry[i] for i in self.layout.floating]

    def backward(self, d_ys, d_final) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        T, N, P = self.T, aot.CHUNK_STEPS, self.padded
        d_outs = []
        for (shape, dtype), g in zip(self.steps.records, d_ys):
            buf = torch.zeros((P, *shape), dtype=dtype, device=self.dev)
            if g is not None:
                buf[:T] = g
            d_outs.append(buf)
        d_carry = [torch.zeros_like(self.final[i]) if g is None else g.detach().clone(memory_format=torch.contiguous_format)
                   for i, g in zip(self.layout.floating, d_final)]
        d_slots = [torch.zeros_like(x) for x in self.slots]
        k = torch.zeros((), dtype=torch.long, device=self.dev)
        for k0 in reversed(range(0, T, N)):
            rows = slice(k0, k0 + N)
            n = min(N, T - k0)
            k.fill_(n - 1)
            inputs = self.layout.adjoint_inputs([s[rows] for s in self.store], self.slots, k, self.times[rows],
                                                [d[rows] for d in d_outs], d_carry, d_slots)
            for _ in range(n):
                self.steps.adjoint(inputs)
        self.store = None
        return d_slots, d_carry


def vjp_rollout(steps: AotReverseSteps, plant, ctl, state: PlantState, ctl_state: Any, monitor,
                times: torch.Tensor, fields: tuple[str, ...], slots: list[torch.Tensor],
                progress: Callable[[int, int], None] | None = None):
    """All steps of ``times`` through a loaded build pair, as one autograd node (:class:`_ReverseRollout`):
    ``(state, ctl_state, monitor, ys)`` as :func:`torchelbow.sim.aot.aot_rollout` returns them, the
    recorded fields and the final state differentiable in ``slots`` and in the starting state."""
    layout = steps.layout
    carry = aot._carry(layout.base, state, ctl_state, monitor)
    run = _Run(steps, carry, slots, times, progress)
    initial = [carry[i] for i in layout.floating]
    with torch.enable_grad():
        outputs = _ReverseRollout.apply(run, *slots, *initial)
    n = len(steps.records)
    ys, final_floating = list(outputs[:n]), list(outputs[n:])
    final = list(run.final)
    for i, x in zip(layout.floating, final_floating):
        final[i] = x
    state, ctl_state, monitor = aot._uncarry(layout.base, final)
    return state, ctl_state, monitor, ys
