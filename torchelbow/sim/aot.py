"""Ahead-of-time compiled rollout steps (AOTInductor): built once per configuration and machine, loaded in milliseconds.

The ``"aot"`` engine of ``rollout(compile=...)``; this module builds rollouts without gradients
(forward-mode tangents: :mod:`torchelbow.sim.aot_jvp`; autograd: :mod:`torchelbow.sim.aot_vjp`). The rollout's step
(:func:`~torchelbow.sim.engine.kept_step`: plant, controller, monitor, recorded fields) is exported
with ``torch.export`` and compiled by AOTInductor into a shared library, packaged as
``<cache_dir()>/torchelbow-aot/<key>.pt2``. A later process finds it by the configuration's
:func:`fingerprint` and loads it with torch's C++ package loader: no ``torch.compile``, no tracing,
no Inductor import (those alone cost ~9 s per process for the ``"step"`` engine's cached graphs).
Each step is then one call into generated C++ that writes its results into its inputs (≈ 190 µs for
the benchmark's 108 trials, float64, on a slow hour of a 2-core machine, against ≈ 3.2 ms eagerly:
``python -m validate bench --only paper_sweep``).

What a build bakes in, and therefore what the key covers: every value the step reads that is not
carried from step to step — the plant's buffers and settings, the controller's parameters,
trajectories and settings (by value: tensors by their bytes) — plus the batch size, dtype,
device, recorded fields, the structure and dtypes of the carried state, the versions of torch and
the libraries the step runs, the CPU's vector ISA, the build's thread count (:func:`build_threads`) and the sources of this package's parts
that the step runs (``sim``, ``model``, ``control``, and any other part whose classes or functions the
configuration holds; an edit to the CLI or the figures keeps the builds). A configuration that differs
in any of these is another build. The carried state (plant state, controller state, monitor) and
the clock are the step's inputs.

A build is checked against the eager step before it is stored: :data:`VERIFY_STEPS` steps of the
rollout it was built for, every output compared; a build further from eager than round-off
(:data:`VERIFY_RTOL`) is refused (the rollout runs eagerly, with a warning), and the largest
difference is kept beside the package (``<key>.json``). A build that fails or is refused leaves
``<key>.refused.json`` with the reason: later rollouts of that configuration run eagerly at once (and
say why) instead of spending the build's time again; delete the file to try again. The results equal eager to round-off, not
bitwise: generated code takes its transcendental functions from other math libraries than eager
torch does (measured: ``cos`` and ``sin`` of the joint angle 1 ulp apart, a muscle force 1.5e-12 N
apart after 100 steps of the paper sweep), as with the ``"step"`` and ``"scan"`` engines.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import io
import json
import logging
import os
import pickle
import platform
import re
import tempfile
import time
import types
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import torch

from torchelbow.sim import engine
from torchelbow.sim.state import PlantState

__all__ = ["is_dual", "is_forward_mode", "AOT_FORMAT", "VERIFY_STEPS", "VERIFY_RTOL", "AOT_OPTIONS", "MIN_BATCH_PER_THREAD", "STACK_MAX_BATCH",
           "STACK_MAX_BYTES", "STACK_BYTES_PER_TRIAL", "CHUNK_STEPS", "stack_first", "stack_bytes",
           "compile_package",
           "build_threads", "AotUnavailable", "fingerprint", "aot_dir", "AotStep", "find_build", "build", "aot_rollout"]

log = logging.getLogger("torchelbow")

#: version of the package layout and key; part of every key (2: the carried state updated in place;
#: 3: a step counter, the chunk's times and the recorded rows are inputs too, written in place)
AOT_FORMAT = 3
#: steps of the rollout a build is made for that are run eagerly too and compared
VERIFY_STEPS = 100
#: the most a verified output may differ from eager, relative to the output's largest magnitude
#: (at least 1): round-off, not a miscompiled step (float64: measured 1.5e-12 N of ~1e3 N)
VERIFY_RTOL = {torch.float64: 1e-9, torch.float32: 1e-3}
#: Inductor options of a build: its defaults (vectorised C++; scalar code measured no faster, 256 vs
#: 278 µs/step at batch 144 float64, and no closer to eager), and the thread count of :func:`build_threads`
AOT_OPTIONS: dict = {}
#: trials per thread below which a build runs on fewer threads (see :func:`build_threads`)
MIN_BATCH_PER_THREAD = 128
#: trials up to which a build's intermediate buffers may be arrays on the stack of the calling thread
#: (AOTInductor's ``allow_stack_allocation``) instead of tensors allocated at every call: at a fit's
#: batch those allocations were most of a step (the benchmark's backward problem, batch 12, float64,
#: 1100 steps, side by side: forward 52–56 → 30–32 ms, forward + backward through the build pair
#: 201–223 → 119–121 ms). (The paper sweep's build, batch 144, declares none: Inductor keeps a wrapper's
#: buffers on the heap once it holds a fallback op such as ``searchsorted``; 0.95 s either way.)
STACK_MAX_BATCH = 512
#: the most stack a build's generated code may declare for those buffers (a thread's stack is
#: commonly 8 MiB); one that declares more is compiled again with its buffers allocated per call
STACK_MAX_BYTES = 1 << 20
#: stack bytes per trial a plain build's buffers take (measured 1.40–1.47 KB at batch 2 and 12, float64):
#: a batch expected above :data:`STACK_MAX_BYTES` is compiled with per-call buffers from the start
STACK_BYTES_PER_TRIAL = 2048

#: the libraries whose code a step may run, their versions part of every key
_LIBRARIES = ("torch", "numpy", "mujoco", "pytorch_kinematics")
#: modules whose classes and functions may appear in a configuration: their code is either this
#: package's (hashed into the key), a versioned library's or the standard library's; anything else
#: (a user's function) could change without changing the key, so such a configuration is not built
_KNOWN_CODE = ("torchelbow", *_LIBRARIES, "builtins", "collections", "pathlib", "math", "functools", "copyreg",
               "_codecs", "enum", "typing", "dataclasses", "operator")


class AotUnavailable(Exception):
    """This rollout cannot use an ahead-of-time build (the reason is the message)."""


class AotBuildMissing(AotUnavailable):
    """No build of this configuration is stored, and the rollout was asked not to make one."""


class _Layout(NamedTuple):
    """How a rollout's carried values become the step's flat inputs and outputs."""

    spec: Any  # the controller state's pytree spec
    tensor_at: tuple[int, ...]  # positions of its tensor leaves
    others: dict  # its non-tensor leaves (e.g. None), by position
    n_leaves: int
    open_loop: bool

    @property
    def n_carry(self) -> int:  # q, qdot, act, controller tensors, bad_time, left
        return 5 + len(self.tensor_at)


def _layout(ctl_state: Any, open_loop: bool) -> _Layout:
    from torch.utils._pytree import tree_flatten

    leaves, spec = tree_flatten(ctl_state)
    tensor_at = tuple(i for i, x in enumerate(leaves) if isinstance(x, torch.Tensor))
    others = {i: x for i, x in enumerate(leaves) if not isinstance(x, torch.Tensor)}
    return _Layout(spec, tensor_at, others, len(leaves), open_loop)


def _carry(layout: _Layout, state: PlantState, ctl_state: Any, monitor) -> list[torch.Tensor]:
    from torch.utils._pytree import tree_leaves

    leaves = tree_leaves(ctl_state)
    return [state.q, state.qdot, state.act, *[leaves[i] for i in layout.tensor_at], *monitor]


def _uncarry(layout: _Layout, carry: list[torch.Tensor]):
    from torch.utils._pytree import tree_unflatten

    n = len(layout.tensor_at)
    full = dict(layout.others)
    full.update(zip(layout.tensor_at, carry[3:3 + n]))
    ctl_state = tree_unflatten([full[i] for i in range(layout.n_leaves)], layout.spec)
    return PlantState(carry[0], carry[1], carry[2]), ctl_state, (carry[3 + n], carry[4 + n])


# ----------------------------------------------------------------------------- the key
class _FingerprintPickler(pickle.Pickler):
    """Pickles a configuration into a byte string that is the same in every process for the same
    configuration: tensors as (dtype, shape, strides, offset, device, SHA-256 of their bytes), sets
    as the sorted digests of their elements (their iteration order follows the process's string
    hashing), and only code from :data:`_KNOWN_CODE`. ``modules`` collects the modules of the classes
    and functions it meets."""

    def __init__(self, file, modules: set[str], slots: list[torch.Tensor] | None = None,
                 is_slot: Callable[[torch.Tensor], bool] | None = None):
        super().__init__(file, protocol=5)
        self.modules = modules
        # the tensors ``is_slot`` picks (default forward-mode duals: values with a tangent) met, in
        # order: a build's inputs, keyed by their layout only (see torchelbow.sim.aot_jvp and
        # aot_vjp); None: every tensor is keyed by its (primal's) bytes
        self.slots = slots
        self.is_slot = is_slot or is_dual
        # no memo: which equal values share one object (a tuple of names held by the model and the plant,
        # or copies made by torch.export) changes the memo's back-references, not the configuration
        self.fast = True

    def persistent_id(self, obj):
        if isinstance(obj, torch.Tensor):
            if self.slots is not None and self.is_slot(obj):
                at = next((i for i, y in enumerate(self.slots) if y is obj), None)
                if at is None:
                    at = len(self.slots)
                    self.slots.append(obj)
                return ("slot", at, str(obj.dtype), tuple(obj.shape), tuple(obj.stride()), obj.storage_offset(),
                        obj.device.type)
            x = obj.detach()
            data = x.cpu().contiguous()
            if data.dtype == torch.bool:
                data = data.to(torch.uint8)
            raw = data.view(-1).view(torch.uint8).numpy().tobytes() if data.numel() else b""
            return ("tensor", str(x.dtype), tuple(x.shape), tuple(x.stride()), x.storage_offset(),
                    x.device.type, hashlib.sha256(raw).hexdigest())
        if isinstance(obj, (set, frozenset)):  # the C pickler writes sets without reducer_override
            return (type(obj).__name__, tuple(sorted(_digest(x, self.modules) for x in obj)))
        return None

    def reducer_override(self, obj):
        if isinstance(obj, (type, types.FunctionType, types.BuiltinFunctionType)):
            module = getattr(obj, "__module__", None) or ""
            self.modules.add(module)
            if module.split(".")[0] not in _KNOWN_CODE:
                raise AotUnavailable(f"the configuration holds {getattr(obj, '__qualname__', obj)!r} from module "
                                     f"{module!r}, whose code is not part of the build's key")
        return NotImplemented


def is_dual(x: torch.Tensor) -> bool:
    """Whether ``x`` carries a forward-mode tangent (``torch.autograd.forward_ad``, current level)."""
    from torch.autograd import forward_ad

    return forward_ad.unpack_dual(x).tangent is not None


def is_forward_mode(slots: list[torch.Tensor], state: PlantState, ctl_state: Any, monitor) -> bool:
    """Whether a rollout carries forward-mode tangents: dual tensors in its configuration (``slots``,
    collected by :func:`fingerprint`) or in its starting carry."""
    return bool(slots) or any(isinstance(x, torch.Tensor) and is_dual(x)
                              for x in _carry(_layout(ctl_state, False), state, ctl_state, monitor))


def _digest(obj: Any, modules: set[str], slots: list[torch.Tensor] | None = None,
            is_slot: Callable[[torch.Tensor], bool] | None = None) -> str:
    """SHA-256 of ``obj`` pickled by :class:`_FingerprintPickler` (the modules of its code added to
    ``modules``; the tensors ``is_slot`` picks, default dual tensors, collected in ``slots`` when given)."""
    buf = io.BytesIO()
    _FingerprintPickler(buf, modules, slots, is_slot).dump(obj)
    return hashlib.sha256(buf.getvalue()).hexdigest()


@functools.cache
def _versions() -> tuple[tuple[str, str], ...]:
    from importlib.metadata import PackageNotFoundError, version

    def one(name: str) -> str:
        try:
            return version(name.replace("_", "-"))
        except PackageNotFoundError:
            return "absent"

    return tuple((name, one(name)) for name in _LIBRARIES)


#: the parts of this package a step always runs (the plant, its model, the controllers): their sources are
#: in every key
_STEP_PARTS = ("sim", "model", "control", "conventions")


def _part(module: str) -> str | None:
    """The part of this package (a subpackage or a top-level module) that ``module`` lies in, if any."""
    names = module.split(".")
    return names[1] if names[0] == "torchelbow" and len(names) > 1 else None


@functools.cache
def _source_digest(parts: frozenset[str]) -> str:
    """SHA-256 of the Python sources of these parts of this package (a change to them is a new key; a
    change to e.g. the CLI or the figures is not)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for part in sorted(parts):
        files = sorted((root / part).rglob("*.py")) if (root / part).is_dir() else [root / f"{part}.py"]
        for path in files:
            if path.is_file():
                h.update(str(path.relative_to(root)).encode())
                h.update(path.read_bytes())
    return h.hexdigest()


