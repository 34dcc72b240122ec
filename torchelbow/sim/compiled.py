"""The ``torch.compile`` machinery behind ``rollout(compile=...)``, with every switch it needs scoped.

Three compiled engines (:data:`COMPILE_MODES`):

* ``"step"`` (:func:`compiled_step`, the default of ``compile=True``): each step is one compiled
  graph, called from a Python loop. Inductor's FX-graph and AOTAutograd caches store it on disk
  (:func:`cache_dir`), so a new process loads it in seconds instead of building it again.
* ``"scan"`` (:func:`compiled_scan`): the whole rollout is one ``scan`` whose loop runs in
  generated code — faster per step, but torch 2.13 stores a compiled *scan* in neither cache, so
  each process traces and lowers it again (minutes with gradients), reusing only identical kernels' C++.
* ``"aot"`` (:mod:`torchelbow.sim.aot`): the step compiled ahead of time by AOTInductor into a
  shared library, one build per configuration (values included) and machine (about a minute),
  stored in :func:`cache_dir` and loaded by later processes in milliseconds, without
  ``torch.compile``. A configuration holding forward-mode dual tensors (a fit's parameters,
  :mod:`torchelbow.sim.aot_jvp`) is built with their tangents, the duals as the build's inputs; one
  holding tensors that require grad (autograd on), as a forward step and its adjoint step with those
  tensors as inputs (:mod:`torchelbow.sim.aot_vjp`): the rollout one autograd node.

Nothing here changes process-wide settings for longer than a compiled call: the Inductor
decompositions the scan needs are handed to this module's own Inductor backend (not written into
Inductor's global table), and the thread count, cyclic GC and dynamo settings are set by
:func:`compiled_run_context`, which restores them on exit (exceptions included).
"""

from __future__ import annotations

import contextlib
import functools
import gc
import getpass
import logging
import os
import re
import tempfile
from collections.abc import Callable, Iterator

import torch

__all__ = ["COMPILE_MODES", "compile_mode", "compiled_step", "compiled_scan", "compiled_run_context", "compiled_step_context",
           "no_cyclic_gc",
           "scan_threads", "cache_dir", "MIN_RECOMPILE_LIMIT", "MIN_BATCH_PER_THREAD"]

log = logging.getLogger("torchelbow")

#: Every (dtype, grad mode, recorded fields, controller structure) is a graph of its own (batch
#: size and length are dynamic): dynamo keeps at least this many per compiled function.
MIN_RECOMPILE_LIMIT = 64
#: trials per thread below which a compiled rollout uses fewer threads (see :func:`scan_threads`)
MIN_BATCH_PER_THREAD = 1024

#: the engines ``rollout(compile=...)`` accepts besides ``False``; ``compile=True`` is the first
COMPILE_MODES = ("step", "scan", "aot")

_COMPILED: dict[str, Callable] = {}  # one torch.compile wrapper per kind: its graphs serve every rollout


def cache_dir() -> str:
    """The folder of the on-disk compile caches (Inductor's ``TORCHINDUCTOR_CACHE_DIR``, default
    ``/tmp/torchinductor_<user>``). Set that variable before the first compiled rollout to move
    it; delete the folder to clear it (the next compiled rollout then builds again).

    Inductor's own rule, written out: importing Inductor to ask it costs ~2 s, which a rollout that
    loads an ahead-of-time build (:mod:`torchelbow.sim.aot`) would otherwise pay for this path alone.
    """
    folder = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if folder:
        return os.path.abspath(folder)
    try:
        user = getpass.getuser()
    except (KeyError, ModuleNotFoundError, OSError):
        getuid = getattr(os, "getuid", None)
        user = f"uid_{getuid()}" if callable(getuid) else "unknown_user"
    return os.path.join(tempfile.gettempdir(), "torchinductor_" + re.sub(r'[\\/:*?"<>|]', "_", user))


def _view_copy_decompositions() -> dict:
    """Inductor (torch 2.13) has no lowering for ``select_copy``/``slice_copy``, which the
    functionalised forward and backward graphs of scan's autograd use for every view of a module
    buffer: each became an eager aten call in every step of the generated loop. Decompose them,
    as Inductor does ``narrow_copy``, into the view and a (fusible) copy."""
    aten = torch.ops.aten

    def select_copy(x, dim, index):
        return aten.select.int(x, dim, index).clone(memory_format=torch.contiguous_format)

    def slice_copy(x, dim=0, start=None, end=None, step=1):
        return aten.slice.Tensor(x, dim, start, end, step).clone(memory_format=torch.contiguous_format)

    return {aten.select_copy.int: select_copy, aten.slice_copy.Tensor: slice_copy}


