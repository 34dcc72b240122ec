"""Reference trajectories for the robot, in the clinical elbow angle (docs/physics.md §1, §4).

``theta_deg = 180 - degrees(q)``: 180° is full extension; a stretch increases ``theta``.
Every trajectory is batched: ``reference(t)`` with ``t`` (B,) seconds returns
``(theta_deg, theta_dot_deg_s)``, each (B,), and ``duration_s`` (B,) says when it ends (it holds
its last value afterwards).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

__all__ = [
    "Trajectory",
    "RampAndHold",
    "MinimumJerk",
    "RecordedTrajectory",
    "theta_to_q",
    "q_to_theta",
    "TrajectoryError",
]


class TrajectoryError(ValueError):
    """Bad trajectory parameters or a malformed trajectory file."""


def theta_to_q(theta_deg: torch.Tensor | float) -> torch.Tensor | float:
    """Clinical elbow angle (deg, 180 = extended) → joint angle q (rad, 0 = extended)."""
    if isinstance(theta_deg, torch.Tensor):
        return torch.deg2rad(180.0 - theta_deg)
    return math.radians(180.0 - theta_deg)


def q_to_theta(q: torch.Tensor | float) -> torch.Tensor | float:
    """Joint angle q (rad) → clinical elbow angle (deg)."""
    if isinstance(q, torch.Tensor):
        return 180.0 - torch.rad2deg(q)
    return 180.0 - math.degrees(q)


class Trajectory(Protocol):
    def reference(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...

    def duration_s(self, dtype: torch.dtype, device: torch.device | str | None) -> torch.Tensor: ...

    @property
    def batch_size(self) -> int: ...


def _as_batch(x, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(x, dtype=np.float64))
    if arr.ndim != 1:
        raise TrajectoryError(f"{name} must be a scalar or a 1-D sequence, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise TrajectoryError(f"{name} must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class RampAndHold:
    """Hold at ``start_deg``, move at constant ``velocity_deg_s`` to ``end_deg``, hold there.

    All fields may be scalars or per-trial sequences (broadcast to one batch). Velocities are
    speeds (> 0); the direction follows from start and end.
    """

    start_deg: float | tuple[float, ...]
    end_deg: float | tuple[float, ...]
    velocity_deg_s: float | tuple[float, ...]
    hold_before_s: float = 0.8
    hold_after_s: float = 0.5

    def __post_init__(self) -> None:
        v = _as_batch(self.velocity_deg_s, "velocity_deg_s")
        if np.any(v <= 0):
            raise TrajectoryError(f"velocity_deg_s must be > 0 deg/s, got {v[v <= 0].tolist()}")
        s, e = _as_batch(self.start_deg, "start_deg"), _as_batch(self.end_deg, "end_deg")
        if np.any(s == e):
            raise TrajectoryError("start_deg and end_deg must differ")
        for name in ("hold_before_s", "hold_after_s"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val >= 0):
                raise TrajectoryError(f"{name} must be a finite number ≥ 0 s, got {val}")
        try:
            arrays = np.broadcast_arrays(s, e, v)
        except ValueError:
            raise TrajectoryError("start_deg, end_deg and velocity_deg_s must have equal lengths or be scalars") from None
        object.__setattr__(self, "_values", tuple(tuple(float(x) for x in a) for a in arrays))
        object.__setattr__(self, "_tensors", tuple(torch.tensor(a, dtype=torch.float64) for a in self._values))

    def _arrays(self, dtype, device):
        # float64 tensors made once and converted: no tensor built from Python floats in every step
        # (eager: ~1.5 ms per step at batch 4096), and graph inputs rather than constants for
        # torch.compile (torch 2.13's Inductor leaves large constants of a scan body unmaterialised)
        return tuple(x.to(dtype=dtype, device=device) for x in self._tensors)

    @property
    def batch_size(self) -> int:
        return len(self._values[0])

    def ramp_duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        s, e, v = self._arrays(dtype, device)
        return (e - s).abs() / v

    def duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return self.hold_before_s + self.ramp_duration_s(dtype, device) + self.hold_after_s

    def reference(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s, e, v = self._arrays(t.dtype, t.device)
        direction = torch.sign(e - s)
        tr = (t - self.hold_before_s).clamp(min=0.0)
        ramp_end = (e - s).abs() / v
        moving = (t >= self.hold_before_s) & (tr < ramp_end)
        theta = torch.where(tr < ramp_end, s + direction * v * tr, e)
        theta_dot = torch.where(moving, direction * v, torch.zeros_like(v))
        return theta, theta_dot


@dataclass(frozen=True)
class MinimumJerk:
    """Minimum-jerk move from ``start_deg`` to ``end_deg`` in ``move_duration_s``, with holds."""

    start_deg: float | tuple[float, ...]
    end_deg: float | tuple[float, ...]
    move_duration_s: float | tuple[float, ...]
    hold_before_s: float = 0.8
    hold_after_s: float = 0.5

    def __post_init__(self) -> None:
        d = _as_batch(self.move_duration_s, "move_duration_s")
        if np.any(d <= 0):
            raise TrajectoryError(f"move_duration_s must be > 0 s, got {d[d <= 0].tolist()}")
        try:
            arrays = np.broadcast_arrays(_as_batch(self.start_deg, "start_deg"), _as_batch(self.end_deg, "end_deg"), d)
        except ValueError:
            raise TrajectoryError("start_deg, end_deg and move_duration_s must have equal lengths or be scalars") from None
        object.__setattr__(self, "_values", tuple(tuple(float(x) for x in a) for a in arrays))
        object.__setattr__(self, "_tensors", tuple(torch.tensor(a, dtype=torch.float64) for a in self._values))

    def _arrays(self, dtype, device):
        return tuple(x.to(dtype=dtype, device=device) for x in self._tensors)  # see RampAndHold._arrays

    @property
    def batch_size(self) -> int:
        return len(self._values[0])

    def duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return self.hold_before_s + self._arrays(dtype, device)[2] + self.hold_after_s

    def reference(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s, e, d = self._arrays(t.dtype, t.device)
        x = ((t - self.hold_before_s) / d).clamp(0.0, 1.0)
        shape = 10 * x**3 - 15 * x**4 + 6 * x**5
        slope = (30 * x**2 - 60 * x**3 + 30 * x**4) / d
        inside = (t > self.hold_before_s) & (t < self.hold_before_s + d)
        return s + (e - s) * shape, torch.where(inside, (e - s) * slope, torch.zeros_like(slope))


@dataclass(frozen=True)
class RecordedTrajectory:
    """Recorded ``(time_s, angle_deg)`` samples, linearly interpolated; the same for every trial
    (``batch`` copies). Before the first sample the first angle is held, after the last the last."""

    time_s: tuple[float, ...]
    angle_deg: tuple[float, ...]
    batch: int = 1

    def __post_init__(self) -> None:
        t, a = np.asarray(self.time_s, dtype=np.float64), np.asarray(self.angle_deg, dtype=np.float64)
        if t.ndim != 1 or t.shape != a.shape:
            raise TrajectoryError(f"time_s and angle_deg must be 1-D of equal length, got {t.shape} and {a.shape}")
        if t.size < 2:
            raise TrajectoryError(f"a recorded trajectory needs at least 2 samples, got {t.size}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a))):
            raise TrajectoryError("time_s and angle_deg must not contain NaN or inf")
        if np.any(np.diff(t) <= 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise TrajectoryError(f"time_s must be strictly increasing; sample {k + 1} (t={t[k + 1]}) "
                                  f"is not after sample {k} (t={t[k]})")
        if t[0] < 0:
            raise TrajectoryError(f"time_s must start at ≥ 0 s, got {t[0]}")
        if self.batch < 1:
            raise TrajectoryError(f"batch must be ≥ 1, got {self.batch}")
        object.__setattr__(self, "_tensors", (torch.tensor(t, dtype=torch.float64), torch.tensor(a, dtype=torch.float64)))

    @classmethod
    def from_csv(cls, path: str | Path, batch: int = 1) -> RecordedTrajectory:
        """Read a CSV with header columns ``time_s`` and ``angle_deg`` (``#`` comment lines allowed)."""
        path = Path(path)
        if not path.is_file():
            raise TrajectoryError(f"trajectory file not found: {path}")
        with path.open(newline="") as fh:
            rows = [line for line in fh if line.strip() and not line.lstrip().startswith("#")]
        reader = csv.DictReader(rows)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        missing = {"time_s", "angle_deg"} - set(cols)
        if missing:
            raise TrajectoryError(f"{path}: missing column(s) {sorted(missing)}; found {cols}; "
                                  "expected a header 'time_s,angle_deg'")
        times, angles = [], []
        for i, row in enumerate(reader, start=2):
            row = {k.strip(): v for k, v in row.items() if k is not None}
            try:
                times.append(float(row["time_s"]))
                angles.append(float(row["angle_deg"]))
            except (TypeError, ValueError):
                raise TrajectoryError(f"{path}: row {i} is not numeric: {row}") from None
        try:
            return cls(tuple(times), tuple(angles), batch)
        except TrajectoryError as exc:
            raise TrajectoryError(f"{path}: {exc}") from None

    @property
    def batch_size(self) -> int:
        return self.batch

    def duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return torch.full((self.batch,), float(self.time_s[-1]), dtype=dtype, device=device)

    def reference(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ts = self._tensors[0].to(dtype=t.dtype, device=t.device)  # see RampAndHold._arrays
        ang = self._tensors[1].to(dtype=t.dtype, device=t.device)
        idx = torch.searchsorted(ts, t.contiguous(), right=True).clamp(1, len(ts) - 1)
        t0, t1, a0, a1 = ts[idx - 1], ts[idx], ang[idx - 1], ang[idx]
        slope = (a1 - a0) / (t1 - t0)
        inside = (t >= ts[0]) & (t <= ts[-1])
        theta = torch.where(t < ts[0], ang[0], torch.where(t > ts[-1], ang[-1], a0 + slope * (t - t0)))
        return theta, torch.where(inside, slope, torch.zeros_like(slope))
