"""Batched rollouts of the plant under a control sequence or a (stateful) controller.

``rollout`` is differentiable end to end: gradients flow to the initial state, the controls,
the plant's buffers made to require grad, and any controller parameters. The MuJoCo backend
(:mod:`torchelbow.backends.mujoco`) returns the same :class:`Record` for the same inputs.

The loop itself lives in :mod:`torchelbow.sim.engine` (one step body, one chunking loop, the
stepwise and scan engines), the ``torch.compile`` machinery in :mod:`torchelbow.sim.compiled`, the
ahead-of-time builds in :mod:`torchelbow.sim.aot`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import operator
import warnings
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import torch

from torchelbow.sim import compiled as _compiled
from torchelbow.sim import aot, engine
from torchelbow.sim.aot import AotBuildMissing, AotUnavailable
from torchelbow.sim.record import RECORD_FIELDS, Record, check_record_fields, stack_record
from torchelbow.sim.state import Observation, PlantState
from torchelbow.conventions import joint_rad_to_clinical_deg

__all__ = ["Controller", "Record", "RECORD_FIELDS", "ProgressFn", "rollout", "as_controller",
           "check_record_fields", "stack_record", "LimitWarning", "AotFallbackWarning", "AotUnavailable", "AotBuildMissing", "MAX_STEPS", "check_n_steps"]

#: ``progress(steps_done, n_steps)``, called by :func:`rollout` after each chunk of steps
ProgressFn = Callable[[int, int], None]
#: the most steps one rollout accepts (2e7 steps of 2 ms = 11 hours of simulated time)
MAX_STEPS = 20_000_000


class LimitWarning(UserWarning):
    """A rollout left the joint range, where MuJoCo's soft joint limit would act (not modelled)."""


class AotFallbackWarning(UserWarning):
    """``compile="aot"`` could not build (or was refused) this rollout's step: it runs eagerly; the
    message says why."""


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


def check_n_steps(n_steps) -> int:
    """``n_steps`` as an int in [1, MAX_STEPS] (TypeError / ValueError naming the range otherwise)."""
    try:
        if isinstance(n_steps, bool):
            raise TypeError
        n = operator.index(n_steps)
    except TypeError:
        raise TypeError(f"n_steps must be an integer in [1, {MAX_STEPS}], got {type(n_steps).__name__} "
                        f"{n_steps!r}") from None
    if not 1 <= n <= MAX_STEPS:
        raise ValueError(f"n_steps must be an integer in [1, {MAX_STEPS}] (a rollout has at least one step), got {n}")
    return n


