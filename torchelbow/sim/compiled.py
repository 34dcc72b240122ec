"""The ``torch.compile`` machinery behind ``rollout(compile=True)``, with every switch it needs scoped.

Nothing here changes process-wide settings for longer than a compiled call: the Inductor
decompositions the scan needs are handed to this module's own Inductor backend (not written into
Inductor's global table), and the thread count, cyclic GC and dynamo settings are set by
:func:`compiled_run_context`, which restores them on exit (exceptions included).

Inductor caches generated code on disk (:func:`cache_dir`; ``TORCHINDUCTOR_CACHE_DIR``
relocates it, deleting the folder clears it). In torch 2.13 a compiled *scan* is not stored by the
FX-graph or AOTAutograd caches, so each process traces and lowers it again, reusing only the
compiled C++ of identical kernels.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import logging
import os
from collections.abc import Callable, Iterator

import torch

__all__ = ["compiled_step", "compiled_scan", "compiled_run_context", "scan_threads", "cache_dir",
           "MIN_RECOMPILE_LIMIT", "MIN_BATCH_PER_THREAD"]

log = logging.getLogger("torchelbow")

#: Every (dtype, grad mode, recorded fields, controller structure) is a graph of its own (batch
#: size and length are dynamic): dynamo keeps at least this many per compiled function.
MIN_RECOMPILE_LIMIT = 64
#: trials per thread below which a compiled rollout uses fewer threads (see :func:`scan_threads`)
MIN_BATCH_PER_THREAD = 1024

_COMPILED: dict[str, Callable] = {}  # one torch.compile wrapper per kind: its graphs serve every rollout


def cache_dir() -> str:
    """The folder of the on-disk compile caches (Inductor's ``TORCHINDUCTOR_CACHE_DIR``, default
    ``/tmp/torchinductor_<user>``). Set that variable before the first compiled rollout to move
    it; delete the folder to clear it (the next compiled rollout then builds again)."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir as inductor_cache_dir

    return os.environ.get("TORCHINDUCTOR_CACHE_DIR") or inductor_cache_dir()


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


def compiled_step(name: str, fn: Callable) -> Callable:
    """``torch.compile`` of one step (the fallback engine when a controller cannot be traced into a
    scan), shared by all rollouts: new plants/controllers of the same structure and batch size
    reuse its graphs (tensors are graph inputs, not constants)."""
    key = f"step-{name}"
    if key not in _COMPILED:
        # Inductor's vectorised CPU code for the float64 backward of the batch-first step corrupted
        # the heap in torch 2.13 ("free(): invalid next size"); the per-step engine keeps scalar code
        _COMPILED[key] = torch.compile(fn, dynamic=False, backend=_inductor_backend({"cpp.vec_isa_ok": False}, False))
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
def compiled_run_context(threads: int) -> Iterator[None]:
    """Run compiled rollout code with ``threads`` torch threads, without cyclic GC (the generated
    loop allocates per step; GC passes cost ~10 % at large batch), with dynamo's
    ``capture_scalar_outputs`` (the scan's length), ``specialize_float`` (a dynamic build would
    otherwise turn Python float constants such as the timestep into float32 inputs: 1e-6 N·m off
    eager in float64), no duck sizing (a batch equal to a static size, e.g. 3 reflex muscles,
    would otherwise be specialised) and a recompile limit of at least :data:`MIN_RECOMPILE_LIMIT`.
    Every setting is restored on exit, also after an exception."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    before = torch.get_num_threads()
    gc_was_enabled = gc.isenabled()
    limit = max(torch._dynamo.config.recompile_limit, MIN_RECOMPILE_LIMIT)
    gc.disable()
    try:
        if threads != before:
            torch.set_num_threads(threads)
        from torch.fx.experimental import _config as fx_config

        with torch._dynamo.config.patch(capture_scalar_outputs=True, recompile_limit=limit, specialize_float=True), \
                fx_config.patch(use_duck_shape=False):
            yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
        if gc_was_enabled:
            gc.enable()


@functools.cache
def _said_where_the_cache_is() -> bool:
    log.info("compiled rollouts are cached in %s (set TORCHINDUCTOR_CACHE_DIR to move it, delete it to clear it)",
             cache_dir())
    return True


def announce_build(kind: str, batch: int, dtype: torch.dtype, grad: bool, steps: int) -> None:
    """Log (``logging.getLogger("torchelbow")``, INFO) that a compiled rollout is being built: the
    first call of a (dtype, grad mode, recorded fields, structure) in a process compiles; the build
    then serves every batch size ≥ 2 and every length of that process (a batch of one builds its own)."""
    _said_where_the_cache_is()
    log.info("building the compiled rollout (%s, batch %d, %s, %s, %d steps): tens of seconds, minutes on a busy "
             "CPU; later rollouts of any batch size and length reuse it", kind, batch,
             str(dtype).replace("torch.", ""), "with gradients" if grad else "no gradients", steps)