def _inductor_backend(options: dict, extra_decompositions: bool) -> Callable:
    """Inductor with ``options`` (config patches, also applied to the lazily compiled backward)
    and, if asked, Inductor's decomposition table plus :func:`_view_copy_decompositions` — passed
    to this compilation only."""
    from torch._inductor.compile_fx import compile_fx
    from torch._inductor.decomposition import select_decomp_table

    def backend(gm, example_inputs):
        decompositions = None
        if extra_decompositions:
            decompositions = dict(select_decomp_table())
            for op, fn in _view_copy_decompositions().items():
                decompositions.setdefault(op, fn)
        return compile_fx(gm, example_inputs, config_patches=options, decompositions=decompositions)

    return backend


def compile_mode(compile: bool | str) -> str | None:
    """``rollout``'s ``compile`` argument as an engine: ``None`` (eager) for ``False``, ``"step"``
    for ``True``, or one of :data:`COMPILE_MODES` by name (ValueError naming them otherwise)."""
    if compile is False or compile is None:
        return None
    if compile is True:
        return COMPILE_MODES[0]
    if isinstance(compile, str) and compile in COMPILE_MODES:
        return compile
    raise ValueError(f"compile must be False, True (= {COMPILE_MODES[0]!r}) or one of {COMPILE_MODES}, got {compile!r}")


#: Inductor options of the compiled step. Scalar C++ (Inductor's vectorised code for the float64
#: backward of the batch-first step corrupted the heap in torch 2.13, "free(): invalid next size",
#: and was 2-3x slower here) and no size asserts (dynamo's guards already check every input's sizes
#: and strides; the forward graph with gradients has ~180 inputs and outputs per step). No C++
#: wrapper: with scalar code it emitted vectorised reductions without their header for one fit's
#: graph ("'at::vec' has not been declared").
STEP_OPTIONS = {"cpp.vec_isa_ok": False, "size_asserts": False}


def compiled_step(name: str, fn: Callable) -> Callable:
    """``torch.compile`` of one step (the ``"step"`` engine, and the fallback when a controller
    cannot be traced into a scan), shared by all rollouts: new plants/controllers of the same
    structure and batch size reuse its graphs (tensors are graph inputs, not constants).

    Static shapes (one graph per batch size: a dynamic build compiled 1.6x slower, ran 1.7x slower
    per step and missed the on-disk cache) and Inductor's own decompositions only (a custom table
    makes the FX-graph cache skip the graph), so a graph built once on a machine is loaded from
    :func:`cache_dir` by every later process."""
    key = f"step-{name}"
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(fn, dynamic=False, backend=_inductor_backend(STEP_OPTIONS, False))
    return _COMPILED[key]


def _scan_options(grad: bool) -> dict:
    # vectorised C++ (the step is batch-last: one vector lane per batch element); without autograd
    # also a C++ wrapper, which runs the scan's loop without Python (~2x faster per step at small
    # batch) but compiles ~4x slower with the backward graphs, so those keep the Python wrapper
    return {"cpp.vec_isa_ok": True, "cpp_wrapper": not grad}


def compiled_scan(fn: Callable, dtype: torch.dtype, grad: bool) -> Callable:
    """``torch.compile`` of a scan over steps (``fn``), one wrapper per dtype and grad mode.

    Shapes are dynamic (batch size and number of steps are symbols of one build, with
    :func:`compiled_run_context`'s settings: Python floats stay constants, no duck sizing), so one
    build serves every batch size ≥ 2 and every rollout length; a batch of one (a size dynamo
    always specialises) gets a build of its own. Measured (2-core CPU, batch 64, 901 steps, no grad):
    the first build ~1.4× a static one, the same speed after, and a new batch size or length
    costs nothing where a static build compiled again."""
    key = f"scan-{dtype}-{'grad' if grad else 'nograd'}"
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(fn, dynamic=True, backend=_inductor_backend(_scan_options(grad), True))
    return _COMPILED[key]