def rollout(plant, initial_state: PlantState, controls: torch.Tensor | None = None, *,
            controller: Controller | Callable[[Observation], torch.Tensor] | None = None,
            n_steps: int | None = None, start_time: float = 0.0, compile: bool | str = False,
            checkpoint_every: int | None = None, record: Sequence[str] | None = None,
            progress: ProgressFn | None = None, aot_fallback: bool = True, aot_build: bool = True) -> Record:
    """Run the torch plant for ``T`` steps.

    Args:
        plant: an :class:`~torchelbow.sim.plant.ElbowPlant` (float32 or float64).
        initial_state: :class:`PlantState` with batch ``B``.
        controls: (B, T, U) open-loop controls in actuator order, or ``None`` with ``controller``.
        controller: closed loop: a :class:`Controller` or ``f(obs) -> ctrl (B, U)``; needs ``n_steps``.
        n_steps: closed loop: the number of steps ``T``, in [1, :data:`MAX_STEPS`].
        start_time: time of the first step, s; step ``k`` is at ``start_time + k × timestep``.
        compile: run the steps through ``torch.compile`` (:data:`~torchelbow.sim.compiled.COMPILE_MODES`):
            ``True`` or ``"step"``: each step one compiled graph (fused, called from a Python loop;
            forward and backward), built once per machine: the first call for a new dtype, grad
            mode, batch size, structure and recorded fields builds it (17–45 s on a 2-core CPU with
            gradients) and stores it in the on-disk cache
            (:func:`torchelbow.sim.compiled.cache_dir`), from which later processes load it in
            seconds. ``"scan"``: the whole rollout one compiled ``scan`` (the loop in generated code,
            vectorised along the batch: about 2x faster per step than ``"step"``), one build per
            process serving every batch size ≥ 2 and every length (a batch of one builds its own),
            but built again in every process (minutes with gradients: torch 2.13 does not cache a
            compiled scan). ``"aot"``: the step compiled ahead of time
            (:mod:`torchelbow.sim.aot`), one build per configuration — every parameter value
            included — and machine (about a minute, checked against the eager step on its first
            steps; equal to eager to round-off), loaded by later processes in milliseconds; for rerunning the same
            experiment. With autograd on and controller tensors (or the initial state) that
            require grad, a build pair with those tensors as inputs instead — one pair serves
            every value — the rollout one autograd node whose backward runs the adjoint build
            (:mod:`torchelbow.sim.aot_vjp`; closed loops only: open-loop controls or plant buffers
            that require grad run eagerly, saying why). ``False``: eager. Compiling pays off for repeated
            rollouts (fitting, training, sweeps) and long ones. The controller must be traceable
            without side effects (a pure function of ``obs`` and its state); otherwise ``"scan"``
            falls back to ``"step"``, ``"aot"`` to eager (with a warning saying why).
        checkpoint_every: gradient checkpointing: keep only every ``checkpoint_every``-th state for
            backward and recompute the steps in between (memory ∝ T / checkpoint_every instead of T).
        record: the :data:`RECORD_FIELDS` to record (default all); the others are ``None`` in the
            :class:`Record`. Recording less saves memory and time at large batch.
        aot_fallback: with ``compile="aot"``, where this configuration's build cannot be made or
            loaded: ``True`` runs the rollout eagerly after an :class:`AotFallbackWarning` saying why;
            ``False`` raises :class:`~torchelbow.sim.aot.AotUnavailable` instead (for a caller
            with a better fallback than eager, e.g. a forward-mode fit's autograd).
        aot_build: with ``compile="aot"``: ``False`` only loads a stored build; a configuration
            without one is unavailable (:class:`~torchelbow.sim.aot.AotBuildMissing`, handled as
            ``aot_fallback`` says), and nothing is built.
        progress: ``progress(steps_done, n_steps)`` called after each chunk of steps (every
            ``checkpoint_every`` steps, else every :data:`~torchelbow.sim.engine.DEFAULT_CHUNK_STEPS`
            steps eagerly and once at the end compiled); its last call has ``steps_done == n_steps``.
            An exception it raises (e.g. ``KeyboardInterrupt``) ends the rollout.

    Returns:
        A :class:`Record` with ``T`` entries per series.

    Raises:
        ValueError/TypeError: bad shapes, dtypes (float32/float64 only), NaN/inf in the state or
            controls, ``n_steps`` outside its range, or a controller output that is not finite
            (named with its step).
        AotUnavailable: ``compile="aot"`` with ``aot_fallback=False``, and no build can be made or
            loaded (the reason in the message; :class:`~torchelbow.sim.aot.AotBuildMissing` where
            ``aot_build=False`` and none is stored).
    """
    mode = _compiled.compile_mode(compile)
    plant.check_state(initial_state)
    B = initial_state.q.shape[0]
    if (controls is None) == (controller is None):
        raise ValueError("give exactly one of controls (B, T, U) or controller")
    if controls is not None:
        plant.check_ctrl(controls, B, "controls")
        if controls.ndim != 3:
            raise ValueError(f"controls must have shape (B, T, U), got {tuple(controls.shape)}")
        if controls.shape[1] < 1:
            raise ValueError(f"controls must hold at least one step: shape (B, T >= 1, U), got {tuple(controls.shape)}")
        if n_steps is not None and n_steps != controls.shape[1]:
            raise ValueError(f"n_steps={n_steps} disagrees with controls.shape[1]={controls.shape[1]}")
        n_steps = controls.shape[1]
    elif n_steps is None:
        raise ValueError(f"n_steps (an integer in [1, {MAX_STEPS}]) is required with a controller")
    n_steps = check_n_steps(n_steps)
    if checkpoint_every is not None and (isinstance(checkpoint_every, bool) or int(checkpoint_every) < 1):
        raise ValueError(f"checkpoint_every must be a positive number of steps or None, got {checkpoint_every}")
    if checkpoint_every is not None and mode == "aot":
        raise ValueError("checkpoint_every applies to autograd graphs (compile=False, 'step' or 'scan'); "
                         "compile='aot' keeps none (with gradients it stores one state per step, see "
                         "torchelbow.sim.aot_vjp)")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be a callable progress(steps_done, n_steps) or None, got "
                        f"{type(progress).__name__}")
    if not (isinstance(start_time, (int, float)) and math.isfinite(start_time)):
        raise ValueError(f"start_time must be a finite number of seconds, got {start_time!r}")
    record = check_record_fields(record)
    fields = tuple(f for f in RECORD_FIELDS if (record is None or f in record) and f != "time")
    ctl = as_controller(controller) if controller is not None else None
    ctl_state = engine.unaliased(ctl.initial_state(B, plant.dtype, plant.device)) if ctl is not None else None
    h = plant.timestep
    # the clock is float64 in every dtype (Observation.time); the record keeps the plant's dtype
    times = start_time + float(h) * torch.arange(n_steps, dtype=torch.float64, device=plant.device)
    monitor = engine.initial_monitor(plant, initial_state)
    run = None
    if mode == "aot":
        run = _run_aot(plant, ctl, initial_state, ctl_state, monitor, times, controls, fields, progress,
                       fallback=aot_fallback, build=aot_build)
        mode = None  # None: no build to use, eager
    if mode == "scan":
        try:
            run = _run_scan(plant, ctl, initial_state, ctl_state, monitor, times, controls, fields,
                            checkpoint_every, progress)
        except torch._dynamo.exc.TorchDynamoException as exc:
            warnings.warn(f"compile='scan': the rollout could not be compiled as one scan ({type(exc).__name__}: "
                          f"{str(exc).splitlines()[0] if str(exc) else ''}); compiling each step instead",
                          stacklevel=2)
            mode = "step"
    if run is None:
        run = _run_stepwise(plant, ctl, initial_state, ctl_state, monitor, times, controls, fields,
                            checkpoint_every, progress, compiled=mode == "step")
    final, _, (bad_time, left), ys = run
    if ctl is not None and bool(torch.isfinite(bad_time).any()):
        b = int(torch.argmin(bad_time))
        k = int(round((float(bad_time[b]) - start_time) / h))
        raise ValueError(f"the controller returned NaN/inf at step {k} (t = {start_time + k * h:.4f} s), batch {b}")
    series: dict[str, torch.Tensor | None] = {name: None for name in RECORD_FIELDS}
    for name, y in zip(fields, ys):
        series[name] = y.movedim(0, 1).contiguous()  # (T, B, ...) -> (B, T, ...)
    if record is None or "time" in record:
        series["time"] = times.to(plant.dtype).unsqueeze(0).expand(B, -1).contiguous()
    record_ = Record(**series, final_state=PlantState(final.q, final.qdot, final.act.contiguous()),
                     left_joint_range=left > 0.5)
    if bool(record_.left_joint_range.any()):
        n = int(record_.left_joint_range.sum())
        lo, hi = plant.q_range
        warnings.warn(f"{n} of {B} rollouts left the joint range (elbow angle {joint_rad_to_clinical_deg(hi):.1f}–"
                      f"{joint_rad_to_clinical_deg(lo):.1f}°, q {lo:g}–{hi:g} rad); MuJoCo's soft joint limit is not "
                      "modelled, so those rollouts are not MuJoCo-exact (flagged per trial as left_joint_range)",
                      LimitWarning, stacklevel=2)
    return record_


