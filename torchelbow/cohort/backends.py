"""Where shards run: in this process (``local``) or as Ray tasks (``ray``, the optional extra).

Both yield ``(index, {kind: parquet bytes}, rows)`` as shards finish; the caller writes them
(:func:`torchelbow.cohort.dataset.write_shard`), so the Ray workers need no shared file system:
only the driver touches the output folder. Ray does the scheduling; nothing here queues or
retries work itself.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

from torchelbow.cohort.dataset import DatasetError, DatasetSpec, versions

__all__ = ["BACKENDS", "shard_bytes", "local_shards", "ray_shards"]

BACKENDS = ("local", "ray")


def shard_bytes(spec: DatasetSpec, index: int) -> tuple[int, dict[str, bytes], int, dict[str, str]]:
    """Simulate shard ``index`` and serialise its tables: ``(index, {kind: bytes}, rows, versions)``."""
    from torchelbow.cohort.runner import simulate_shard, table_bytes

    tables = simulate_shard(spec.config, spec.n, spec.shards, index, timeseries=spec.timeseries, device=spec.device)
    return index, {k: table_bytes(t) for k, t in tables.items()}, tables["trials"].num_rows, versions()


def local_shards(spec: DatasetSpec, indices: Sequence[int]) -> Iterator[tuple[int, dict[str, bytes], int]]:
    """One shard after another in this process (torch uses its intra-op threads)."""
    for i in indices:
        index, tables, rows, _ = shard_bytes(spec, i)
        yield index, tables, rows


def _ray_task(spec: DatasetSpec, index: int):
    import torch

    torch.set_num_threads(1)  # the task holds one CPU (num_cpus=1)
    return shard_bytes(spec, index)


def ray_shards(spec: DatasetSpec, indices: Sequence[int], address: str | None = None
               ) -> Iterator[tuple[int, dict[str, bytes], int]]:
    """Each shard a Ray task (one CPU each) on the cluster at ``address`` (``None``: the running
    Ray instance of this process if any, else a new local one; ``"auto"``: the cluster this
    machine belongs to; ``"ray://host:10001"``: a remote cluster via Ray Client). The workers must
    run the same torchelbow, torch, mujoco, numpy and pyarrow versions (checked per shard)."""
    try:
        import ray
    except ImportError:
        raise DatasetError("--backend ray needs Ray: pip install 'torchelbow[ray]'") from None
    started = False
    if not ray.is_initialized():
        try:
            ray.init(address=address, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise DatasetError(f"--address {address}: cannot connect to Ray ({exc})") from None
        started = True
    gpus = 1 if spec.device.startswith("cuda") else 0  # a GPU per task where the shards run on CUDA
    task = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=0)(_ray_task)
    expected = spec.identity()["versions"]
    futures = {task.remote(spec, i): i for i in indices}
    try:
        while futures:
            ready, _ = ray.wait(list(futures), num_returns=1)
            futures.pop(ready[0])
            index, tables, rows, worker_versions = ray.get(ready[0])
            if worker_versions != expected:
                diff = {k: (expected.get(k), worker_versions.get(k)) for k in expected
                        if expected.get(k) != worker_versions.get(k)}
                raise DatasetError(f"a Ray worker runs other versions than this driver {diff}: install the same "
                                   "torchelbow, torch, mujoco, numpy and pyarrow on every node")
            yield index, tables, rows
    finally:
        for f in futures:  # interrupted or failed: stop what is still running
            ray.cancel(f, force=True)
        if started:
            ray.shutdown()
