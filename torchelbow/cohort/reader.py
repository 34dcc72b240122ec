"""Reading a cohort dataset: pyarrow tables, and torch datasets for training.

The files need nothing from this package (pyarrow, pandas or polars read them); this module adds
checks (format, completeness, checksums) and the join of each trial row with its patient's
generating parameters (``patients.parquet`` row ``patient_id``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from torchelbow.cohort.dataset import FORMAT, MANIFEST, PATIENTS, DatasetError, sha256

__all__ = ["CohortTables", "read_manifest", "read_cohort", "CohortDataset", "CohortIterableDataset"]


@dataclass(frozen=True)
class CohortTables:
    """``patients`` (one row per patient), ``trials`` (patient × velocity) and the manifest."""

    manifest: dict
    patients: pa.Table
    trials: pa.Table


def read_manifest(root: str | Path) -> dict:
    """The manifest of the dataset in ``root`` (DatasetError if there is none or not this format)."""
    path = Path(root) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{root}: no readable cohort {MANIFEST} ({exc})") from None
    if manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: format {manifest.get('format')!r}, this reader reads {FORMAT!r}")
    return manifest


def _shard_paths(root: Path, manifest: dict, kind: str, allow_incomplete: bool, verify: bool) -> list[Path]:
    paths = []
    for s in manifest["shards"]:
        if s["status"] != "done":
            if allow_incomplete:
                continue
            raise DatasetError(f"{root}: shard {s['index']} is {s['status']}; rerun the same `torchelbow cohort` "
                               "command to complete the dataset, or pass allow_incomplete=True")
        f = s["files"].get(kind)
        if f is None:
            raise DatasetError(f"{root}: shard {s['index']} has no {kind} file (written without --{kind}?)")
        path = root / f["path"]
        if verify and sha256(path.read_bytes()) != f["sha256"]:
            raise DatasetError(f"{path}: checksum differs from {MANIFEST}; rerun the command to rewrite it")
        paths.append(path)
    return paths


def read_cohort(root: str | Path, *, allow_incomplete: bool = False, verify: bool = True) -> CohortTables:
    """All of a dataset's patients and trial rows (checksums verified unless ``verify=False``).

    Raises:
        DatasetError: no manifest, another format, an incomplete dataset (unless
            ``allow_incomplete``), a file whose checksum differs.
    """
    root = Path(root)
    manifest = read_manifest(root)
    patients = pq.read_table(root / PATIENTS)
    paths = _shard_paths(root, manifest, "trials", allow_incomplete, verify)
    trials = pa.concat_tables([pq.read_table(p) for p in paths]) if paths else None
    if trials is None:
        from torchelbow.cohort.runner import trials_schema

        trials = trials_schema().empty_table()
    return CohortTables(manifest, patients, trials)


def _numeric(table: pa.Table, name: str, where: str) -> np.ndarray:
    if name not in table.column_names:
        raise KeyError(f"column {name!r} is in neither trials nor patients ({where}); "
                       f"available: {sorted(table.column_names)}")
    col = table.column(name)
    if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type) or pa.types.is_boolean(col.type)):
        raise TypeError(f"column {name!r} is {col.type}, not numeric: it cannot be a model input or target")
    return col.to_numpy(zero_copy_only=False).astype(np.float64)


def _joined(trials: pa.Table, patients: pa.Table) -> pa.Table:
    """Each trial row with its patient's columns (patients.parquet row ``patient_id``)."""
    pid = trials.column("patient_id").to_numpy()
    extra = [c for c in patients.column_names if c not in trials.column_names]
    taken = patients.select(extra).take(pa.array(pid))
    for name in extra:
        trials = trials.append_column(name, taken.column(name))
    return trials


def _xy(table: pa.Table, inputs: Sequence[str], targets: Sequence[str], drop_missing: bool):
    x = np.stack([_numeric(table, c, "inputs") for c in inputs], axis=1) if inputs else np.zeros((table.num_rows, 0))
    y = np.stack([_numeric(table, c, "targets") for c in targets], axis=1) if targets else np.zeros((table.num_rows, 0))
    keep = np.isfinite(x).all(1) & np.isfinite(y).all(1)
    if not drop_missing and not keep.all():
        raise ValueError(f"{int((~keep).sum())} rows have NaN in the chosen columns (metrics left empty, see "
                         "metric_reason / clinical_reason); pass drop_missing=True to skip them")
    return x[keep], y[keep], keep


class CohortDataset(torch.utils.data.Dataset):
    """Map-style dataset over a cohort's trial rows: item ``i`` is ``(x, y)``, float tensors of the
    ``inputs`` and ``targets`` columns (any numeric column of ``trials`` or ``patients``, joined by
    ``patient_id``). Rows with NaN in them (metrics left empty for a reason) are dropped
    (``n_dropped``) unless ``drop_missing=False``, which raises instead. All rows are held in memory.
    """

    def __init__(self, root: str | Path, inputs: Sequence[str], targets: Sequence[str], *,
                 dtype: torch.dtype = torch.float32, drop_missing: bool = True, where=None):
        tables = read_cohort(root)
        table = _joined(tables.trials, tables.patients)
        if where is not None:  # a pyarrow compute expression, e.g. pc.field("velocity_deg_s") == 90
            table = table.filter(where)
        x, y, keep = _xy(table, inputs, targets, drop_missing)
        self.inputs, self.targets = tuple(inputs), tuple(targets)
        self.x = torch.as_tensor(x, dtype=dtype)
        self.y = torch.as_tensor(y, dtype=dtype)
        self.patient_id = torch.as_tensor(table.column("patient_id").to_numpy()[keep])
        self.n_dropped = int((~keep).sum())
        self.manifest = tables.manifest

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.x[i], self.y[i]


class CohortIterableDataset(torch.utils.data.IterableDataset):
    """Streams ``(x, y)`` shard by shard (one shard in memory per worker): for datasets larger
    than memory. Shards are split among ``DataLoader`` workers; ``shuffle`` permutes the shard
    order and the rows within each shard with ``seed`` + the epoch (:meth:`set_epoch`)."""

    def __init__(self, root: str | Path, inputs: Sequence[str], targets: Sequence[str], *,
                 dtype: torch.dtype = torch.float32, drop_missing: bool = True, shuffle: bool = False, seed: int = 0,
                 verify: bool = True):
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        self.paths = _shard_paths(self.root, self.manifest, "trials", False, verify)
        self.patients = pq.read_table(self.root / PATIENTS)
        self.inputs, self.targets = tuple(inputs), tuple(targets)
        for c in self.inputs + self.targets:  # fail now, not in a worker
            if c not in self.patients.column_names and c not in pq.read_schema(self.paths[0]).names:
                raise KeyError(f"column {c!r} is in neither trials nor patients of {self.root}")
        self.dtype, self.drop_missing, self.shuffle, self.seed, self.epoch = dtype, drop_missing, shuffle, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self.paths)) if self.shuffle else np.arange(len(self.paths))
        info = torch.utils.data.get_worker_info()
        if info is not None:
            order = order[info.id::info.num_workers]
        for k in order:
            table = _joined(pq.read_table(self.paths[k]), self.patients)
            x, y, _ = _xy(table, self.inputs, self.targets, self.drop_missing)
            rows = rng.permutation(x.shape[0]) if self.shuffle else np.arange(x.shape[0])
            xt, yt = torch.as_tensor(x, dtype=self.dtype), torch.as_tensor(y, dtype=self.dtype)
            for i in rows:
                yield xt[i], yt[i]