def build_threads(batch: int) -> int:
    """Threads the generated code of a ``batch``-trial build runs on (fixed when it compiles).

    At small batch Inductor runs most of the step's loops on one thread anyway, each followed by an
    OpenMP barrier that costs more than the parallel loops gain; serial code has none. Measured
    (float32, 2 cores, 400 steps of the benchmark's throughput controller): 198 µs/step on 2 threads against
    180 serially at batch 144, but 233 against 430 at batch 512.
    """
    return max(1, min(torch.get_num_threads(), batch // MIN_BATCH_PER_THREAD))


def _inductor_options(batch: int) -> dict:
    return {"cpp.threads": build_threads(batch), **AOT_OPTIONS}


def stack_first(batch: int, bytes_per_trial: int) -> bool:
    """Whether a ``batch``-trial build whose buffers take about ``bytes_per_trial`` each is compiled
    with them on the stack (:data:`STACK_MAX_BATCH`, :data:`STACK_MAX_BYTES`)."""
    return batch <= STACK_MAX_BATCH and batch * bytes_per_trial <= STACK_MAX_BYTES


#: sizes of the C++ element types of the stack buffers AOTInductor declares (``<type> <name>_storage[<n>];``)
_CPP_SIZES = {"double": 8, "float": 4, "int64_t": 8, "int32_t": 4, "int16_t": 2, "int8_t": 1, "uint8_t": 1, "bool": 1,
              "half": 2, "bfloat16": 2, "c10::Half": 2, "c10::BFloat16": 2}
_STACK_BUFFER = re.compile(r"^\s*([\w:]+) \w+_storage\[(\d+)\];", re.M)


def stack_bytes(package: Path) -> int | None:
    """Bytes of the stack buffers the generated code of ``package`` declares (0 for one whose buffers
    are all allocated per call), or ``None`` where the package holds no wrapper source to read."""
    with zipfile.ZipFile(package) as z:
        sources = [n for n in z.namelist() if n.endswith(".wrapper.cpp")]
        if not sources:
            return None
        text = "\n".join(z.read(n).decode("utf-8", "replace") for n in sources)
    return sum(int(n) * _CPP_SIZES.get(t, 8) for t, n in _STACK_BUFFER.findall(text))


@contextlib.contextmanager
def _array_ref_wrapper(wanted: bool):
    """Inductor's CPU wrapper class that can put buffers on the stack, for the duration of a build.
    Inductor registers its CPU code generators once per process, at its first compilation, and picks
    that class only if ``allow_stack_allocation`` was set then: after any other compilation (a
    ``"step"`` rollout, a build with per-call buffers) the option alone would do nothing."""
    if not wanted:
        yield
        return
    try:
        from torch._inductor.codegen import common
        from torch._inductor.codegen.cpp_wrapper_cpu_array_ref import CppWrapperCpuArrayRef

        common.init_backend_registration()
        registered = common.device_codegens["cpu"]
        swapped = dataclasses.replace(registered, cpp_wrapper_codegen=CppWrapperCpuArrayRef)
    except (ImportError, AttributeError, KeyError, TypeError) as exc:  # another torch: per-call buffers, counted
        log.debug("torchelbow: Inductor's array-ref wrapper is not available (%s)", exc)
        yield
        return
    common.device_codegens["cpu"] = swapped
    try:
        yield
    finally:
        common.device_codegens["cpu"] = registered


def compile_package(exported, package: Path, batch: int, bytes_per_trial: int) -> None:
    """AOTInductor's package of ``exported`` (a ``batch``-trial step) at ``package``, with the options of
    :func:`_inductor_options` and its buffers on the stack where :func:`stack_first` says so; compiled
    again with per-call buffers where they would exceed :data:`STACK_MAX_BYTES` (or cannot be counted)."""
    import torch._inductor  # (binds the local name torch: first, before any use)

    args, kwargs = exported.example_inputs
    on_cpu = all(x.device.type == "cpu" for x in [*args, *kwargs.values()] if isinstance(x, torch.Tensor))
    stack = on_cpu and stack_first(batch, bytes_per_trial)  # (stack buffers are a CPU build's)
    options = {**_inductor_options(batch), "aot_inductor.allow_stack_allocation": stack}
    with _array_ref_wrapper(stack):
        torch._inductor.aoti_compile_and_package(exported, package_path=str(package), inductor_configs=options)
    if stack:
        size = stack_bytes(package)
        if size is None or size > STACK_MAX_BYTES:
            log.debug("torchelbow: a %d-trial build declares %s bytes of stack buffers (at most %d): compiled again "
                      "with its buffers allocated per call", batch, size, STACK_MAX_BYTES)
            torch._inductor.aoti_compile_and_package(exported, package_path=str(package),
                                                     inductor_configs={**options,
                                                                       "aot_inductor.allow_stack_allocation": False})


def _meta(x: torch.Tensor) -> tuple:
    return str(x.dtype), tuple(x.shape), str(x.device)


def fingerprint(plant, ctl, state: PlantState, ctl_state: Any, monitor, fields: tuple[str, ...],
                controls: torch.Tensor | None, slots: list[torch.Tensor] | None = None, *,
                reverse: bool = False) -> str:
    """The key of this rollout's ahead-of-time build (hex SHA-256); see the module docstring.
    With ``slots`` (a list), the configuration's dual tensors are collected in it and keyed by
    their layout, not their values (a forward-mode build, :mod:`torchelbow.sim.aot_jvp`); with
    ``reverse`` too, its tensors that require grad instead (a build pair with gradients,
    :mod:`torchelbow.sim.aot_vjp`).

    Raises:
        AotUnavailable: the configuration cannot be pickled, or holds code from outside this
            package and its libraries (e.g. a user's drive function).
    """
    layout = _layout(ctl_state, controls is not None)
    head = {
        "format": AOT_FORMAT, "torch": torch.__version__, "libraries": _versions(),
        "machine": platform.machine(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "options": sorted(_inductor_options(state.q.shape[0]).items()), "stack": [STACK_MAX_BATCH, STACK_MAX_BYTES],
        "fields": list(fields), "carry": [_meta(x) for x in _carry(layout, state, ctl_state, monitor)],
        "ctl_state_spec": str(layout.spec), "others": repr(sorted(layout.others.items())),
        "controls": None if controls is None else _meta(controls),
    }
    modules: set[str] = set()
    try:
        body = _digest((plant, ctl), modules, slots, (lambda x: x.requires_grad) if reverse else None)
        if reverse:
            head["reverse_mode"] = len(slots or ())  # a build pair with gradients: inputs of its own
        elif slots is not None and is_forward_mode(slots, state, ctl_state, monitor):
            head["forward_mode"] = len(slots)  # a forward-mode build (its inputs differ): keyed apart from a plain one
        # the sources of the step's own parts and of every part whose code the configuration holds
        parts = frozenset(_STEP_PARTS) | {p for p in map(_part, modules) if p is not None}
        head["source"] = _source_digest(parts)
        return _digest((head, body), modules)
    except AotUnavailable:
        raise
    except (pickle.PicklingError, TypeError, AttributeError, ValueError, RecursionError) as exc:
        raise AotUnavailable(f"the configuration cannot be pickled into a key ({type(exc).__name__}: {exc})") from None


def aot_dir() -> Path:
    """Where the builds are kept: ``torchelbow-aot`` in :func:`~torchelbow.sim.compiled.cache_dir`."""
    from torchelbow.sim.compiled import cache_dir

    return Path(cache_dir()) / "torchelbow-aot"


# ----------------------------------------------------------------------------- build, load, run
#: steps per call sequence of a build: its inputs hold this many times (and controls) and recorded rows
CHUNK_STEPS = engine.DEFAULT_CHUNK_STEPS


def _inputs(carry: list[torch.Tensor], k: torch.Tensor, times: torch.Tensor, controls: torch.Tensor | None,
            outs: list[torch.Tensor]) -> list[torch.Tensor]:
    """A build's flat inputs: the carry, the step counter ``k`` (0-d long), the chunk's times
    (:data:`CHUNK_STEPS`,), its controls (CHUNK_STEPS, B, U) if open loop, and one buffer
    (CHUNK_STEPS, B, ...) per recorded field."""
    return [*carry, k, times, *([] if controls is None else [controls]), *outs]


def _split(layout: _Layout, flat) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor | None,
                                           list[torch.Tensor]]:
    """:func:`_inputs` back into ``(carry, k, times, controls, outs)``."""
    n = layout.n_carry
    carry, k, times = list(flat[:n]), flat[n], flat[n + 1]
    controls = flat[n + 2] if layout.open_loop else None
    return carry, k, times, controls, list(flat[n + 2 + layout.open_loop:])


class AotStep:
    """A loaded build: ``step(inputs)`` runs step ``k`` of a chunk on :func:`_inputs`, in place: the
    carry becomes the next step's state, row ``k`` of each recorded buffer is written and ``k``
    counts up. ``records``: each recorded field's (shape, dtype) per step."""

    def __init__(self, path: Path, layout: _Layout, device: torch.device, info: dict):
        index = -1 if device.type == "cpu" else (device.index if device.index is not None else torch.cuda.current_device())
        self._runner = torch._C._aoti.AOTIModelPackageLoader(str(path), "model", False, 1, index)
        self.layout = layout
        self.path = path
        self.info = info
        self.records = [(tuple(shape), getattr(torch, dtype.removeprefix("torch."))) for shape, dtype in
                        info.get("records", [])]

    def __call__(self, inputs: list[torch.Tensor]) -> None:
        self._runner.run(inputs)


class _StepModule(torch.nn.Module):
    """:func:`~torchelbow.sim.engine.kept_step` on the flat inputs of :func:`_inputs`, for
    ``torch.export`` (the plant a submodule: its buffers are the package's constants; the
    controller's tensors are lifted). Returns nothing: it writes its results into its inputs."""

    def __init__(self, plant, ctl, layout: _Layout, fields: tuple[str, ...]):
        super().__init__()
        self.plant = plant
        self.ctl = ctl
        self.layout = layout
        self.fields = fields

    def forward(self, *flat: torch.Tensor):
        carry, k, times, controls, outs = _split(self.layout, flat)
        at = k.reshape(1)
        t = times.index_select(0, at).reshape(())
        ctrl = None if controls is None else controls.index_select(0, at)[0]
        state, ctl_state, monitor = _uncarry(self.layout, carry)
        state, ctl_state, monitor, rec = engine.kept_step(self.plant, self.ctl, state, ctl_state, monitor, t, ctrl,
                                                          self.fields)
        # each recorded value into row k of its buffer: no output tensors to allocate every step, and no
        # stacking of rows afterwards; written before the state, since a recorded value may be an input
        for out, x in zip(outs, rec):
            out.index_copy_(0, at, x.unsqueeze(0))
        # the next state written into the inputs: the build then updates the reflex delay line's one
        # new slot in place instead of copying the whole line (17 x 3 x 3 values per trial) every step
        for old, new in zip(carry, _carry(self.layout, state, ctl_state, monitor)):
            old.copy_(new)
        k.add_(1)
        return ()


def _paths(key: str) -> tuple[Path, Path]:
    d = aot_dir()
    return d / f"{key}.pt2", d / f"{key}.json"


def _refusal_path(key: str) -> Path:
    """Where a build that failed or was refused records why (so that no later rollout tries it again)."""
    return aot_dir() / f"{key}.refused.json"


def _record_refusal(key: str, reason: str) -> None:
    path = _refusal_path(key)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"reason": reason, "torch": torch.__version__,
                                    "when": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=1))
    except OSError:  # an unwritable cache: the next rollout tries again
        pass


