"""Batched rollouts of the plant under a control sequence or a (stateful) controller.

``rollout`` is differentiable end to end: gradients flow to the initial state, the controls,
the plant's buffers made to require grad, and any controller parameters. The MuJoCo path in
``validate/`` returns the same :class:`Record` for the same inputs.
"""

from __future__ import annotations

import contextlib
import gc
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import torch
import torch.utils.checkpoint

from torchelbow.sim.state import Observation, PlantState

__all__ = ["Controller", "Record", "RECORD_FIELDS", "rollout", "as_controller", "check_record_fields", "LimitWarning"]


class LimitWarning(UserWarning):
    """A rollout left the joint range, where MuJoCo's soft joint limit would act (not modelled)."""


@runtime_checkable
class Controller(Protocol):
    """A controller with its own state (delay lines, integrators, hidden states).

    ``initial_state(batch_size, dtype, device)`` → any pytree of tensors;
    ``__call__(obs, state)`` → ``(ctrl (B, U), next_state)``.
    """

    def initial_state(self, batch_size: int, dtype: torch.dtype, device: torch.device) -> Any: ...

    def __call__(self, obs: Observation, state: Any) -> tuple[torch.Tensor, Any]: ...


class _Stateless:
    def __init__(self, fn: Callable[[Observation], torch.Tensor]):
        self.fn = fn

    def initial_state(self, batch_size: int, dtype: torch.dtype, device: torch.device) -> None:
        return None

    def __call__(self, obs: Observation, state: None) -> tuple[torch.Tensor, None]:
        return self.fn(obs), None


def as_controller(controller: Controller | Callable[[Observation], torch.Tensor]) -> Controller:
    """Accept a :class:`Controller` or a plain ``f(obs) -> ctrl (B, U)`` callable."""
    if isinstance(controller, Controller):
        return controller
    if callable(controller):
        return _Stateless(controller)
    raise TypeError(f"controller must be callable, got {type(controller).__name__}")


