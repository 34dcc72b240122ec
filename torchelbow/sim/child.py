"""One function of a pickled argument run in a child Python process, beside this one (best effort).

A first run may need two ahead-of-time builds (:mod:`torchelbow.sim.aot`), each mostly one thread
(Inductor's lowering, then g++): on two cores one can be made in a child while this process makes
the other, so the run waits for about the longer build instead of both. The child is a plain
``python -c`` process with this process' import path, not ``multiprocessing``: spawning would
import the parent's ``__main__`` again, which a user's unguarded script cannot bear. It is best
effort: one that cannot start (an argument that does not pickle) is not started, one that fails is
reported at DEBUG with the tail of its error output, and the caller then does the work itself. Its
files go with it through a ``weakref.finalize``, even when nothing waits for it.
"""

from __future__ import annotations

import logging
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["ChildProcess"]

log = logging.getLogger("torchelbow")


class ChildProcess:
    """``function(argument)`` running in a child process (:meth:`start`); :meth:`wait` for it."""

    def __init__(self, proc: subprocess.Popen, folder: Path, what: str):
        self._proc = proc
        self._folder = folder
        self.what = what
        self._cleanup = weakref.finalize(self, shutil.rmtree, folder, True)

    @property
    def pid(self) -> int:
        return self._proc.pid

    @classmethod
    def start(cls, function: Callable[[Any], None], argument: Any, what: str) -> ChildProcess | None:
        """Start ``function(argument)`` (``function`` a module-level function: pickled by name) in a
        child process; ``None`` where it cannot be started (the reason logged at DEBUG). ``what``
        names the work in the log."""
        folder = Path(tempfile.mkdtemp(prefix="torchelbow-child-"))
        spec = folder / "call.pkl"
        try:
            spec.write_bytes(pickle.dumps((function, argument)))
            env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
            code = "import sys; from torchelbow.sim.child import _run; _run(sys.argv[1])"
            with open(folder / "stderr.txt", "wb") as err:
                proc = subprocess.Popen([sys.executable, "-c", code, str(spec)], stdin=subprocess.DEVNULL,
                                        stdout=subprocess.DEVNULL, stderr=err, env=env)
        except Exception as exc:  # pickling raises many types; so does starting a process
            log.debug("%s: made here, no child process (%s: %s)", what, type(exc).__name__, exc)
            shutil.rmtree(folder, ignore_errors=True)
            return None
        return cls(proc, folder, what)

    def wait(self) -> bool:
        """Wait for the child (killed if the wait is interrupted), remove its files; whether it succeeded."""
        try:
            self._proc.wait()
        except BaseException:
            self._proc.kill()
            raise
        finally:
            if self._proc.returncode not in (None, 0):
                tail = (self._folder / "stderr.txt").read_text(errors="replace")[-2000:]
                log.debug("the child making %s ended with status %s: %s", self.what, self._proc.returncode, tail)
            self._cleanup()
        return self._proc.returncode == 0

    @property
    def returncode(self) -> int | None:
        return self._proc.returncode


def _run(spec: str) -> None:
    """The child's side of :meth:`ChildProcess.start`."""
    with open(spec, "rb") as f:
        function, argument = pickle.load(f)
    function(argument)