_BUILT: set[tuple] = set()  # the builds this process has announced (the log line)


def _announce_once(key: tuple, engine: str, ctl, B: int, dtype: torch.dtype, grad: bool, steps: int,
                   forward_mode: bool = False) -> None:
    """Log a build of ``engine`` the first time this process runs a rollout of build ``key``."""
    if key not in _BUILT:
        _compiled.announce_build(engine, "closed loop" if ctl is not None else "open loop", B, dtype, grad, steps,
                                 forward_mode)
        _BUILT.add(key)


def _run_stepwise(plant, ctl, state, ctl_state, monitor, times, controls, fields, checkpoint_every, progress,
                  compiled: bool):
    """The eager engine, or with ``compiled`` the ``"step"`` engine: a Python loop over the step body."""
    ckpt = checkpoint_every is not None
    step, context = engine.kept_step, None
    if compiled:
        differentiable = engine.differentiable_step(plant, ctl, state, ctl_state, monitor, times[0],
                                                    None if controls is None else controls[:, 0])
        step = engine.UniformGradStep(_compiled.compiled_step("kept", engine.kept_step), differentiable)
        context = _compiled.compiled_step_context
        B, grad = state.q.shape[0], torch.is_grad_enabled()
        # static shapes: each batch size is a build of its own
        _announce_once(("step", B, plant.dtype, grad, fields, ctl is None), "step", ctl, B, plant.dtype, grad,
                       times.shape[0])

    def chunk_fn(*args):
        return engine.stepwise_chunk(*args, step=step)

    with context() if context is not None else contextlib.nullcontext():
        return engine.run_chunks(chunk_fn, plant, ctl, state, ctl_state, monitor, times, controls, fields,
                                 int(checkpoint_every) if ckpt else engine.DEFAULT_CHUNK_STEPS, ckpt, progress,
                                 context)


