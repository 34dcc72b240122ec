"""Writing a cohort dataset: folder layout, manifest, atomic shard files, resuming.

Layout of ``DIR``::

    manifest.json            what the dataset is (config and hash, n, shards, seed, versions) and,
                             per shard, its status, rows and the sha256 of each file's bytes
    patients.parquet         one row per patient: every generating parameter
    trials/shard-00000.parquet ...       one row per patient × velocity
    timeseries/shard-00000.parquet ...   (--timeseries) downsampled series of every reflex trial
    shards/shard-00000.json ...          the per-shard record the manifest is rebuilt from

A shard is complete when its record exists and every file it names has the recorded checksum;
files are written to a temporary name in the same folder and renamed (atomic on POSIX), the
record last. A rerun skips complete shards and redoes the rest, and rewrites no file whose bytes
would not change; an interrupted run loses at most the shards in flight. Several processes may
fill one folder at once (``--shard i/K`` array jobs): each writes only its shards' files and
rebuilds ``manifest.json`` under a file lock from the shard records.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import platform
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from torchelbow.cohort.config import CohortConfig

__all__ = [
    "FORMAT",
    "DatasetError",
    "DatasetSpec",
    "versions",
    "sha256",
    "atomic_write",
    "prepare",
    "shard_files",
    "shard_complete",
    "write_shard",
    "write_manifest",
    "pending_shards",
]

FORMAT = "torchelbow-cohort/1"
MANIFEST = "manifest.json"
PATIENTS = "patients.parquet"


class DatasetError(ValueError):
    """An output folder that cannot take this dataset (another config's, not a cohort, unwritable)."""


def versions() -> dict[str, str]:
    """Versions the bytes of a dataset may depend on."""
    import mujoco
    import numpy
    import pyarrow
    import torch

    import torchelbow

    return {"torchelbow": torchelbow.__version__, "torch": torch.__version__, "mujoco": mujoco.__version__,
            "numpy": numpy.__version__, "pyarrow": pyarrow.__version__, "python": platform.python_version()}


@dataclass(frozen=True)
class DatasetSpec:
    """Everything a dataset's bytes depend on; two runs may fill one folder only if these agree."""

    config: CohortConfig
    n: int
    shards: int
    timeseries: bool
    device: str = "cpu"  # the device type the shards are simulated on (results differ at round-off)

    def identity(self) -> dict:
        return {"format": FORMAT, "config_hash": self.config.hash, "n_patients": self.n, "n_shards": self.shards,
                "seed": self.config.seed, "timeseries": self.timeseries, "device": self.device,
                "versions": versions()}


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_sha256(path: Path) -> str | None:
    try:
        return sha256(path.read_bytes())
    except OSError:
        return None


def atomic_write(path: Path, data: bytes) -> bool:
    """Write ``data`` to ``path`` via a temporary file and a rename; ``False`` (nothing written)
    when ``path`` already holds exactly these bytes."""
    path = Path(path)
    try:
        if path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
            return False
    except OSError:
        pass
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return True


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()


@contextlib.contextmanager
def _lock(root: Path) -> Iterator[None]:
    with open(root / ".lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def shard_files(index: int, timeseries: bool) -> dict[str, str]:
    """Relative paths of shard ``index``'s files by kind."""
    out = {"trials": f"trials/shard-{index:05d}.parquet"}
    if timeseries:
        out["timeseries"] = f"timeseries/shard-{index:05d}.parquet"
    return out


def _record_path(root: Path, index: int) -> Path:
    return root / "shards" / f"shard-{index:05d}.json"


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} in the folder, {b!r} now")
    return out


def prepare(root: str | Path, spec: DatasetSpec) -> Path:
    """Check ``root`` can take ``spec``'s dataset (empty, absent, or the same dataset) and write its
    manifest if there is none; before any simulation.

    Raises:
        DatasetError: ``root`` is a file or unwritable, holds something that is not a cohort
            dataset, or a dataset of another configuration / n / shard count / versions (named).
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"--out {root}: exists and is not a folder")
    try:
        root.mkdir(parents=True, exist_ok=True)
        for sub in ("trials", "shards") + (("timeseries",) if spec.timeseries else ()):
            (root / sub).mkdir(exist_ok=True)
        probe = root / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise DatasetError(f"--out {root}: cannot write there ({exc.strerror or exc})") from None
    manifest = root / MANIFEST
    identity = spec.identity()
    with _lock(root):
        if manifest.is_file():
            try:
                old = json.loads(manifest.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise DatasetError(f"--out {root}: {MANIFEST} is unreadable ({exc}); delete the folder or "
                                   "choose another --out") from None
            old_identity = {k: old.get(k) for k in identity}
            if old_identity != identity:
                diff = _differences(old_identity, identity)
                if old.get("config") != spec.config.as_dict() and old_identity.get("config_hash") != identity["config_hash"]:
                    diff = [d for d in diff if not d.startswith("config_hash")]
                    diff = _differences({"config": old.get("config", {})}, {"config": spec.config.as_dict()}) + diff
                raise DatasetError(f"--out {root} holds another dataset: " + "; ".join(diff[:6])
                                   + " — choose another --out, or delete the folder to regenerate it")
        else:
            known = {MANIFEST, PATIENTS, "trials", "timeseries", "shards", ".lock"}
            other = sorted(p.name for p in root.iterdir() if p.name not in known)
            filled = [p for sub in ("trials", "timeseries", "shards") if (root / sub).is_dir()
                      for p in (root / sub).iterdir()]
            if other or filled or (root / PATIENTS).exists():
                names = other + [str(p.relative_to(root)) for p in filled][:3]
                raise DatasetError(f"--out {root} is not empty and holds no cohort {MANIFEST} "
                                   f"(found {', '.join(names[:5])}): choose an empty or new folder")
            _write_manifest_locked(root, spec)
    return root


def shard_complete(root: Path, index: int, timeseries: bool) -> bool:
    """Shard ``index`` has its record and every file with the recorded checksum."""
    try:
        record = json.loads(_record_path(root, index).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    files = record.get("files", {})
    if set(files) != set(shard_files(index, timeseries)):
        return False
    return all(_file_sha256(root / f["path"]) == f["sha256"] for f in files.values())


def _entry(index: int, patients: tuple[int, int], record: dict | None) -> dict:
    entry = {"index": index, "patients": list(patients), "status": "pending", "rows": 0, "files": {}}
    if record is not None:
        entry.update(status="done", rows=record["rows"], files=record["files"])
    return entry


def _files_present(root: Path, record: dict, index: int, timeseries: bool) -> bool:
    # cheap (sizes only): the manifest is rebuilt after every shard; checksums are verified when a
    # run decides what to redo (pending_shards) and by the reader
    files = record.get("files", {})
    if set(files) != set(shard_files(index, timeseries)):
        return False
    try:
        return all((root / f["path"]).stat().st_size == f["bytes"] for f in files.values())
    except OSError:
        return False


def pending_shards(root: Path, spec: DatasetSpec, wanted: Sequence[int]) -> list[int]:
    """The shards of ``wanted`` that are not complete."""
    return [i for i in wanted if not shard_complete(root, i, spec.timeseries)]


def write_shard(root: Path, spec: DatasetSpec, index: int, tables: dict[str, bytes], rows: int,
                patients: tuple[int, int]) -> None:
    """Write shard ``index``'s Parquet bytes atomically, then its record, then the manifest."""
    names = shard_files(index, spec.timeseries)
    if set(tables) != set(names):
        raise ValueError(f"shard {index}: expected tables {sorted(names)}, got {sorted(tables)}")
    files = {}
    for kind, rel in names.items():
        atomic_write(root / rel, tables[kind])
        files[kind] = {"path": rel, "sha256": sha256(tables[kind]), "bytes": len(tables[kind])}
    record = {"index": index, "status": "done", "rows": rows, "patients": list(patients), "files": files}
    atomic_write(_record_path(root, index), _json_bytes(record))
    with _lock(root):  # one entry of the manifest (a full rebuild reads every record: O(shards))
        try:
            manifest = json.loads((root / MANIFEST).read_text())
        except (OSError, json.JSONDecodeError):
            manifest = None
        if manifest is None or len(manifest.get("shards", ())) != spec.shards:
            _write_manifest_locked(root, spec)
            return
        manifest["shards"][index] = _entry(index, patients, record)
        manifest["complete"] = all(e["status"] == "done" for e in manifest["shards"]) and "sha256" in manifest["patients"]
        atomic_write(root / MANIFEST, _json_bytes(manifest))


def write_manifest(root: Path, spec: DatasetSpec) -> None:
    """Rebuild ``manifest.json`` from the shard records (under the folder's lock)."""
    with _lock(root):
        _write_manifest_locked(root, spec)


def _write_manifest_locked(root: Path, spec: DatasetSpec) -> None:
    from torchelbow.cohort.sampling import shard_ranges

    shards = []
    for i, (a, b) in enumerate(shard_ranges(spec.n, spec.shards)):
        try:
            record = json.loads(_record_path(root, i).read_text())
        except (OSError, json.JSONDecodeError):
            record = None
        if record is not None and not _files_present(root, record, i, spec.timeseries):
            record = None
        shards.append(_entry(i, (a, b), record))
    patients = {"path": PATIENTS}
    digest = _file_sha256(root / PATIENTS)
    patients.update(sha256=digest, rows=spec.n) if digest else patients.update(status="pending")
    manifest = {**spec.identity(), "config": spec.config.as_dict(), "patients": patients, "shards": shards,
                "complete": all(s["status"] == "done" for s in shards) and digest is not None,
                "schema": "see the README section 'Virtual-patient cohorts'"}
    atomic_write(root / MANIFEST, _json_bytes(manifest))


def run_shards(root: Path, spec: DatasetSpec, indices: Sequence[int],
               compute: Callable[[Sequence[int]], Iterator[tuple[int, dict[str, bytes], int]]]) -> list[int]:
    """Write the shards ``compute`` yields (``(index, {kind: bytes}, rows)``, in any order) as they
    come; returns the indices written."""
    from torchelbow.cohort.sampling import shard_ranges

    ranges = shard_ranges(spec.n, spec.shards)
    done = []
    for index, tables, rows in compute(indices):
        write_shard(root, spec, index, tables, rows, ranges[index])
        done.append(index)
    return done
