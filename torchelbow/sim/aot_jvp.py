"""Forward-mode sensitivities through an ahead-of-time build: the ``"aot"`` engine with tangents.

A rollout whose configuration holds forward-mode dual tensors (``torch.autograd.forward_ad``: e.g.
reflex gains made from ``make_dual(values, tangent)``) runs, with ``compile="aot"``, through a build
of the step's Jacobian-vector product (forward-mode AD of
:func:`~torchelbow.sim.engine.kept_step`): each step advances the state and its tangent together,
and the recorded fields come back as dual tensors of the caller's level, so that whatever is
computed from them (a fit's loss) carries its directional derivative. For a few parameters this is
the cheap gradient of a long rollout: one forward pass per direction (batched as replicas of the
trials, see :class:`~torchelbow.experiment.fitting.StretchLoss`), no backward, no stored graph.

The dual tensors of the configuration are the build's *inputs* (keyed by their layout, not their
values: :func:`~torchelbow.sim.aot.fingerprint` with ``slots``): one build serves every value of the
fitted parameters. Everything else is baked in as for :mod:`torchelbow.sim.aot` (same key rules,
cache folder, verification and refusal records). How the step is traced: ``make_fx`` records the
step on dual tensors of the caller's forward-AD level, tangent formulas included, as plain aten
operations (``torch.func.jvp`` cannot nest in that level, and ``torch.export`` alone would leave
functorch's wrappers in the graph), then ``torch.export`` and AOTInductor as for a plain build. The
controller is rebuilt inside the traced function around the inputs (pickled once with every tensor
as a reference: slots become the traced inputs, other tensors the build's constants).

Checked against eager forward mode (the same ``kept_step`` on the dual tensors) on the first
:data:`~torchelbow.sim.aot.VERIFY_STEPS` steps, primal and tangent of every output, before the build
is stored: once with the rollout's own tangents and once with random tangents of the state and the
slots, since a rollout's tangents are zero for its first steps. (The random run is what caught an
Inductor miscompilation of ``index_copy`` into forward AD's zero tangent, torch 2.13: the step's
``ctrl`` is assembled by a gather instead, :func:`~torchelbow.sim.plant.gather_ctrl`.)
"""

from __future__ import annotations

import io
import json
import os
import pickle
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.autograd import forward_ad

from torchelbow.sim import aot, engine
from torchelbow.sim.state import PlantState

__all__ = ["build", "jvp_rollout"]

#: stack bytes per trial of a forward-mode build's buffers (measured 5.7 KB at batch 8, float64; the
#: tangents' replicas are trials): see :func:`torchelbow.sim.aot.stack_first`
STACK_BYTES_PER_TRIAL = 6144


def _with_tangents(layout: "_Layout", carry: list[torch.Tensor], d_carry: list[torch.Tensor]) -> list[torch.Tensor]:
    """``carry`` with its floating entries made dual tensors of tangents ``d_carry`` (current level)."""
    full = list(carry)
    for i, dx in zip(layout.floating, d_carry):
        full[i] = forward_ad.make_dual(carry[i], dx)
    return full


def _primal(x: torch.Tensor) -> torch.Tensor:
    return forward_ad.unpack_dual(x).primal


def _tangent(x: torch.Tensor) -> torch.Tensor:
    """``x``'s tangent, zeros where it has none (a value that does not depend on the parameters)."""
    t = forward_ad.unpack_dual(x).tangent
    return torch.zeros_like(_primal(x)) if t is None else t


# ----------------------------------------------------------------------------- the controller, rebuilt
class _RefPickler(pickle.Pickler):
    """Pickles with every tensor as a reference: a slot (by position) or a constant (kept in a list)."""

    def __init__(self, file, slots: list[torch.Tensor]):
        super().__init__(file, protocol=5)
        self.slot_ids = {id(x): i for i, x in enumerate(slots)}
        self.used: set[int] = set()
        self.constants: list[torch.Tensor] = []

    def persistent_id(self, obj):
        if isinstance(obj, torch.Tensor):
            if id(obj) in self.slot_ids:
                self.used.add(self.slot_ids[id(obj)])
                return ("slot", self.slot_ids[id(obj)])
            self.constants.append(obj)
            return ("constant", len(self.constants) - 1)
        return None


class _RefUnpickler(pickle.Unpickler):
    def __init__(self, file, slots, constants):
        super().__init__(file)
        self.slots, self.constants = slots, constants

    def persistent_load(self, pid):
        kind, i = pid
        return self.slots[i] if kind == "slot" else self.constants[i]


