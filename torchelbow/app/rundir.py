"""Output folders that hold one complete run or are clearly absent.

A command checks its ``--out`` folder before any work (:func:`check_out_dir`), writes every file
into a staging folder beside it (``.<name>.partial-<pid>``), writes ``manifest.json`` (the command,
its arguments, the files that belong to the run with their sizes) last, and only then renames the
staging folder into place (:class:`RunDir`). An interrupted or failed run removes its staging
folder and leaves ``--out`` as it was; a run killed outright leaves only the ``.partial`` folder,
whose name says what it is.

A non-empty ``--out`` is refused unless ``overwrite``; even then only a folder written by
torchelbow (one holding ``manifest.json``) is replaced, so a mistyped ``--out`` never deletes a
user's own files.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

__all__ = ["MANIFEST", "OutDirError", "check_out_dir", "RunDir"]

MANIFEST = "manifest.json"


class OutDirError(ValueError):
    """The output folder cannot take this run (exit status 2)."""


def check_out_dir(out: str | Path, *, overwrite: bool = False, option: str = "--out") -> Path:
    """Check that ``out`` can receive a run, before any work: it is a folder or does not exist,
    its nearest existing parent is a writable folder, and it is empty or (with ``overwrite``) a
    previous torchelbow run. Returns the absolute path. Raises :class:`OutDirError` naming ``option``."""
    out = Path(out).expanduser()
    if str(out).strip() == "":
        raise OutDirError(f"{option} must name a folder, got an empty string")
    out = out.absolute()
    if out.exists() and not out.is_dir():
        raise OutDirError(f"{option} {out} is an existing file, not a folder; choose a folder path")
    parent = out if out.is_dir() else out.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutDirError(f"{option} {out}: {parent} is a file, so no folder can be made below it")
    # the staging folder is made beside ``out``: its parent must take new entries
    probe_in = out.parent if out.is_dir() else parent
    if not (os.access(probe_in, os.W_OK | os.X_OK) and _can_create_in(probe_in)):
        raise OutDirError(f"{option} {out}: the folder {probe_in} is not writable")
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise OutDirError(f"{option} {out} is not writable")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MANIFEST).is_file():
            raise OutDirError(f"{option} {out} is not empty and holds no torchelbow run ({MANIFEST}); choose an "
                              "empty or new folder (--overwrite replaces only folders written by torchelbow)")
        if not overwrite:
            raise OutDirError(f"{option} {out} already holds a run ({_describe(out / MANIFEST)}); pass --overwrite "
                              "to replace it or choose another folder")
    return out


def _can_create_in(folder: Path) -> bool:
    """os.access is not the whole truth (read-only mounts, root); try to make a file."""
    try:
        fd, name = tempfile.mkstemp(prefix=".torchelbow-probe-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True


def _describe(manifest: Path) -> str:
    try:
        doc = json.loads(manifest.read_text())
        return f"'{doc.get('command', '?')}' of {doc.get('finished', '?')}"
    except (OSError, ValueError, AttributeError):
        return f"an unreadable {MANIFEST}"


class RunDir:
    """Staging folder of one run; ``with RunDir(out, info) as run:`` write into ``run.path``; on a
    normal exit the manifest is written and the folder renamed to ``out`` (replacing a previous run
    that :func:`check_out_dir` accepted); on an exception (Ctrl-C included) it is removed.

    ``final_path(name)`` is where a file will lie once the run is complete (for messages)."""

    def __init__(self, out: str | Path, info: dict[str, object]):
        self.out = Path(out).absolute()
        self.info = dict(info)
        self.path: Path | None = None

    def __enter__(self) -> RunDir:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-{os.getpid()}-", dir=self.out.parent))
        self._started = time.time()
        return self

    def final_path(self, name: str | Path) -> Path:
        return self.out / Path(name)

    def __exit__(self, exc_type, exc, tb) -> bool:
        assert self.path is not None
        if exc_type is not None:
            shutil.rmtree(self.path, ignore_errors=True)
            return False
        try:
            self._write_manifest()
            self._swap_in()
        except BaseException:
            shutil.rmtree(self.path, ignore_errors=True)
            raise
        return False

    def _write_manifest(self) -> None:
        files = sorted(p for p in self.path.rglob("*") if p.is_file())
        doc = {**self.info,
               "started": _iso(self._started), "finished": _iso(time.time()),
               "files": {str(p.relative_to(self.path)): p.stat().st_size for p in files}}
        (self.path / MANIFEST).write_text(json.dumps(doc, indent=2, default=str) + "\n")

    def _swap_in(self) -> None:
        old = None
        if self.out.exists():
            if any(self.out.iterdir()):
                old = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.old-", dir=self.out.parent))
                os.rmdir(old)
                os.replace(self.out, old)
            else:
                os.rmdir(self.out)
        os.replace(self.path, self.out)
        os.chmod(self.out, 0o777 & ~_umask())
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(t))
