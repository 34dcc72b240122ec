"""The loop behind :func:`~torchelbow.sim.rollout.rollout`: one step body, one chunking loop, two engines
(a third, ahead of time, in :mod:`torchelbow.sim.aot`).

* :func:`step_body` — observe → controller (or the given control) → advance, plus the rollout's
  monitor (first non-finite control, joint-range exit). Both engines run exactly this function.
* :func:`run_chunks` — the steps in chunks: gradient checkpointing per chunk, progress after each.
* engines, each ``(plant, ctl, state, ctl_state, monitor, times, controls, fields) -> (state,
  ctl_state, monitor, ys)`` for one chunk (``ys``: the recorded fields, each (n, B, ...)):
  :func:`stepwise_chunk` (a Python loop over :func:`kept_step`, each step optionally compiled) and
  :func:`scan_chunk` (one ``scan`` over :func:`step_body`, compiled by ``torch.compile``: the loop
  runs in generated code; autograd goes through scan's reverse scan). The ahead-of-time engine
  (:func:`torchelbow.sim.aot.aot_rollout`) keeps :func:`run_chunks`' contract, its step :func:`kept_step`
  exported and compiled, writing each step's rows into the rollout's record in place.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
import torch.utils.checkpoint

from torchelbow.sim.record import OBS_FIELDS, STEP_FIELDS
from torchelbow.sim.state import PlantState

__all__ = ["step_body", "kept_step", "unaliased", "differentiable_step", "UniformGradStep", "initial_monitor", "run_chunks",
           "stepwise_chunk", "scan_chunk", "DEFAULT_CHUNK_STEPS"]

#: steps per chunk of an eager rollout without checkpointing (how often ``progress`` is called)
DEFAULT_CHUNK_STEPS = 100

Monitor = tuple[torch.Tensor, torch.Tensor]  # (bad_time (B,), left (B,)) in the plant's dtype


def initial_monitor(plant, state: PlantState) -> Monitor:
    """(time of the first non-finite control, +inf if none; 1 where ``q`` has left the joint range)."""
    B = state.q.shape[0]
    bad_time = torch.full((B,), math.inf, dtype=plant.dtype, device=plant.device)
    left = torch.zeros(B, dtype=plant.dtype, device=plant.device)
    if plant.joint_limited:
        lo, hi = plant.q_range
        left = ((state.q < lo) | (state.q > hi)).to(plant.dtype)
    return bad_time, left


def unaliased(tree: Any) -> Any:
    """``tree`` (a controller state pytree) with every tensor that appears more than once after its
    first appearance replaced by a copy: a compiled step guards on which inputs alias each other, so
    an initial state whose zeros are one shared tensor would build a second graph at step 1."""
    from torch.utils._pytree import tree_flatten, tree_unflatten

    leaves, spec = tree_flatten(tree)
    seen: set[int] = set()
    out = []
    for x in leaves:
        if isinstance(x, torch.Tensor):
            if id(x) in seen:
                x = x.clone()
            seen.add(id(x))
        out.append(x)
    return tree_unflatten(out, spec)


def step_body(plant, ctl, state: PlantState, ctl_state: Any, monitor: Monitor, t: torch.Tensor,
              ctrl: torch.Tensor | None):
    """One step at time ``t`` (0-d): ``ctrl`` (B, U) open loop, or ``ctl`` closed loop.

    Returns ``(step result, ctl_state, monitor)``; the step result's ``observation`` holds the
    quantities at ``state`` (the record's row for this step).
    """
    obs = plant.observe(state, t)
    if ctl is not None:
        ctrl, ctl_state = ctl(obs, ctl_state)
    res = plant.advance(state, ctrl, obs)
    bad_time, left = monitor
    if ctl is not None:
        finite = torch.isfinite(res.ctrl).all(dim=-1)
        bad_time = torch.where(finite | torch.isfinite(bad_time), bad_time, t.to(bad_time.dtype).expand_as(bad_time))
    if plant.joint_limited:
        lo, hi = plant.q_range
        q = res.next_state.q
        left = torch.maximum(left, ((q < lo) | (q > hi)).to(left.dtype))
    return res, ctl_state, (bad_time, left)


def kept_step(plant, ctl, state: PlantState, ctl_state: Any, monitor: Monitor, t: torch.Tensor,
              ctrl: torch.Tensor | None, fields: tuple[str, ...]):
    """:func:`step_body` returning only what a rollout keeps: ``(next_state, ctl_state, monitor,
    recorded)``, ``recorded`` the values of ``fields`` (see :func:`recorded`). Compiled, the step's
    graph then has no outputs nobody reads (the full step result is ~3x as many tensors, each an
    allocation per step and, with autograd, a gradient input of the backward)."""
    res, ctl_state, monitor = step_body(plant, ctl, state, ctl_state, monitor, t, ctrl)
    return res.next_state, ctl_state, monitor, recorded(res, fields)


def _needing_grad(tree: Any) -> Any:
    """``tree`` with each floating tensor that does not require grad replaced by a detached copy that
    does (a tensor that does not require grad has no gradient path to anything, so this changes no
    gradient; it only makes the pattern the same at every step).

    Runs every step: tuples (named ones included), lists and dicts are walked here (15 µs instead
    of ``tree_map``'s 42 µs for a PID + reflex state), other pytree nodes by ``tree_map``."""
    if isinstance(tree, torch.Tensor):
        if tree.is_floating_point() and not tree.requires_grad:
            return tree.detach().requires_grad_(True)
        return tree
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return tree
    if type(tree) is tuple or type(tree) is list:
        return type(tree)(_needing_grad(x) for x in tree)
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):  # a NamedTuple
        return type(tree)(*(_needing_grad(x) for x in tree))
    if type(tree) is dict:
        return {k: _needing_grad(v) for k, v in tree.items()}
    from torch.utils._pytree import tree_map

    return tree_map(lambda x: _needing_grad(x) if isinstance(x, torch.Tensor) else x, tree)


def _any_requires_grad(tree: Any) -> bool:
    from torch.utils._pytree import tree_leaves

    return any(isinstance(x, torch.Tensor) and x.requires_grad for x in tree_leaves(tree))


def differentiable_step(plant, ctl, state: PlantState, ctl_state: Any, monitor: Monitor, t: torch.Tensor,
                        ctrl: torch.Tensor | None) -> bool:
    """Whether a step from these inputs has results that require grad (autograd on): one eager
    :func:`step_body`, its results discarded (controllers are pure functions of their inputs)."""
    if not torch.is_grad_enabled():
        return False
    res, ctl_state, monitor = step_body(plant, ctl, state, ctl_state, monitor, t, ctrl)
    return _any_requires_grad((res.next_state, ctl_state, monitor))


class UniformGradStep:
    """A compiled step (``step``, :func:`kept_step`'s signature) that builds one graph per grad mode.

    A compiled step guards on which inputs require grad, and with autograd on that changes over the
    first steps (step 0's state does not, step 1's does once it depends on a parameter, a
    controller's integrator from step 2, ...): each change would build another graph (measured: 3
    for a stretch). With ``differentiable`` (:func:`differentiable_step` of the rollout's first
    step) every step's floating state and controller state are made to require grad
    (:func:`_needing_grad`) before the compiled step sees them — the same at every step, in the
    forward and in a checkpointed chunk's recomputation.
    """

    def __init__(self, step: Callable, differentiable: bool):
        self.step = step
        self.differentiable = differentiable

    def __call__(self, plant, ctl, state: PlantState, ctl_state: Any, monitor: Monitor, t: torch.Tensor,
                 ctrl: torch.Tensor | None, fields: tuple[str, ...]):
        if self.differentiable:
            state, ctl_state, monitor = _needing_grad((state, ctl_state, monitor))
        return self.step(plant, ctl, state, ctl_state, monitor, t, ctrl, fields)


def recorded(res, fields: tuple[str, ...]) -> list[torch.Tensor]:
    """The values of ``fields`` (in that order) from a step result."""
    return [getattr(res.observation, f) if f in OBS_FIELDS else getattr(res, f) for f in fields]


Chunk = Callable[..., tuple[PlantState, Any, Monitor, list[torch.Tensor]]]


def run_chunks(chunk_fn: Chunk, plant, ctl, state: PlantState, ctl_state: Any, monitor: Monitor,
               times: torch.Tensor, controls: torch.Tensor | None, fields: tuple[str, ...], chunk_steps: int,
               checkpoint: bool, progress: Callable[[int, int], None] | None,
               context: Callable[[], Any] | None = None):
    """Run all ``times.shape[0]`` steps in chunks of ``chunk_steps``; with ``checkpoint`` (and
    autograd on) each chunk keeps only its input for backward and runs again there (under
    ``context()``, the context its forward ran in). ``progress(steps_done, n_steps)`` after each chunk.

    Returns ``(state, ctl_state, monitor, ys)``, ``ys`` the recorded fields (T, B, ...).
    """
    T = times.shape[0]
    pieces: list[list[torch.Tensor]] = []

    def recomputable(*args):
        with context() if context is not None else _nothing():
            return chunk_fn(*args)

    for k0 in range(0, T, chunk_steps):
        k1 = min(T, k0 + chunk_steps)
        args = (plant, ctl, state, ctl_state, monitor, times[k0:k1],
                None if controls is None else controls[:, k0:k1], fields)
        if checkpoint and torch.is_grad_enabled():
            state, ctl_state, monitor, ys = torch.utils.checkpoint.checkpoint(recomputable, *args, use_reentrant=False)
        else:
            state, ctl_state, monitor, ys = chunk_fn(*args)
        pieces.append(list(ys))
        if progress is not None:
            progress(k1, T)
    ys = [p[0] if len(pieces) == 1 else torch.cat(p, 0) for p in zip(*pieces)] if pieces and pieces[0] else []
    return state, ctl_state, monitor, ys


class _nothing:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


# ----------------------------------------------------------------------------- stepwise engine
def stepwise_chunk(plant, ctl, state: PlantState, ctl_state: Any, monitor: Monitor, times: torch.Tensor,
                   controls: torch.Tensor | None, fields: tuple[str, ...], step: Callable = kept_step):
    """The steps of ``times`` one Python iteration each (``step``: :func:`kept_step` or its compiled form)."""
    rows: list[list[torch.Tensor]] = []
    for k in range(times.shape[0]):
        state, ctl_state, monitor, row = step(plant, ctl, state, ctl_state, monitor, times[k],
                                              None if controls is None else controls[:, k], fields)
        rows.append(row)
    ys = [torch.stack(col, 0) for col in zip(*rows)] if rows and rows[0] else []
    return state, ctl_state, monitor, ys


# ----------------------------------------------------------------------------- scan engine
def _encode(leaves: list[torch.Tensor], dtype: torch.dtype) -> list[torch.Tensor]:
    """scan's autograd wants floating carries: integer/bool controller state travels as ``dtype``
    (exact: step counters stay far below 2**24)."""
    return [x if x.is_floating_point() else x.to(dtype) for x in leaves]


def _decode(leaves: list[torch.Tensor], dtypes: list[torch.dtype]) -> list[torch.Tensor]:
    return [x if d.is_floating_point else (x > 0.5 if d == torch.bool else x.round().to(d))
            for x, d in zip(leaves, dtypes)]


def _dense(x: torch.Tensor) -> torch.Tensor:
    """A copy of ``x`` with row-major strides (scan compares the strides of its initial and carried
    values, size-1 dims included: a (6, 1) transpose of a (1, 6) tensor has strides (1, 6), its
    gradient (1, 1))."""
    return torch.empty(x.shape, dtype=x.dtype, device=x.device).copy_(x)


def scan_chunk(plant, ctl, state: PlantState, ctl_state: Any, monitor: Monitor, times: torch.Tensor,
               controls: torch.Tensor | None, fields: tuple[str, ...]):
    """Run the steps of ``times`` as one ``scan`` over :func:`step_body` (traced by torch.compile)."""
    from torch._higher_order_ops.scan import scan
    from torch.utils._pytree import tree_flatten, tree_unflatten

    # carries: the plant state as q, qdot and act (M, B) (the step's batch-last layout), the
    # controller state's tensors, then the monitor; all row-major (see _dense)
    all_leaves, spec = tree_flatten(ctl_state)
    tensor_at = [i for i, x in enumerate(all_leaves) if isinstance(x, torch.Tensor)]
    others = {i: x for i, x in enumerate(all_leaves) if not isinstance(x, torch.Tensor)}  # e.g. None
    dtypes = [all_leaves[i].dtype for i in tensor_at]
    n_ctl = len(tensor_at)
    n_leaves = 3 + n_ctl

    def to_carry(state: PlantState, ctl_state, monitor) -> list[torch.Tensor]:
        flat = tree_flatten(ctl_state)[0]
        return [state.q, state.qdot, state.act] + _encode([flat[i] for i in tensor_at], state.q.dtype) + list(monitor)

    def from_carry(carry):
        full = dict(others)
        full.update(zip(tensor_at, _decode(list(carry[3:n_leaves]), dtypes)))
        ctl_state = tree_unflatten([full[i] for i in range(len(all_leaves))], spec)
        return PlantState(carry[0], carry[1], carry[2]), ctl_state, tuple(carry[n_leaves:])

    def body(carry, xs):
        state, ctl_state, monitor = from_carry(carry)
        res, ctl_state, monitor = step_body(plant, ctl, state, ctl_state, monitor, xs[0],
                                            None if controls is None else xs[1])
        new = to_carry(res.next_state, ctl_state, monitor)
        # scan outputs must not alias its inputs or each other, and keep the carries' strides
        new = [torch.empty_strided(x.shape, c.stride(), dtype=c.dtype, device=c.device).copy_(x)
               for x, c in zip(new, carry)]
        return new, [x.clone() for x in recorded(res, fields)]

    xs = [times] if controls is None else [times, controls.movedim(1, 0)]
    init = [_dense(x) for x in to_carry(state, ctl_state, monitor)]
    carry, ys = scan(body, init, xs)
    state, ctl_state, monitor = from_carry(carry)
    return state, ctl_state, monitor, list(ys)