class _Rebuild:
    """``ctl`` as bytes, rebuilt around other tensors in its slots: ``self(slots)``."""

    def __init__(self, ctl, slots: list[torch.Tensor]):
        buf = io.BytesIO()
        pickler = _RefPickler(buf, slots)
        pickler.dump(ctl)
        self.blob = buf.getvalue()
        self.constants = [_primal(x).detach() for x in pickler.constants]
        #: the slots ``ctl`` holds (positions): a slot outside it would be baked in, not an input
        self.used_slots = frozenset(pickler.used)

    def __call__(self, slots):
        return _RefUnpickler(io.BytesIO(self.blob), list(slots), self.constants).load()


# ----------------------------------------------------------------------------- the traced step
class _SlotLayout:
    """What a build with slots (a forward-mode build, or a build pair with gradients:
    :mod:`torchelbow.sim.aot_vjp`) needs to place its flat inputs: the carry's length and floating
    entries, the numbers of slots and of recorded fields."""

    def __init__(self, base: aot._Layout, carry: list[torch.Tensor], n_slots: int, n_fields: int):
        self.base = base
        self.n_carry = len(carry)
        self.floating = [i for i, x in enumerate(carry) if x.is_floating_point()]
        self.n_slots = n_slots
        self.n_fields = n_fields

    @staticmethod
    def taker(flat) -> Callable[[int], list[torch.Tensor]]:
        """``take(n)``: the next ``n`` entries of ``flat``, in order."""
        at = 0

        def take(n):
            nonlocal at
            out = list(flat[at:at + n])
            at += n
            return out

        return take


class _Layout(_SlotLayout):
    """Positions of a forward-mode build's flat inputs: the carry, the tangents of its floating
    entries, the slots and their tangents, the step counter, the chunk's times, one buffer per
    recorded field and one per recorded field's tangent."""

    def inputs(self, carry, d_carry, slots, d_slots, k, times, outs, d_outs) -> list[torch.Tensor]:
        return [*carry, *d_carry, *slots, *d_slots, k, times, *outs, *d_outs]

    def split(self, flat):
        take = self.taker(flat)
        carry, d_carry = take(self.n_carry), take(len(self.floating))
        slots, d_slots = take(self.n_slots), take(self.n_slots)
        (k,), (times,) = take(1), take(1)
        return carry, d_carry, slots, d_slots, k, times, take(self.n_fields), take(self.n_fields)


def _traced_step(plant, rebuild: _Rebuild, layout: _Layout, fields: tuple[str, ...]) -> Callable:
    """The build's function of :meth:`_Layout.inputs`: step ``k`` of the chunk with its tangent,
    written into the inputs (the carry and its tangent, row ``k`` of each buffer, ``k + 1``)."""
    base = layout.base

    def step(*flat):
        carry, d_carry, slots, d_slots, k, times, outs, d_outs = layout.split(flat)
        at = k.reshape(1)
        t = times.index_select(0, at).reshape(())

        # forward mode of the caller's level (torch.func.jvp cannot nest in it); make_fx records the
        # tangent computations as plain operations
        full = _with_tangents(layout, carry, d_carry)
        ctl = rebuild([forward_ad.make_dual(x, dx) for x, dx in zip(slots, d_slots)])
        state, ctl_state, monitor = aot._uncarry(base, full)
        state, ctl_state, monitor, rec = engine.kept_step(plant, ctl, state, ctl_state, monitor, t, None, fields)
        nxt_all = aot._carry(base, state, ctl_state, monitor)
        nxt = [_primal(nxt_all[i]) for i in layout.floating]
        d_nxt = [_tangent(nxt_all[i]) for i in layout.floating]
        others = [nxt_all[i] for i in range(len(nxt_all)) if i not in layout.floating]
        d_rec = [_tangent(x) for x in rec]
        rec = [_primal(x) for x in rec]
        for buf, d_buf, x, dx in zip(outs, d_outs, rec, d_rec):
            buf.index_copy_(0, at, x.unsqueeze(0))
            d_buf.index_copy_(0, at, dx.unsqueeze(0))
        it = iter(others)
        for i, old in enumerate(carry):
            if i not in layout.floating:
                old.copy_(next(it))
        for i, x, dx, d_old in zip(layout.floating, nxt, d_nxt, d_carry):
            carry[i].copy_(x)
            d_old.copy_(dx)
        k.add_(1)
        return ()

    return step


# ----------------------------------------------------------------------------- build, verify, run
def _start(state, ctl_state, monitor):
    """The pieces of a forward-mode rollout: its layout and carry (primals, the floating entries' tangents)."""
    base = aot._layout(ctl_state, False)
    full = aot._carry(base, state, ctl_state, monitor)
    carry = [aot._dense(_primal(x)) for x in full]
    d_carry = [aot._dense(_tangent(x)) for x, p in zip(full, carry) if p.is_floating_point()]
    return base, carry, d_carry


