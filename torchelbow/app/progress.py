"""Progress shown on stderr (tqdm): the simulation's steps and the phases after it.

:class:`StepBar` is the rollout's ``progress(steps_done, n_steps)`` callback (see
:func:`torchelbow.sim.rollout.rollout`); :class:`PhaseBar` counts the work after the simulation
(analysis, one Parquet row group per trial, one unit per figure) under a description naming the
current phase. Both are no-ops with ``enabled=False`` (``--no-progress``).
"""

from __future__ import annotations

import sys

__all__ = ["StepBar", "PhaseBar"]


class StepBar:
    """``progress(done, total)`` callback drawing a bar (of rollout steps, or any ``unit``); use as a
    context manager."""

    def __init__(self, desc: str, *, enabled: bool = True, unit: str = "step"):
        self.desc = desc
        self.enabled = enabled
        self.unit = unit
        self._bar = None

    def _open(self, total: int | None) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=total, desc=self.desc, unit=self.unit, file=sys.stderr, mininterval=0.5,
                         leave=False, dynamic_ncols=True)

    def __call__(self, steps_done: int, n_steps: int) -> None:
        if not self.enabled:
            return
        if self._bar is None:
            self._open(int(n_steps))
        if self._bar.total != int(n_steps):
            self._bar.total = int(n_steps)
        self._bar.n = int(steps_done)
        self._bar.refresh()

    def write(self, line: str) -> None:
        """Print ``line`` on stderr above the bar (or plainly without one)."""
        if self._bar is not None:
            self._bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> StepBar:
        if self.enabled:  # shown at once: the first chunk (and a compilation) can take a while
            self._open(None)
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PhaseBar:
    """One bar over ``total`` units of post-simulation work; ``phase(name)`` renames it, ``advance(n)``
    counts units done."""

    def __init__(self, total: int, *, enabled: bool = True):
        self._bar = None
        if enabled and total > 0:
            from tqdm import tqdm

            self._bar = tqdm(total=int(total), desc="writing outputs", unit="part", file=sys.stderr,
                             mininterval=0.2, leave=False, dynamic_ncols=True)

    def phase(self, name: str) -> None:
        if self._bar is not None:
            self._bar.set_description_str(name, refresh=True)

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> PhaseBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