def find_build(key: str, ctl_state: Any, open_loop: bool, device: torch.device) -> AotStep | None:
    """The stored build of ``key`` for a rollout with this controller state, loaded (``None`` if there
    is none: the package and its verification record are written last, so a build cut short is none).

    Raises:
        AotUnavailable: an earlier build of ``key`` failed or was refused (its reason, and the file
            to delete to try again).
    """
    refusal = _refusal_path(key)
    if refusal.is_file():
        try:
            why = json.loads(refusal.read_text())
            reason, when = str(why["reason"]), str(why.get("when", "?"))
        except (OSError, ValueError, KeyError, TypeError):
            reason, when = "an earlier build failed", "?"
        raise AotUnavailable(f"{reason} (recorded {when} in {refusal}; delete that file to try the build again)")
    package, meta = _paths(key)
    if not (package.is_file() and meta.is_file()):
        return None
    try:
        info = json.loads(meta.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(info, dict) or "records" not in info:  # not a record this version writes: build again
        return None
    return AotStep(package, _layout(ctl_state, open_loop), device, info)


def _dense(x: torch.Tensor) -> torch.Tensor:
    return x if x.is_contiguous() else x.contiguous()


def _padded(x: torch.Tensor, n: int) -> torch.Tensor:
    """``x`` (T, ...) as a contiguous (n, ...) copy, its last row repeated past T (rows no step reads)."""
    out = torch.empty((n, *x.shape[1:]), dtype=x.dtype, device=x.device)
    m = min(n, x.shape[0])
    out[:m] = x[:m]
    out[m:] = x[m - 1]
    return out


def _step_inputs(times: torch.Tensor, controls: torch.Tensor | None, n: int) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The rollout's times (T,) and controls (B, T, U) as a build reads them: (n,) and (n, B, U), padded to ``n`` steps."""
    return _padded(times, n), None if controls is None else _padded(controls.movedim(1, 0), n)


def _records(plant, ctl, layout: _Layout, carry: list[torch.Tensor], times: torch.Tensor,
             controls: torch.Tensor | None, fields: tuple[str, ...]) -> list[tuple[tuple[int, ...], torch.dtype]]:
    """Each recorded field's (shape, dtype) per step: from one eager step."""
    state, ctl_state, monitor = _uncarry(layout, carry)
    with torch.no_grad():
        rec = engine.kept_step(plant, ctl, state, ctl_state, monitor, times[0],
                               None if controls is None else _dense(controls[:, 0]), fields)[3]
    return [(tuple(x.shape), x.dtype) for x in rec]


def build(key: str, plant, ctl, state: PlantState, ctl_state: Any, monitor, times: torch.Tensor,
          controls: torch.Tensor | None, fields: tuple[str, ...]) -> AotStep:
    """Export and compile this rollout's step, check it against the eager step on the first
    :data:`VERIFY_STEPS` steps, store it under ``key`` and return it loaded.

    Raises:
        AotUnavailable: the step cannot be exported or compiled, or differs from eager by more than
            round-off (the reason in the message; recorded beside the builds, so that later rollouts
            of this configuration run eagerly at once, see :func:`find_build`).
    """
    try:
        return _build(key, plant, ctl, state, ctl_state, monitor, times, controls, fields)
    except AotUnavailable as exc:
        _record_refusal(key, str(exc))
        raise


def _build(key: str, plant, ctl, state: PlantState, ctl_state: Any, monitor, times: torch.Tensor,
           controls: torch.Tensor | None, fields: tuple[str, ...]) -> AotStep:
    import torch._inductor  # (binds the local name torch: first, before any use)

    layout = _layout(ctl_state, controls is not None)
    carry = [_dense(x) for x in _carry(layout, state, ctl_state, monitor)]
    records = _records(plant, ctl, layout, carry, times, controls, fields)
    step_times, step_controls = _step_inputs(times, controls, CHUNK_STEPS)
    outs = [torch.empty((CHUNK_STEPS, *shape), dtype=dtype, device=state.q.device) for shape, dtype in records]
    example = _inputs([x.clone() for x in carry], torch.zeros((), dtype=torch.long, device=state.q.device),
                      step_times, step_controls, outs)
    module = _StepModule(plant, ctl, layout, fields)
    package, meta = _paths(key)
    package.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            exported = torch.export.export(module, tuple(example), strict=False)
            with tempfile.TemporaryDirectory(dir=package.parent) as tmp:
                tmp_package = Path(tmp) / "step.pt2"
                compile_package(exported, tmp_package, state.q.shape[0], STACK_BYTES_PER_TRIAL)
                step = AotStep(tmp_package, layout, state.q.device, {})
                info = _verify(step, plant, ctl, layout, carry, times, controls, fields)
                info["stack_bytes"] = stack_bytes(tmp_package)
                os.replace(tmp_package, package)
    except AotUnavailable:
        raise
    except Exception as exc:  # export and Inductor raise many types; the rollout falls back, saying why
        raise _compile_failure(exc, "the step") from exc
    info.update(built_s=time.perf_counter() - t0, torch=torch.__version__, batch=int(state.q.shape[0]),
                dtype=str(state.q.dtype), device=str(state.q.device), fields=list(fields),
                records=[[list(shape), str(dtype)] for shape, dtype in records],
                built=time.strftime("%Y-%m-%dT%H:%M:%S"))
    meta.write_text(json.dumps(info, indent=1))
    return AotStep(package, layout, state.q.device, info)


def _compile_failure(exc: Exception, what: str) -> AotUnavailable:
    """The :class:`AotUnavailable` of a build of ``what`` that failed with ``exc`` (its type and the
    first line of its message: tracing, export and Inductor raise many types)."""
    text = str(exc).strip()
    first = text.splitlines()[0] if text else ""
    return AotUnavailable(f"{what} could not be compiled ahead of time ({type(exc).__name__}: {first})")


def _verify(step: AotStep, plant, ctl, layout: _Layout, carry: list[torch.Tensor], times: torch.Tensor,
            controls: torch.Tensor | None, fields: tuple[str, ...]) -> dict:
    """Run the first :data:`VERIFY_STEPS` steps both ways from ``carry`` and compare every output;
    raise :class:`AotUnavailable` where one differs by more than :data:`VERIFY_RTOL`."""
    n = min(VERIFY_STEPS, CHUNK_STEPS, times.shape[0])
    rtol = VERIFY_RTOL[carry[0].dtype]
    device = carry[0].device
    records = _records(plant, ctl, layout, carry, times, controls, fields)
    outs = [torch.empty((CHUNK_STEPS, *shape), dtype=dtype, device=device) for shape, dtype in records]
    k = torch.zeros((), dtype=torch.long, device=device)
    eager, compiled = list(carry), [x.clone() for x in carry]  # the build updates its carry in place
    inputs = _inputs(compiled, k, *_step_inputs(times, controls, CHUNK_STEPS), outs)
    worst, bitwise = 0.0, True
    with torch.no_grad():
        for j in range(n):
            ctrl = None if controls is None else _dense(controls[:, j])
            state, ctl_state, monitor = _uncarry(layout, eager)
            state, ctl_state, monitor, rec = engine.kept_step(plant, ctl, state, ctl_state, monitor, times[j], ctrl,
                                                              fields)
            eager = _carry(layout, state, ctl_state, monitor)
            step(inputs)
            if int(k) != j + 1:
                raise AotUnavailable(f"the compiled step counted {int(k)} steps after {j + 1}")
            diff, same = _compare_outputs(eager + list(rec), compiled + [o[j] for o in outs], j, rtol)
            worst, bitwise = max(worst, diff), bitwise and same
    return {"bitwise": bitwise, "verified_steps": n, "max_abs_diff": worst}


def _compare_outputs(eager: list[torch.Tensor], compiled: list[torch.Tensor], step: int, rtol: float,
                    what: str = "step") -> tuple[float, bool]:
    """Step ``step``'s outputs of a build against the eager step's, pair by pair: the largest
    difference and whether all were equal bit for bit. Raises :class:`AotUnavailable` where a pair
    differs in shape or dtype, a non-floating pair differs at all, or a floating one by more than
    ``rtol`` × max(1, its largest eager magnitude) (``what`` names the build in the message)."""
    worst, bitwise = 0.0, True
    for a, b in zip(eager, compiled):
        if a.shape != b.shape or a.dtype != b.dtype:
            raise AotUnavailable(f"the compiled {what}'s outputs differ in shape/dtype from the eager step's "
                                 f"({tuple(a.shape)} {a.dtype} vs {tuple(b.shape)} {b.dtype})")
        if torch.equal(a, b):
            continue
        bitwise = False
        if not a.is_floating_point():
            raise AotUnavailable(f"the compiled {what} differs from the eager step at step {step} (a {a.dtype} output)")
        diff = float((a.double() - b.double()).abs().nan_to_num(float("inf")).max())
        scale = max(1.0, float(a.double().abs().max()))
        if not diff <= rtol * scale:
            raise AotUnavailable(f"the compiled {what} differs from the eager step by {diff:.3g} at step {step} "
                                 f"(more than round-off, {rtol:g} x {scale:.3g})")
        worst = max(worst, diff)
    return worst, bitwise


def aot_rollout(step: AotStep, plant, ctl, state: PlantState, ctl_state: Any, monitor, times: torch.Tensor,
                controls: torch.Tensor | None, fields: tuple[str, ...],
                progress: Callable[[int, int], None] | None = None):
    """All steps of ``times`` through a loaded build, :data:`CHUNK_STEPS` per chunk
    (:func:`~torchelbow.sim.engine.run_chunks`' contract: returns ``(state, ctl_state, monitor, ys)``,
    ``ys`` the recorded fields (T, B, ...); ``progress(steps_done, T)`` after each chunk).

    The build writes each step's rows straight into the rollout's record (one buffer per field,
    T rounded up to whole chunks), so nothing is allocated, stacked or concatenated per step."""
    layout = step.layout
    T = times.shape[0]
    padded = -(-T // CHUNK_STEPS) * CHUNK_STEPS
    device = state.q.device
    # the build writes each step's state into these: copies, so that the rollout's inputs are left alone
    carry = [x.clone(memory_format=torch.contiguous_format) for x in _carry(layout, state, ctl_state, monitor)]
    step_times, step_controls = _step_inputs(times, controls, padded)
    outs = [torch.empty((padded, *shape), dtype=dtype, device=device) for shape, dtype in step.records]
    k = torch.zeros((), dtype=torch.long, device=device)
    for k0 in range(0, T, CHUNK_STEPS):
        k.zero_()
        rows = slice(k0, k0 + CHUNK_STEPS)
        inputs = _inputs(carry, k, step_times[rows], None if step_controls is None else step_controls[rows],
                         [o[rows] for o in outs])
        for _ in range(min(CHUNK_STEPS, T - k0)):
            step(inputs)
        if progress is not None:
            progress(min(T, k0 + CHUNK_STEPS), T)
    state, ctl_state, monitor = _uncarry(layout, carry)
    return state, ctl_state, monitor, [o[:T] for o in outs]