def _run_aot(plant, ctl, state, ctl_state, monitor, times, controls, fields, progress, *, fallback: bool = True,
             build: bool = True):
    """The ``"aot"`` engine: the stored build of this configuration, or a new one (``build``);
    where there is none, ``None`` after a warning saying why (the rollout then runs eagerly), or
    with ``fallback=False`` :class:`AotUnavailable` raised."""
    from torchelbow.sim import aot_jvp, aot_vjp

    first_ctrl = None if controls is None else controls[:, 0]
    reverse = engine.differentiable_step(plant, ctl, state, ctl_state, monitor, times[0], first_ctrl)
    slots: list[torch.Tensor] = []  # the configuration's dual tensors (tangents to carry) or, reverse, grad ones
    try:
        key = aot.fingerprint(plant, ctl, state, ctl_state, monitor, fields, controls, slots, reverse=reverse)
        forward_mode = not reverse and aot.is_forward_mode(slots, state, ctl_state, monitor)
        if (forward_mode or reverse) and controls is not None:
            raise AotUnavailable(f"{'forward-mode (dual)' if forward_mode else 'differentiable'} rollouts are built "
                                 "for closed loops only")
        if reverse:
            aot_vjp.check_slots(ctl, slots)
            step = aot_vjp.find_builds(key, state, ctl_state, monitor, len(slots), plant.device)
        else:
            step = aot.find_build(key, ctl_state, controls is not None, plant.device)
        if step is None and not build:
            raise AotBuildMissing(f"no stored build of this configuration in {aot.aot_dir()} (aot_build=False)")
        if step is None:
            _announce_once(("aot", key), "aot", ctl, state.q.shape[0], plant.dtype, reverse, times.shape[0],
                           forward_mode)
            if reverse:
                step = aot_vjp.build(key, plant, ctl, state, ctl_state, monitor, times, fields, slots)
            elif forward_mode:
                step = aot_jvp.build(key, plant, ctl, state, ctl_state, monitor, times, fields, slots)
            else:
                step = aot.build(key, plant, ctl, state, ctl_state, monitor, times, controls, fields)
    except AotUnavailable as exc:
        if not fallback:
            raise
        warnings.warn(f"compile='aot': {exc}; running eagerly", AotFallbackWarning, stacklevel=3)
        return None
    log.debug("ahead-of-time build %s", step.path)

    if reverse:  # one autograd node for the whole rollout (its backward: the adjoint build)
        with _compiled.no_cyclic_gc():
            return aot_vjp.vjp_rollout(step, plant, ctl, state, ctl_state, monitor, times, fields, slots, progress)
    with torch.no_grad(), _compiled.no_cyclic_gc():  # not torch._dynamo's settings: nothing is traced here
        if forward_mode:
            return aot_jvp.jvp_rollout(step, plant, ctl, state, ctl_state, monitor, times, fields, slots, progress)
        return aot.aot_rollout(step, plant, ctl, state, ctl_state, monitor, times, controls, fields, progress)


def _run_scan(plant, ctl, state, ctl_state, monitor, times, controls, fields, checkpoint_every, progress):
    """The compiled engine: one scan per chunk (the whole rollout, or ``checkpoint_every`` steps)."""
    grad = torch.is_grad_enabled()
    fn = _compiled.compiled_scan(engine.scan_chunk, plant.dtype, grad)
    B, T = state.q.shape[0], times.shape[0]
    chunk = T if checkpoint_every is None else int(checkpoint_every)
    threads = _compiled.scan_threads(B)
    # batch size and length are dynamic; a batch of one and each thread count build their own
    _announce_once(("scan", B == 1, threads, plant.dtype, grad, fields, ctl is None), "scan", ctl, B, plant.dtype,
                   grad, chunk)
    context = lambda: _compiled.compiled_run_context(threads)  # noqa: E731
    with context():
        return engine.run_chunks(fn, plant, ctl, state, ctl_state, monitor, times, controls, fields, chunk,
                                 checkpoint_every is not None, progress, context)


log = logging.getLogger("torchelbow")
log.addHandler(logging.NullHandler())
