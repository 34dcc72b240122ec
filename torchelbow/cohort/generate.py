"""``generate``: a cohort dataset from a configuration — validate, sample, simulate, write."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from torchelbow.cohort.backends import BACKENDS, local_shards, ray_shards
from torchelbow.cohort.config import CohortConfig
from torchelbow.cohort.dataset import PATIENTS, DatasetSpec, atomic_write, pending_shards, prepare, write_manifest, write_shard
from torchelbow.cohort.sampling import shard_ranges

__all__ = ["GenerateReport", "generate", "default_shards", "PATIENTS_PER_SHARD"]

#: Default shard size: patients per shard when --shards is not given.
PATIENTS_PER_SHARD = 32


@dataclass(frozen=True)
class GenerateReport:
    """What a call did: shards written now, shards already complete, shards asked for, seconds."""

    root: Path
    written: tuple[int, ...]
    skipped: tuple[int, ...]
    wanted: tuple[int, ...]
    seconds: float


def default_shards(n: int) -> int:
    """``ceil(n / PATIENTS_PER_SHARD)``."""
    return max(1, math.ceil(n / PATIENTS_PER_SHARD))


def generate(config: CohortConfig, n: int, out: str | Path, *, shards: int | None = None, shard: int | None = None,
             timeseries: bool = False, backend: str = "local", address: str | None = None,
             device: str = "cpu", log: Callable[[str], None] | None = None,
             progress: Callable[[int, int], None] | None = None) -> GenerateReport:
    """Write (or complete) the dataset of ``n`` patients of ``config`` into ``out``.

    Args:
        shards: number of shards (default :func:`default_shards`); part of the dataset's identity.
        shard: run only this shard (0-based; an array job's task), else every incomplete one.
        timeseries: also write downsampled angle / torque / excitation series.
        backend: ``"local"`` (this process) or ``"ray"`` (a Ray task per shard, ``address`` as in
            :func:`~torchelbow.cohort.backends.ray_shards`).
        device: ``"cpu"`` or ``"cuda"`` (with ``ray``: each task asks for a GPU); part of the identity.
        log: called with one line per shard written.
        progress: ``progress(patients_done, patients_to_do)`` of this call, once before the first
            shard (0) and after each shard written.

    Everything is validated before any simulation (ValueError naming the option or field).
    """
    t0 = time.perf_counter()
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"--n (number of patients) must be an integer ≥ 1, got {n!r}")
    shards = default_shards(n) if shards is None else shards
    ranges = shard_ranges(n, shards)  # validates --shards
    if shard is not None and not (isinstance(shard, int) and 0 <= shard < shards):
        raise ValueError(f"--shard index must lie in [0, {shards - 1}] (0-based, of --shards {shards}), got {shard!r}")
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError("--address is for --backend ray")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("--backend ray needs Ray: pip install 'torchelbow[ray]'") from None
    if device not in ("cpu", "cuda"):
        raise ValueError(f"--device must be 'cpu' or 'cuda', got {device!r}")
    if device == "cuda" and backend == "local":
        import torch

        if not torch.cuda.is_available():
            raise ValueError("--device cuda: this torch has no CUDA device (torch.cuda.is_available() is False)")
    spec = DatasetSpec(config, n, shards, bool(timeseries), device)
    root = prepare(out, spec)

    from torchelbow.cohort.runner import patients_table, table_bytes

    atomic_write(root / PATIENTS, table_bytes(patients_table(config, n, shards)))
    write_manifest(root, spec)
    wanted = [shard] if shard is not None else list(range(shards))
    todo = pending_shards(root, spec, wanted)
    source = local_shards(spec, todo) if backend == "local" else ray_shards(spec, todo, address)
    written = []
    to_do = sum(ranges[i][1] - ranges[i][0] for i in todo)
    done = 0
    if progress is not None:
        progress(0, to_do)
    try:
        for index, tables, rows in source:
            write_shard(root, spec, index, tables, rows, ranges[index])
            written.append(index)
            done += ranges[index][1] - ranges[index][0]
            if progress is not None:
                progress(done, to_do)
            if log is not None:
                log(f"shard {index + 1}/{shards} written ({ranges[index][1] - ranges[index][0]} patients, {rows} "
                    f"rows; {len(written)}/{len(todo)} of this run, {time.perf_counter() - t0:.1f} s)")
    except KeyboardInterrupt:  # the manifest lists every shard finished before the interrupt
        write_manifest(root, spec)
        raise
    skipped = tuple(i for i in wanted if i not in todo)
    return GenerateReport(root, tuple(written), skipped, tuple(wanted), time.perf_counter() - t0)