def scan_threads(batch: int) -> int:
    """Threads a compiled rollout of ``batch`` trials runs on.

    The generated code's thread count is fixed when it compiles; below ~1000 trials per thread
    the OpenMP barriers between the step's loops cost more than the threads gain (perf, batch
    108 on 2 threads: 45 % of the time in libgomp's barrier wait; 1 thread 71 vs 83 µs/step at
    batch 108, 183 vs 217 at 512, but 743 vs 592 at 2048), so small batches run on fewer threads.
    """
    return max(1, min(torch.get_num_threads(), batch // MIN_BATCH_PER_THREAD))


@contextlib.contextmanager
def no_cyclic_gc() -> Iterator[None]:
    """Cyclic GC off (restored on exit, also after an exception): compiled steps allocate their
    buffers every step, and GC passes cost ~10 % at large batch."""
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if gc_was_enabled:
            gc.enable()


@contextlib.contextmanager
def compiled_step_context() -> Iterator[None]:
    """Run compiled code without cyclic GC (compiled steps allocate their buffers every step; GC
    passes cost ~10 % at large batch) and with a recompile limit of at least
    :data:`MIN_RECOMPILE_LIMIT` (one graph per batch size and structure for the ``"step"`` engine;
    past dynamo's default of 8 it would silently run eagerly). Both restored on exit, also after an
    exception. The ``"step"`` engine's context; :func:`compiled_run_context` adds the scan's."""
    limit = max(torch._dynamo.config.recompile_limit, MIN_RECOMPILE_LIMIT)
    with no_cyclic_gc(), torch._dynamo.config.patch(recompile_limit=limit):
        yield


@contextlib.contextmanager
def compiled_run_context(threads: int) -> Iterator[None]:
    """Run compiled rollout code (the scan) with ``threads`` torch threads, the settings of
    :func:`compiled_step_context` (no cyclic GC, a recompile limit of at least
    :data:`MIN_RECOMPILE_LIMIT`), and dynamo's ``capture_scalar_outputs`` (the scan's length),
    ``specialize_float`` (a dynamic build would otherwise turn Python float constants such as the
    timestep into float32 inputs: 1e-6 N·m off eager in float64) and no duck sizing (a batch equal
    to a static size, e.g. 3 reflex muscles, would otherwise be specialised). Every setting is
    restored on exit, also after an exception."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    before = torch.get_num_threads()
    try:
        if threads != before:
            torch.set_num_threads(threads)
        from torch.fx.experimental import _config as fx_config

        with compiled_step_context(), \
                torch._dynamo.config.patch(capture_scalar_outputs=True, specialize_float=True), \
                fx_config.patch(use_duck_shape=False):
            yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


@functools.cache
def _said_where_the_cache_is() -> bool:
    log.info("compiled rollouts are cached in %s (set TORCHINDUCTOR_CACHE_DIR to move it, delete it to clear it)",
             cache_dir())
    return True


def announce_build(engine: str, kind: str, batch: int, dtype: torch.dtype, grad: bool, steps: int,
                   forward_mode: bool = False) -> None:
    """Log (``logging.getLogger("torchelbow")``, INFO) that a compiled rollout is being built or
    loaded: ``engine`` ``"step"`` (one graph per dtype, grad mode, batch size, structure and recorded
    fields, stored in :func:`cache_dir`), ``"aot"`` (one build per configuration; ``forward_mode``: with
    forward-mode tangents) or ``"scan"`` (built in every process, then serving every
    batch size ≥ 2 and every length of that process; a batch of one builds its own)."""
    _said_where_the_cache_is()
    what = (f"{kind}, batch {batch}, {str(dtype).replace('torch.', '')}, "
            f"{'with gradients' if grad else 'forward-mode tangents' if forward_mode else 'no gradients'}, "
            f"{steps} steps")
    if engine == "step":
        log.info("building the compiled rollout step (%s), or loading it from the cache: tens of seconds the first "
                 "time on this machine (longer on a busy CPU), seconds once cached", what)
    elif engine == "aot":
        log.info("building the ahead-of-time compiled step (%s) for this configuration: about a minute, once per "
                 "configuration on this machine; later runs of it load the build in milliseconds", what)
    else:
        log.info("building the compiled rollout scan (%s): minutes with gradients, tens of seconds without, on a busy "
                 "CPU more; later rollouts of any batch size and length in this process reuse it", what)