def _records(plant, ctl, base, carry, times, fields, what: str = "a forward-mode build"):
    """Each recorded field's (shape, dtype) per step, from one eager step (floating fields only:
    :class:`~torchelbow.sim.aot.AotUnavailable` naming ``what`` otherwise)."""
    with torch.no_grad():
        state, ctl_state, monitor = aot._uncarry(base, carry)
        rec = engine.kept_step(plant, ctl, state, ctl_state, monitor, times[0], None, fields)[3]
    out = []
    for name, x in zip(fields, rec):
        if not x.is_floating_point():
            raise aot.AotUnavailable(f"{what} records floating fields only ({name!r} is {x.dtype})")
        out.append((tuple(x.shape), x.dtype))
    return out


def build(key: str, plant, ctl, state: PlantState, ctl_state: Any, monitor, times: torch.Tensor,
          fields: tuple[str, ...], slots: list[torch.Tensor]) -> aot.AotStep:
    """Trace, compile, verify and store the forward-mode step of this rollout under ``key`` (its
    dual tensors ``slots`` the build's inputs); returns it loaded.

    Raises:
        AotUnavailable: it cannot be traced or compiled, or differs from eager forward mode by more
            than round-off (recorded beside the builds, as for :func:`torchelbow.sim.aot.build`).
    """
    try:
        return _build(key, plant, ctl, state, ctl_state, monitor, times, fields, slots)
    except aot.AotUnavailable as exc:
        aot._record_refusal(key, str(exc))
        raise


def _build(key, plant, ctl, state, ctl_state, monitor, times, fields, slots) -> aot.AotStep:
    from torch.fx.experimental.proxy_tensor import make_fx

    base, carry, d_carry = _start(state, ctl_state, monitor)
    layout = _Layout(base, carry, len(slots), len(fields))
    records = _records(plant, ctl, base, carry, times, fields)
    n = aot.CHUNK_STEPS
    dev = state.q.device
    step_times = aot._padded(times, n)

    def buffers():
        return [torch.empty((n, *shape), dtype=dtype, device=dev) for shape, dtype in records]

    example = layout.inputs([x.clone() for x in carry], [x.clone() for x in d_carry],
                            [aot._dense(_primal(x)) for x in slots], [aot._dense(_tangent(x)) for x in slots],
                            torch.zeros((), dtype=torch.long, device=dev), step_times, buffers(), buffers())
    package, meta = aot._paths(key)
    package.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fn = _traced_step(plant, _Rebuild(ctl, slots), layout, fields)
            # make_fx writes into the example while tracing (real tensors): trace copies
            graph = make_fx(fn)(*[x.clone() for x in example])
            # forward AD's own checks (same size? same storage?) were answered while tracing; their
            # nodes have no users, and export would make each boolean a symbol it cannot guard on
            graph.graph.eliminate_dead_code()
            graph.recompile()
            exported = torch.export.export(graph, tuple(example), strict=False)
            with tempfile.TemporaryDirectory(dir=package.parent) as tmp:
                tmp_package = Path(tmp) / "step.pt2"
                aot.compile_package(exported, tmp_package, state.q.shape[0], STACK_BYTES_PER_TRIAL)
                step = aot.AotStep(tmp_package, base, dev, {"records": [[list(s), str(d)] for s, d in records]})
                info = _verify(step, plant, ctl, layout, carry, d_carry, slots, times, fields)
                info["stack_bytes"] = aot.stack_bytes(tmp_package)
                os.replace(tmp_package, package)
    except aot.AotUnavailable:
        raise
    except Exception as exc:  # the rollout falls back, saying why
        raise aot._compile_failure(exc, "the forward-mode step") from exc
    info.update(built_s=time.perf_counter() - t0, torch=torch.__version__, batch=int(state.q.shape[0]),
                dtype=str(state.q.dtype), device=str(dev), fields=list(fields), forward_mode=True,
                slots=len(slots), records=[[list(shape), str(dtype)] for shape, dtype in records],
                built=time.strftime("%Y-%m-%dT%H:%M:%S"))
    meta.write_text(json.dumps(info, indent=1))
    return aot.AotStep(package, base, dev, info)


def _verify(step: aot.AotStep, plant, ctl, layout: _Layout, carry, d_carry, slots, times, fields) -> dict:
    """The first :data:`~torchelbow.sim.aot.VERIFY_STEPS` steps both ways (eager: ``kept_step`` on
    dual tensors), primal and tangent of every output compared as :func:`torchelbow.sim.aot._verify`
    does; twice: with the rollout's own tangents, and with seeded random tangents of the carry and the
    slots. (A rollout's tangents stay zero for its first steps, so the first run alone would leave
    most tangent paths unchecked.)"""
    slot_p = [aot._dense(_primal(x)) for x in slots]
    own = _compare(step, plant, ctl, layout, carry, d_carry, slot_p, [aot._dense(_tangent(x)) for x in slots],
                   times, fields)
    gen = torch.Generator(device=carry[0].device).manual_seed(0)

    def noise(x):
        return torch.randn(x.shape, generator=gen, dtype=x.dtype, device=x.device)

    r_carry, r_slots = [noise(x) for x in d_carry], [noise(x) for x in slot_p]
    eager_ctl = _Rebuild(ctl, slots)([forward_ad.make_dual(p, t) for p, t in zip(slot_p, r_slots)])
    rand = _compare(step, plant, eager_ctl, layout, carry, r_carry, slot_p, r_slots, times, fields)
    return {"verified_steps": own["steps"], "verified_random_tangent_steps": rand["steps"],
            "max_abs_diff": max(own["worst"], rand["worst"])}