@dataclass
class Record:
    """Time series of a rollout, every field shaped ``(B, T, ...)``; index ``k`` is the state at
    ``time[:, k]`` and the quantities computed there, from which step ``k`` advances (MuJoCo's
    ``mj_forward`` values before ``mj_step``). Units: s, rad, rad/s, m, m/s, N, N·m.

    Joint torques are positive towards flexion (increasing ``q``); ``motor_torque`` is the torque
    the robot applies to the joint. ``final_state`` is the state after the last step.
    ``left_joint_range`` (B,) marks rollouts whose ``q`` left the joint range at some step (the
    torch plant does not model MuJoCo's soft joint limit; such rollouts are not MuJoCo-exact).
    A rollout asked to record only some fields (``rollout(..., record=...)``) has ``None`` in the
    others.
    """

    time: torch.Tensor | None  # (B, T)
    q: torch.Tensor | None  # (B, T)
    qdot: torch.Tensor | None  # (B, T)
    act: torch.Tensor | None  # (B, T, M)
    muscle_length: torch.Tensor | None  # (B, T, M)
    muscle_velocity: torch.Tensor | None  # (B, T, M)
    muscle_moment: torch.Tensor | None  # (B, T, M)
    muscle_force: torch.Tensor | None  # (B, T, M) MuJoCo actuator_force (negative = pulling)
    muscle_torque: torch.Tensor | None  # (B, T, M)
    ctrl: torch.Tensor | None  # (B, T, U) after the ctrlrange clamp
    actuator_force: torch.Tensor | None  # (B, T, U)
    motor_torque: torch.Tensor | None  # (B, T)
    joint_torque: torch.Tensor | None  # (B, T) everything but damping
    qacc: torch.Tensor | None  # (B, T)
    final_state: PlantState
    left_joint_range: torch.Tensor  # (B,) bool

    def series(self) -> dict[str, torch.Tensor]:
        """The recorded (B, T, ...) fields by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name not in ("final_state", "left_joint_range") and getattr(self, f.name) is not None}

    def detach(self) -> Record:
        out = {f: None for f in RECORD_FIELDS}
        out.update({k: v.detach() for k, v in self.series().items()})
        return Record(**out, final_state=PlantState(*(x.detach() for x in self.final_state)),
                      left_joint_range=self.left_joint_range)


_STEP_FIELDS = ("ctrl", "actuator_force", "motor_torque", "joint_torque", "qacc")
_OBS_FIELDS = ("time", "q", "qdot", "act", "muscle_length", "muscle_velocity", "muscle_moment", "muscle_force",
               "muscle_torque")
#: The time-series fields of a :class:`Record`, the names ``rollout(..., record=...)`` accepts.
RECORD_FIELDS = _OBS_FIELDS + _STEP_FIELDS


def check_record_fields(record: Sequence[str] | str | None) -> tuple[str, ...] | None:
    """``record=`` of a rollout as a tuple of :data:`RECORD_FIELDS` (``None``: all); unknown names are errors."""
    if record is None:
        return None
    record = (record,) if isinstance(record, str) else tuple(record)
    unknown = [f for f in record if f not in RECORD_FIELDS]
    if unknown:
        raise ValueError(f"record: unknown field(s) {unknown}; choose from {list(RECORD_FIELDS)}")
    return record


def stack_record(obs_list: list[Observation], steps: list[dict[str, torch.Tensor]], final_state: PlantState,
                 q_range: tuple[float, float] | None, record: Sequence[str] | None = None) -> Record:
    """Assemble per-step values into a :class:`Record` (shared by the torch and MuJoCo paths);
    ``record``: the fields to keep (default all)."""
    keep = set(RECORD_FIELDS if record is None else record)
    series: dict[str, torch.Tensor | None] = {name: None for name in RECORD_FIELDS}
    series.update({name: torch.stack([getattr(o, name) for o in obs_list], dim=1) for name in _OBS_FIELDS
                   if name in keep})
    series.update({name: torch.stack([s[name] for s in steps], dim=1) for name in _STEP_FIELDS if name in keep})
    if q_range is not None:
        lo, hi = q_range
        all_q = torch.stack([o.q.detach() for o in obs_list] + [final_state.q.detach()], dim=1)
        left = ((all_q < lo) | (all_q > hi)).any(dim=1)
    else:
        left = torch.zeros(final_state.q.shape[0], dtype=torch.bool, device=final_state.q.device)
    return Record(**series, final_state=final_state, left_joint_range=left)


def _closed_loop_step(plant, ctl, state: PlantState, ctl_state, time: torch.Tensor):
    """observe → controller → advance; the unit that ``compile=True`` hands to ``torch.compile``."""
    obs = plant.observe(state, time)
    ctrl, ctl_state = ctl(obs, ctl_state)
    res = plant.advance(state, ctrl, obs)
    return res.next_state, ctl_state, obs, {name: getattr(res, name) for name in _STEP_FIELDS}


def _open_loop_step(plant, ctrl: torch.Tensor, state: PlantState, ctl_state, time: torch.Tensor):
    res = plant.step(state, ctrl, time)
    return res.next_state, None, res.observation, {name: getattr(res, name) for name in _STEP_FIELDS}


_COMPILED: dict[str, Callable] = {}
_MIN_RECOMPILE_LIMIT = 64


def _raise_recompile_limit() -> None:
    """Every (batch size, dtype, grad mode, recorded fields, chunk length) is a graph of its own:
    let dynamo keep more than its default 8 before it falls back to eager."""
    for key in ("recompile_limit", "cache_size_limit"):
        if hasattr(torch._dynamo.config, key) and getattr(torch._dynamo.config, key) < _MIN_RECOMPILE_LIMIT:
            setattr(torch._dynamo.config, key, _MIN_RECOMPILE_LIMIT)


def _compiled(name: str, fn: Callable) -> Callable:
    """One ``torch.compile`` wrapper per step kind, shared by all rollouts: new plants/controllers
    of the same structure and batch size reuse its graphs (tensors are graph inputs, not constants)."""
    if name not in _COMPILED:
        _raise_recompile_limit()
        # Inductor's vectorised CPU code for the float64 backward of the step corrupted the heap in
        # torch 2.13 ("free(): invalid next size") with the batch-first step; the per-step fallback
        # keeps scalar code. The scan path vectorises (see _scan_options).
        _COMPILED[name] = torch.compile(fn, dynamic=False, options={"cpp.vec_isa_ok": False})
    return _COMPILED[name]


# ----------------------------------------------------------------------------- compiled scan
# compile=True runs the whole rollout (or each checkpointed chunk) as one torch.compile'd
# ``scan`` over the steps: the step is traced and compiled once, the loop over the steps runs in
# the generated code (no per-step Python, guards or dispatch), the records are preallocated
# outputs of the scan, and autograd goes through scan's own backward (a reverse scan).

def _encode(leaves: list[torch.Tensor], dtype: torch.dtype) -> list[torch.Tensor]:
    """scan's autograd wants floating carries: integer/bool controller state travels as ``dtype``
    (exact: step counters stay far below 2**24)."""
    return [x if x.is_floating_point() else x.to(dtype) for x in leaves]


def _decode(leaves: list[torch.Tensor], dtypes: list[torch.dtype]) -> list[torch.Tensor]:
    return [x if d.is_floating_point else (x > 0.5 if d == torch.bool else x.round().to(d))
            for x, d in zip(leaves, dtypes)]


def _scan_chunk(plant, ctl, state: PlantState, ctl_state, times: torch.Tensor, controls: torch.Tensor | None,
                monitor: tuple[torch.Tensor, torch.Tensor], fields: tuple[str, ...]):
    """Run ``times.shape[0]`` steps as one ``scan`` (traced by torch.compile).

    Returns ``(state, ctl_state, monitor, ys)``: ``ys`` the recorded fields (T, B, ...) in the order
    of ``fields``; ``monitor`` = (first time a control was NaN/inf, +inf if none; 1 where ``q`` left
    the joint range), both (B,).
    """
    from torch._higher_order_ops.scan import scan
    from torch.utils._pytree import tree_flatten, tree_unflatten

    # carries are contiguous (scan's backward wants its gradient carries laid out like the primal
    # ones): the plant state as q, qdot and act (M, B) (the step's batch-last layout), then the
    # controller state's tensors
    all_leaves, spec = tree_flatten(ctl_state)
    tensor_at = [i for i, x in enumerate(all_leaves) if isinstance(x, torch.Tensor)]
    others = {i: x for i, x in enumerate(all_leaves) if not isinstance(x, torch.Tensor)}  # e.g. None
    dtypes = [all_leaves[i].dtype for i in tensor_at]
    n_ctl = len(tensor_at)

    def to_carry(state: PlantState, ctl_state) -> list[torch.Tensor]:
        flat = tree_flatten(ctl_state)[0]
        return [state.q, state.qdot, state.act.T] + _encode([flat[i] for i in tensor_at], times.dtype)

    def from_carry(carry) -> tuple[PlantState, object]:
        full = dict(others)
        full.update(zip(tensor_at, _decode(list(carry[3:3 + n_ctl]), dtypes)))
        ctl_state = tree_unflatten([full[i] for i in range(len(all_leaves))], spec)
        return PlantState(carry[0], carry[1], carry[2].T), ctl_state

    n_leaves = 3 + n_ctl
    lo, hi = plant.q_range if plant.joint_limited else (-math.inf, math.inf)
    obs_fields = [f for f in fields if f in _OBS_FIELDS]

    def body(carry, xs):
        state, ctl_state = from_carry(carry)
        bad_time, left = carry[n_leaves:]
        t = xs[0]
        if controls is None:
            obs = plant.observe(state, t)
            ctrl, ctl_state = ctl(obs, ctl_state)
            res = plant.advance(state, ctrl, obs)
            finite = torch.isfinite(res.ctrl).all(dim=-1)
            bad_time = torch.where(finite | torch.isfinite(bad_time), bad_time, t.expand_as(bad_time))
        else:
            res = plant.step(state, xs[1], t)
            obs = res.observation
        q_next = res.next_state.q
        left = torch.maximum(left, ((q_next < lo) | (q_next > hi)).to(left.dtype))
        out = [getattr(obs, f) for f in obs_fields] + [getattr(res, f) for f in fields if f in _STEP_FIELDS]
        new = to_carry(res.next_state, ctl_state) + [bad_time, left]
        # scan outputs must not alias its inputs or each other, and a carry keeps its input's
        # strides exactly (they can differ in size-1 dims, e.g. at batch 1)
        new = [torch.empty_strided(x.shape, c.stride(), dtype=c.dtype, device=c.device).copy_(x)
               for x, c in zip(new, carry)]
        return new, [x.clone() for x in out]

    xs = [times] if controls is None else [times, controls.movedim(1, 0)]
    init = [x.contiguous().clone() for x in to_carry(state, ctl_state)] + [m.clone() for m in monitor]
    carry, ys = scan(body, init, xs)
    state, ctl_state = from_carry(carry)
    return state, ctl_state, tuple(carry[n_leaves:]), ys


def _register_view_copy_decompositions() -> None:
    """Inductor (torch 2.13) has no lowering for ``select_copy``/``slice_copy``, which the
    functionalised forward and backward graphs of scan's autograd use for every view of a module
    buffer: each became an eager aten call in every step of the generated loop. Decompose them,
    as Inductor does ``narrow_copy``, into the view and a (fusible) copy."""
    from torch._inductor import decomposition as dec

    aten = torch.ops.aten

    def select_copy(x, dim, index):
        return aten.select.int(x, dim, index).clone(memory_format=torch.contiguous_format)

    def slice_copy(x, dim=0, start=None, end=None, step=1):
        return aten.slice.Tensor(x, dim, start, end, step).clone(memory_format=torch.contiguous_format)

    for op, fn in ((aten.select_copy.int, select_copy), (aten.slice_copy.Tensor, slice_copy)):
        dec.decompositions.setdefault(op, fn)


def _scan_options(grad: bool) -> dict:
    # vectorised C++ (the step is batch-last: one vector lane per batch element); without autograd
    # also a C++ wrapper, which runs the scan's loop without Python (~2x faster per step at small
    # batch) but compiles ~4x slower with the backward graphs, so those keep the Python wrapper
    return {"cpp.vec_isa_ok": True, "cpp_wrapper": not grad}


def _compiled_scan(dtype: torch.dtype, grad: bool) -> Callable:
    key = f"scan-{dtype}-{'grad' if grad else 'nograd'}"
    if key not in _COMPILED:
        _raise_recompile_limit()
        _register_view_copy_decompositions()
        _COMPILED[key] = torch.compile(_scan_chunk, dynamic=False, options=_scan_options(grad))
    return _COMPILED[key]


_MIN_BATCH_PER_THREAD = 1024  # trials per thread below which a compiled rollout uses fewer threads


def _scan_rollout(plant, ctl, initial_state: PlantState, ctl_state, times: torch.Tensor,
                  controls: torch.Tensor | None, fields: tuple[str, ...], checkpoint_every: int | None):
    """The compiled rollout: one scan, or a scan per ``checkpoint_every`` steps under gradient
    checkpointing. Returns (final_state, {field: (T, B, ...)}, bad_time (B,), left (B,) bool)."""
    fn = _compiled_scan(plant.dtype, torch.is_grad_enabled())
    B = initial_state.q.shape[0]
    T = times.shape[0]
    state = initial_state
    monitor = (torch.full((B,), math.inf, dtype=plant.dtype, device=plant.device),
               torch.zeros(B, dtype=plant.dtype, device=plant.device))
    if plant.joint_limited:
        lo, hi = plant.q_range
        monitor = (monitor[0], ((state.q < lo) | (state.q > hi)).to(plant.dtype))
    chunk = T if checkpoint_every is None else int(checkpoint_every)
    # the generated code's thread count is fixed when it compiles; below ~1000 trials per thread
    # the OpenMP barriers between the step's loops cost more than the threads gain (perf, batch
    # 108 on 2 threads: 45 % of the time in libgomp's barrier wait; 1 thread 71 vs 83 µs/step at
    # batch 108, 183 vs 217 at 512, but 743 vs 592 at 2048), so small batches run on fewer threads
    threads = max(1, min(torch.get_num_threads(), B // _MIN_BATCH_PER_THREAD))
    with _compiled_run_context(threads):
        pieces = _run_chunks(fn, plant, ctl, state, ctl_state, times, controls, monitor, fields, chunk,
                             checkpoint_every, threads)
    state, monitor, pieces = pieces
    ys = [p[0] if len(pieces) == 1 else torch.cat(p, 0) for p in zip(*pieces)] if pieces and pieces[0] else []
    final = PlantState(state.q, state.qdot, state.act.contiguous())
    return final, dict(zip(fields, ys)), monitor[0], monitor[1] > 0.5


def _run_chunks(fn, plant, ctl, state, ctl_state, times, controls, monitor, fields, chunk, checkpoint_every,
                threads):
    T = times.shape[0]
    pieces: list[tuple[torch.Tensor, ...]] = []

    def recomputable(*args):
        # a checkpointed chunk is run again during backward, outside this rollout: under the same
        # context, so that it meets the compiled graph's guards instead of recompiling there
        with _compiled_run_context(threads):
            return fn(*args)

    for k0 in range(0, T, chunk):
        k1 = min(T, k0 + chunk)
        ctrl_k = None if controls is None else controls[:, k0:k1]
        if checkpoint_every is None or not torch.is_grad_enabled():
            state, ctl_state, monitor, ys = fn(plant, ctl, state, ctl_state, times[k0:k1], ctrl_k, monitor, fields)
        else:
            state, ctl_state, monitor, ys = torch.utils.checkpoint.checkpoint(
                recomputable, plant, ctl, state, ctl_state, times[k0:k1], ctrl_k, monitor, fields,
                use_reentrant=False)
        pieces.append(tuple(ys))
    return state, monitor, pieces


@contextlib.contextmanager
def _compiled_run_context(threads: int):
    """Every call of a compiled scan runs with ``threads`` torch threads, without cyclic GC (the
    generated loop allocates per step; GC passes cost ~10 % at large batch) and with dynamo's
    ``capture_scalar_outputs`` (the scan's length); restored afterwards."""
    before = torch.get_num_threads()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        if threads != before:
            torch.set_num_threads(threads)
        with torch._dynamo.config.patch(capture_scalar_outputs=True):
            yield
    finally:
        if threads != before:
            torch.set_num_threads(before)
        if gc_was_enabled:
            gc.enable()


def rollout(plant, initial_state: PlantState, controls: torch.Tensor | None = None, *,
            controller: Controller | Callable[[Observation], torch.Tensor] | None = None,
            n_steps: int | None = None, start_time: float = 0.0, compile: bool = False,
            checkpoint_every: int | None = None, record: Sequence[str] | None = None) -> Record:
    """Run the torch plant for ``T`` steps.

    Args:
        plant: an :class:`~torchelbow.sim.plant.ElbowPlant`.
        initial_state: :class:`PlantState` with batch ``B``.
        controls: (B, T, U) open-loop controls in actuator order, or ``None`` with ``controller``.
        controller: closed loop: a :class:`Controller` or ``f(obs) -> ctrl (B, U)``; needs ``n_steps``.
        start_time: time of the first step, s.
        compile: run the rollout through ``torch.compile`` as one ``scan`` over the steps (the step
            is compiled once, fused and vectorised along the batch; the loop runs in generated code;
            forward and backward). The first call for a new batch size/dtype/structure/recorded
            fields compiles (tens of seconds on CPU, about twice that with gradients); it pays off
            for repeated rollouts (fitting, training, sweeps) and long ones, not for one short one.
            The controller must be traceable without side effects (a pure function of ``obs`` and
            its state); otherwise the rollout falls back to compiling each step separately.
        checkpoint_every: gradient checkpointing: keep only every ``checkpoint_every``-th state for
            backward and recompute the steps in between (memory ∝ T / checkpoint_every instead of T).
        record: the :data:`RECORD_FIELDS` to record (default all); the others are ``None`` in the
            :class:`Record`. Recording less saves memory and time at large batch.

    Returns:
        A :class:`Record` with ``T`` entries per series.

    Raises:
        ValueError/TypeError: bad shapes, dtypes, NaN/inf in the state or controls, or a
            controller output that is not finite (named with its step).
    """
    plant.check_state(initial_state)
    B = initial_state.q.shape[0]
    if (controls is None) == (controller is None):
        raise ValueError("give exactly one of controls (B, T, U) or controller")
    if controls is not None:
        plant.check_ctrl(controls, B, "controls")
        if controls.ndim != 3:
            raise ValueError(f"controls must have shape (B, T, U), got {tuple(controls.shape)}")
        if n_steps is not None and n_steps != controls.shape[1]:
            raise ValueError(f"n_steps={n_steps} disagrees with controls.shape[1]={controls.shape[1]}")
        n_steps = controls.shape[1]
    elif n_steps is None or int(n_steps) < 1:
        raise ValueError(f"n_steps must be a positive integer with a controller, got {n_steps}")
    if checkpoint_every is not None and int(checkpoint_every) < 1:
        raise ValueError(f"checkpoint_every must be a positive number of steps or None, got {checkpoint_every}")
    record = check_record_fields(record)
    fields = tuple(f for f in RECORD_FIELDS if record is None or f in record)
    n_steps = int(n_steps)
    ctl = as_controller(controller) if controller is not None else None
    ctl_state = ctl.initial_state(B, plant.dtype, plant.device) if ctl is not None else None
    h = plant.timestep
    times = start_time + h * torch.arange(n_steps, dtype=plant.dtype, device=plant.device)

    record_out = None
    if compile:
        try:
            record_out = _compiled_record(plant, ctl, initial_state, ctl_state, times, controls, fields,
                                          checkpoint_every, start_time)
        except torch._dynamo.exc.TorchDynamoException as exc:
            warnings.warn(f"compile=True: the rollout could not be compiled as one scan ({type(exc).__name__}: "
                          f"{str(exc).splitlines()[0] if str(exc) else ''}); compiling each step instead",
                          stacklevel=2)
    if record_out is None:
        record_out = _stepwise_record(plant, ctl, initial_state, ctl_state, times, controls, fields,
                                      checkpoint_every, compile)
    if ctl is not None and record_out[1] is not None:
        bad_time = record_out[1]
        b = int(torch.argmin(bad_time))
        k = int(round((float(bad_time[b]) - start_time) / h))
        raise ValueError(f"the controller returned NaN/inf at step {k} (t = {start_time + k * h:.4f} s), batch {b}")
    record_ = record_out[0]
    if bool(record_.left_joint_range.any()):
        n = int(record_.left_joint_range.sum())
        warnings.warn(f"{n} of {B} rollouts left the joint range {plant.q_range} rad; MuJoCo's soft joint "
                      "limit is not modelled, so those rollouts are not MuJoCo-exact (see Record.left_joint_range)",
                      LimitWarning, stacklevel=2)
    return record_


def _compiled_record(plant, ctl, initial_state, ctl_state, times, controls, fields, checkpoint_every,
                     start_time) -> tuple[Record, torch.Tensor | None]:
    scan_fields = tuple(f for f in fields if f != "time")
    final, ys, bad_time, left = _scan_rollout(plant, ctl, initial_state, ctl_state, times, controls, scan_fields,
                                              checkpoint_every)
    B = initial_state.q.shape[0]
    series: dict[str, torch.Tensor | None] = {name: None for name in RECORD_FIELDS}
    for name, y in ys.items():
        series[name] = y.movedim(0, 1).contiguous()  # (T, B, ...) -> (B, T, ...)
    if "time" in fields:
        series["time"] = times.unsqueeze(0).expand(B, -1).contiguous()
    record_ = Record(**series, final_state=final, left_joint_range=left)
    bad = None
    if ctl is not None and bool(torch.isfinite(bad_time).any()):
        bad = bad_time
    return record_, bad


def _stepwise_record(plant, ctl, initial_state, ctl_state, times, controls, fields, checkpoint_every,
                     compile) -> tuple[Record, torch.Tensor | None]:
    n_steps = times.shape[0]
    if ctl is not None:
        step_fn = _compiled("closed", _closed_loop_step) if compile else _closed_loop_step
        one_step = lambda k, state, cs: step_fn(plant, ctl, state, cs, times[k])  # noqa: E731
    else:
        step_fn = _compiled("open", _open_loop_step) if compile else _open_loop_step
        one_step = lambda k, state, cs: step_fn(plant, controls[:, k], state, cs, times[k])  # noqa: E731

    def run(k0: int, k1: int, state, cs):
        obs_chunk, step_chunk = [], []
        for k in range(k0, k1):
            state, cs, obs, fields_k = one_step(k, state, cs)
            obs_chunk.append(obs)
            step_chunk.append(fields_k)
        return state, cs, obs_chunk, step_chunk

    state = initial_state
    obs_list: list[Observation] = []
    steps: list[dict[str, torch.Tensor]] = []
    chunk = n_steps if checkpoint_every is None else int(checkpoint_every)
    for k0 in range(0, n_steps, chunk):
        k1 = min(n_steps, k0 + chunk)
        if checkpoint_every is None or not torch.is_grad_enabled():
            state, ctl_state, obs_chunk, step_chunk = run(k0, k1, state, ctl_state)
        else:
            state, ctl_state, obs_chunk, step_chunk = torch.utils.checkpoint.checkpoint(
                run, k0, k1, state, ctl_state, use_reentrant=False)
        obs_list += obs_chunk
        steps += step_chunk
    state = PlantState(state.q, state.qdot, state.act.contiguous())
    record_ = stack_record(obs_list, steps, state, plant.q_range if plant.joint_limited else None, fields)
    bad = None
    if ctl is not None:
        ctrl = torch.stack([s["ctrl"].detach() for s in steps], dim=1)
        nonfinite = ~torch.isfinite(ctrl).all(dim=-1)
        if bool(nonfinite.any()):
            b, k = (int(i) for i in nonfinite.nonzero()[0])
            bad = torch.full((ctrl.shape[0],), math.inf, dtype=times.dtype, device=times.device)
            bad[b] = times[k]
    return record_, bad