def _compare(step: aot.AotStep, plant, ctl, layout: _Layout, carry, d_carry, slot_p, d_slots, times,
             fields) -> dict:
    """Steps of the build against eager forward mode from ``carry`` with tangents ``d_carry`` (``ctl``
    holds the slots as dual tensors with tangents ``d_slots``); raises where they differ."""
    n = min(aot.VERIFY_STEPS, aot.CHUNK_STEPS, times.shape[0])
    rtol = aot.VERIFY_RTOL[carry[0].dtype]
    dev = carry[0].device
    N = aot.CHUNK_STEPS
    outs = [torch.empty((N, *shape), dtype=dtype, device=dev) for shape, dtype in step.records]
    d_outs = [torch.empty_like(x) for x in outs]
    k = torch.zeros((), dtype=torch.long, device=dev)
    c_carry, c_tan = [x.clone() for x in carry], [x.clone() for x in d_carry]
    inputs = layout.inputs(c_carry, c_tan, slot_p, [x.clone() for x in d_slots], k, aot._padded(times, N), outs,
                           d_outs)
    e_carry, e_tan = list(carry), list(d_carry)
    worst = 0.0
    base = layout.base
    with torch.no_grad():
        for j in range(n):
            full = _with_tangents(layout, e_carry, e_tan)
            state, ctl_state, monitor = aot._uncarry(base, full)
            state, ctl_state, monitor, rec = engine.kept_step(plant, ctl, state, ctl_state, monitor, times[j], None,
                                                              fields)
            nxt = aot._carry(base, state, ctl_state, monitor)
            e_carry = [_primal(x) for x in nxt]
            e_tan = [_tangent(nxt[i]) for i in layout.floating]
            step(inputs)
            if int(k) != j + 1:
                raise aot.AotUnavailable(f"the compiled step counted {int(k)} steps after {j + 1}")
            eager = e_carry + e_tan + [_primal(x) for x in rec] + [_tangent(x) for x in rec]
            compiled = c_carry + c_tan + [o[j] for o in outs] + [o[j] for o in d_outs]
            worst = max(worst, aot._compare_outputs(eager, compiled, j, rtol, "forward-mode step")[0])
    return {"steps": n, "worst": worst}


def jvp_rollout(step: aot.AotStep, plant, ctl, state: PlantState, ctl_state: Any, monitor, times: torch.Tensor,
                fields: tuple[str, ...], slots: list[torch.Tensor],
                progress: Callable[[int, int], None] | None = None):
    """All steps of ``times`` through a loaded forward-mode build: ``(state, ctl_state, monitor, ys)``
    as :func:`torchelbow.sim.aot.aot_rollout` returns them, each floating value a dual tensor of the
    current forward-AD level (primal and tangent from the build)."""
    base, carry, d_carry = _start(state, ctl_state, monitor)
    carry = [x.clone() for x in carry]
    d_carry = [x.clone() for x in d_carry]
    layout = _Layout(base, carry, len(slots), len(fields))
    T = times.shape[0]
    N = aot.CHUNK_STEPS
    padded = -(-T // N) * N
    dev = state.q.device
    step_times = aot._padded(times, padded)
    outs = [torch.empty((padded, *shape), dtype=dtype, device=dev) for shape, dtype in step.records]
    d_outs = [torch.empty_like(x) for x in outs]
    slot_p = [aot._dense(_primal(x)) for x in slots]
    slot_t = [aot._dense(_tangent(x)) for x in slots]
    k = torch.zeros((), dtype=torch.long, device=dev)
    for k0 in range(0, T, N):
        k.zero_()
        rows = slice(k0, k0 + N)
        inputs = layout.inputs(carry, d_carry, slot_p, slot_t, k, step_times[rows], [o[rows] for o in outs],
                               [o[rows] for o in d_outs])
        for _ in range(min(N, T - k0)):
            step(inputs)
        if progress is not None:
            progress(min(T, k0 + N), T)
    state, ctl_state, monitor = aot._uncarry(base, _with_tangents(layout, carry, d_carry))
    ys = [forward_ad.make_dual(o[:T], d[:T]) for o, d in zip(outs, d_outs)]
    return state, ctl_state, monitor, ys
