"""Reference trajectories for the robot, in the clinical elbow angle (docs/physics.md §1, §4).

``theta_deg = 180 - degrees(q)``: 180° is full extension; a stretch increases ``theta``.
Every trajectory is batched: ``reference(t)`` with ``t`` (B,) seconds returns
``(theta_deg, theta_dot_deg_s)``, each (B,), and ``duration_s`` (B,) says when it ends (it holds
its last value afterwards).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np
import torch

from torchelbow.conventions import clinical_deg_to_joint_rad, joint_rad_to_clinical_deg, n_steps

from torchelbow.control.csvtable import read_numeric_columns

__all__ = [
    "Trajectory",
    "RampAndHold",
    "SmoothRampAndHold",
    "default_accel_time_s",
    "check_speed_limit",
    "MinimumJerk",
    "RecordedTrajectory",
    "RecordedTrajectories",
    "PerTrialTrajectory",
    "theta_to_q",
    "q_to_theta",
    "TrajectoryError",
]


class TrajectoryError(ValueError):
    """Bad trajectory parameters or a malformed trajectory file."""


theta_to_q = clinical_deg_to_joint_rad  # clinical angle (deg, 180 = extended) → q (rad); torchelbow.conventions
q_to_theta = joint_rad_to_clinical_deg  # q (rad) → clinical angle (deg); torchelbow.conventions


class Trajectory(Protocol):
    """``reference(t (B,)) -> (theta_deg (B,), theta_dot_deg_s (B,))``; ``duration_s(dtype, device)``
    (B,) (the last value holds afterwards); ``batch_size``. The trajectories of this module also
    report ``peak_speed_deg_s()`` (B,), the largest |theta_dot| they ask the robot to track (see
    :func:`check_speed_limit`)."""

    def reference(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...

    def duration_s(self, dtype: torch.dtype, device: torch.device | str | None) -> torch.Tensor: ...

    @property
    def batch_size(self) -> int: ...


def _sampled_peak_speed(trajectory: Trajectory, timestep: float) -> np.ndarray:
    """(B,) the largest reference speed on the step grid: |theta_dot| at the steps and the angle change
    between consecutive steps over the step."""
    duration = trajectory.duration_s(torch.float64, None)
    n = n_steps(float(duration.max()), timestep)
    t = (timestep * torch.arange(n, dtype=torch.float64)).unsqueeze(1).expand(n, trajectory.batch_size)
    theta, theta_dot = trajectory.reference(t.contiguous())
    steps = (torch.diff(theta, dim=0).abs() / timestep).amax(0) if n > 1 else torch.zeros(trajectory.batch_size)
    return torch.maximum(theta_dot.abs().amax(0), steps).numpy()


def check_speed_limit(trajectory: Trajectory, max_velocity_deg_s: float, timestep: float | None = None,
                      option: str = "StretchProtocol.max_velocity_deg_s") -> None:
    """Refuse a trajectory that asks the robot for more than ``max_velocity_deg_s`` (the protocol's
    cap on what the robot can track): ``TrajectoryError`` with the peak speed, the trial and the
    ``option`` that raises the cap. The peak is the trajectory's own ``peak_speed_deg_s()`` (this
    module's trajectories, exact), or for any other trajectory its reference sampled every
    ``timestep`` s (required then)."""
    if not (math.isfinite(max_velocity_deg_s) and max_velocity_deg_s > 0):
        raise TrajectoryError(f"{option} must be a finite speed > 0 deg/s, got {max_velocity_deg_s}")
    if isinstance(trajectory, (RampAndHold, SmoothRampAndHold, MinimumJerk, RecordedTrajectory, RecordedTrajectories)):
        peak = trajectory.peak_speed_deg_s()
    elif timestep is None:
        raise TypeError(f"check_speed_limit needs the timestep to sample a {type(trajectory).__name__}")
    else:
        peak = _sampled_peak_speed(trajectory, float(timestep))
    peak = np.asarray(peak, dtype=np.float64).reshape(-1)
    if peak.size and float(peak.max()) > max_velocity_deg_s:
        b = int(np.argmax(peak))
        where = getattr(trajectory, "source", None)
        raise TrajectoryError(f"the trajectory{f' {where}' if where else ''} asks the robot for {peak[b]:.6g} deg/s "
                              f"(trial {b}), above the cap {option}={max_velocity_deg_s:g} deg/s; raise "
                              f"{option} to allow it")


def _as_batch(x, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(x, dtype=np.float64))
    if arr.ndim != 1:
        raise TrajectoryError(f"{name} must be a scalar or a 1-D sequence, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise TrajectoryError(f"{name} must be finite, got {arr.tolist()}")
    return arr

def _check_holds(traj) -> None:
    """``hold_before_s`` / ``hold_after_s`` of a ramp-like trajectory: finite and ≥ 0."""
    for name in ("hold_before_s", "hold_after_s"):
        val = getattr(traj, name)
        if not (np.isfinite(val) and val >= 0):
            raise TrajectoryError(f"{name} must be a finite number ≥ 0 s, got {val}")


def _freeze_batch(traj, arrays) -> None:
    """Store a frozen trajectory's per-trial parameters once: ``_values`` (tuples of floats) and
    ``_tensors`` (float64, converted per call by ``_arrays``)."""
    object.__setattr__(traj, "_values", tuple(tuple(float(x) for x in a) for a in arrays))
    object.__setattr__(traj, "_tensors", tuple(torch.tensor(a, dtype=torch.float64) for a in traj._values))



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
        _check_holds(self)
        try:
            arrays = np.broadcast_arrays(s, e, v)
        except ValueError:
            raise TrajectoryError("start_deg, end_deg and velocity_deg_s must have equal lengths or be scalars") from None
        _freeze_batch(self, arrays)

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

    def peak_speed_deg_s(self) -> np.ndarray:
        return np.asarray(self._values[2], dtype=np.float64)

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


#: Default acceleration time of :class:`SmoothRampAndHold`: ``intercept + slope * velocity``. The
#: least-squares line through the raised-cosine blend durations fitted to the start and the end of
#: each shipped robot recording (assets/PROVENANCE.md; tests/test_trajectory.py refits them): 0.15 s
#: (start) / 0.18 s (end) at 10 deg/s … 0.61 / 0.62 s at 90 deg/s, fitted line 0.058 s + 0.0059 s per
#: deg/s, rounded.
DEFAULT_ACCEL_TIME_INTERCEPT_S = 0.06
DEFAULT_ACCEL_TIME_S_PER_DEG_S = 0.006


def default_accel_time_s(velocity_deg_s: float | np.ndarray) -> float | np.ndarray:
    """The acceleration (and deceleration) time of :class:`SmoothRampAndHold` when none is given:
    ``0.06 s + 0.006 s/(deg/s) × velocity`` — 0.12 s at 10 deg/s, 0.6 s at 90 deg/s, close to the
    real robot's recordings (see :data:`DEFAULT_ACCEL_TIME_INTERCEPT_S`). This is the whole blend,
    0 to full speed; its 10–90 % rise takes 0.59 of it: 0.07 / 0.21 / 0.35 s at 10 / 50 / 90 deg/s,
    the recordings' 0.09 / 0.18 / 0.35 s."""
    return DEFAULT_ACCEL_TIME_INTERCEPT_S + DEFAULT_ACCEL_TIME_S_PER_DEG_S * velocity_deg_s


@dataclass(frozen=True)
class SmoothRampAndHold:
    """Hold at ``start_deg``, accelerate to ``velocity_deg_s``, move at it, decelerate onto ``end_deg``,
    hold there: a ramp-and-hold with finite-acceleration blends, as a real robot moves
    (:class:`RampAndHold` is the instantaneous velocity step).

    Each blend is a raised cosine of duration ``T = accel_time_s``: the speed goes from 0 to
    ``V = velocity_deg_s`` as ``V (1 - cos(pi tau / T)) / 2`` (angle, velocity and acceleration
    continuous; the acceleration peaks at ``pi V / (2 T)`` mid-blend) and covers ``V T / 2`` degrees;
    the deceleration mirrors it. The move from ``start_deg`` to ``end_deg`` (distance ``D``) starts
    at ``hold_before_s`` and lasts ``D / V + T``; the plateau at exactly ``V`` lasts ``D / V - T``.

    ``accel_time_s``: seconds (> 0, at most ``D / V`` so that the full speed is reached), or ``None``
    for :func:`default_accel_time_s` of each trial's velocity (capped at ``D / V``: a stretch too
    short for the default blends is all blend, reaching ``V`` at its midpoint). ``start_deg``,
    ``end_deg``, ``velocity_deg_s`` and ``accel_time_s`` may be per-trial sequences (broadcast to
    one batch); velocities are speeds (> 0), the direction follows from start and end.
    """

    start_deg: float | tuple[float, ...]
    end_deg: float | tuple[float, ...]
    velocity_deg_s: float | tuple[float, ...]
    hold_before_s: float = 0.8
    hold_after_s: float = 0.5
    accel_time_s: float | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        v = _as_batch(self.velocity_deg_s, "velocity_deg_s")
        if np.any(v <= 0):
            raise TrajectoryError(f"velocity_deg_s must be > 0 deg/s, got {v[v <= 0].tolist()}")
        s, e = _as_batch(self.start_deg, "start_deg"), _as_batch(self.end_deg, "end_deg")
        _check_holds(self)
        try:
            s, e, v = np.broadcast_arrays(s, e, v)
        except ValueError:
            raise TrajectoryError("start_deg, end_deg and velocity_deg_s must have equal lengths or be scalars") from None
        if np.any(s == e):
            raise TrajectoryError("start_deg and end_deg must differ")
        ramp = np.abs(e - s) / v  # D / V
        if self.accel_time_s is None:
            accel = np.minimum(default_accel_time_s(v), ramp)
        else:
            accel = _as_batch(self.accel_time_s, "accel_time_s")
            if np.any(accel <= 0):
                raise TrajectoryError(f"accel_time_s must be > 0 s (RampAndHold is the instantaneous velocity step), "
                                      f"got {accel[accel <= 0].tolist()}")
            try:
                accel, ramp = np.broadcast_arrays(accel, ramp)
            except ValueError:
                raise TrajectoryError("accel_time_s must be a scalar or have the batch's length") from None
            too_long = accel > ramp * (1 + 1e-12)
            if np.any(too_long):
                b = int(np.argmax(too_long))
                raise TrajectoryError(f"accel_time_s={accel[b]:g} s is longer than the stretch allows at "
                                      f"{v[b]:g} deg/s over {abs(e[b] - s[b]):g} deg: it must lie in (0, "
                                      f"{ramp[b]:.6g}] s (distance / velocity), or be None for the default")
            accel = np.minimum(accel, ramp)
        s, e, v, accel = np.broadcast_arrays(s, e, v, accel)
        _freeze_batch(self, (s, e, v, accel))

    def _arrays(self, dtype, device):
        return tuple(x.to(dtype=dtype, device=device) for x in self._tensors)  # see RampAndHold._arrays

    @property
    def batch_size(self) -> int:
        return len(self._values[0])

    def accel_times_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """(B,) the blend duration T of each trial (the given one or the default)."""
        return self._arrays(dtype, device)[3]

    def ramp_duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """(B,) the whole move, from leaving ``start_deg`` to arriving at ``end_deg``: ``D / V + T``."""
        s, e, v, a = self._arrays(dtype, device)
        return (e - s).abs() / v + a

    def constant_velocity_s(self, dtype=torch.float64, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(start, end) times (B,) of the plateau at exactly ``velocity_deg_s``."""
        s, e, v, a = self._arrays(dtype, device)
        return self.hold_before_s + a, self.hold_before_s + (e - s).abs() / v

    def duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return self.hold_before_s + self.ramp_duration_s(dtype, device) + self.hold_after_s

    def peak_speed_deg_s(self) -> np.ndarray:
        return np.asarray(self._values[2], dtype=np.float64)

    def peak_acceleration_deg_s2(self) -> np.ndarray:
        """(B,) the largest |angular acceleration| of the reference, ``pi V / (2 T)``."""
        v, a = np.asarray(self._values[2]), np.asarray(self._values[3])
        return np.pi * v / (2 * a)

    def reference(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s, e, v, a = self._arrays(t.dtype, t.device)
        direction = torch.sign(e - s)
        distance = (e - s).abs()
        move = distance / v + a  # duration of the move
        tau = t - self.hold_before_s

        def blend(x):  # distance and speed x seconds into a blend, 0 ≤ x ≤ T
            phase = math.pi * x / a
            return 0.5 * v * (x - a / math.pi * torch.sin(phase)), 0.5 * v * (1 - torch.cos(phase))

        up_x, up_v = blend(tau.clamp(0.0, None).minimum(a))
        down_x, down_v = blend((move - tau).clamp(0.0, None).minimum(a))
        cruise = 0.5 * v * a + v * (tau - a)
        x = torch.where(tau <= 0, torch.zeros_like(cruise),
                        torch.where(tau < a, up_x,
                                    torch.where(tau <= move - a, cruise,
                                                torch.where(tau < move, distance - down_x, distance))))
        speed = torch.where((tau <= 0) | (tau >= move), torch.zeros_like(cruise),
                            torch.where(tau < a, up_v, torch.where(tau <= move - a, v, down_v)))
        return s + direction * x, direction * speed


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
        _freeze_batch(self, arrays)

    def _arrays(self, dtype, device):
        return tuple(x.to(dtype=dtype, device=device) for x in self._tensors)  # see RampAndHold._arrays

    @property
    def batch_size(self) -> int:
        return len(self._values[0])

    def duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return self.hold_before_s + self._arrays(dtype, device)[2] + self.hold_after_s

    def peak_speed_deg_s(self) -> np.ndarray:
        s, e, d = (np.asarray(x, dtype=np.float64) for x in self._values)
        return 1.875 * np.abs(e - s) / d  # a minimum-jerk move peaks at 15/8 of its mean speed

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
    (``batch`` copies). Before the first sample the first angle is held, after the last the last.
    ``source``: where the samples came from (the file, for :meth:`from_csv`), for messages and outputs."""

    time_s: tuple[float, ...]
    angle_deg: tuple[float, ...]
    batch: int = 1
    source: str | None = None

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
        """Read a CSV with header columns ``time_s`` and ``angle_deg`` (``#`` comment lines allowed; other
        columns ignored; see :func:`~torchelbow.control.csvtable.read_numeric_columns`)."""
        cols = read_numeric_columns(path, ("time_s", "angle_deg"), TrajectoryError, "trajectory file")
        times, angles = cols["time_s"].tolist(), cols["angle_deg"].tolist()
        try:
            return cls(tuple(times), tuple(angles), batch, source=str(path))
        except TrajectoryError as exc:
            raise TrajectoryError(f"{path}: {exc}") from None

    @property
    def batch_size(self) -> int:
        return self.batch

    def peak_speed_deg_s(self) -> np.ndarray:
        """The largest speed between two samples (the interpolant's slope), the same for every copy."""
        t, a = (x.numpy() for x in self._tensors)
        return np.full(self.batch, float(np.max(np.abs(np.diff(a) / np.diff(t)))))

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


class _RecordingTables(NamedTuple):
    """:class:`RecordedTrajectories`' lookup tables in one dtype/device (made once per pair)."""

    times: torch.Tensor  # (G, W) each recording's sample times, +inf past its end
    segment: torch.Tensor  # (G * W, 3) for the segment ending at flat sample j: start time, start angle, slope
    group: torch.Tensor  # (1, B) long, each trial's recording
    last_index: torch.Tensor  # (B,) long, each trial's last sample
    offset: torch.Tensor  # (B,) long, each trial's first flat sample
    first: torch.Tensor  # (B,) each trial's first sample time, s
    last: torch.Tensor  # (B,) its last sample time, s
    angle_first: torch.Tensor  # (B,) deg
    angle_last: torch.Tensor  # (B,) deg
    zero: torch.Tensor  # 0-d


class RecordedTrajectories:
    """Several recordings, trial ``b`` replaying ``recordings[assignment[b]]`` (each as
    :class:`RecordedTrajectory` would, bit for bit): ``reference(t)`` with ``t`` (..., B).

    A step's times (``t`` (B,)) are looked up in one batched call (a padded (G, N) table, one
    ``searchsorted`` for every (recording, trial) pair, then each trial's own row; one per recording
    where ``t`` is one clock expanded over the batch, as a rollout's is), so a sweep over many
    recorded velocities costs the same per step as one recording; a grid of times (``t`` (L, B),
    e.g. a whole rollout's) is searched per recording, each trial's times in its own row only. Each segment's start and
    slope are computed once (the same operations on the same samples as a lookup would do, so
    the same bits): an eager step's lookup is ~25 torch calls instead of ~55.
    """

    def __init__(self, recordings: Sequence[RecordedTrajectory], assignment: Sequence[int]):
        recordings = list(recordings)
        if not recordings or not all(isinstance(r, RecordedTrajectory) for r in recordings):
            raise TypeError("RecordedTrajectories needs a non-empty sequence of RecordedTrajectory")
        g = np.asarray(assignment, dtype=np.int64).reshape(-1)
        if g.size == 0 or g.min() < 0 or g.max() >= len(recordings):
            raise TrajectoryError(f"assignment must name a recording in [0, {len(recordings) - 1}] for each trial, "
                                  f"got {g.tolist()}")
        self.recordings = recordings
        self.assignment = tuple(int(x) for x in g)
        width = max(len(r.time_s) for r in recordings)
        times = np.full((len(recordings), width), np.inf)  # +inf pads: searchsorted never passes a row's end
        angles = np.zeros((len(recordings), width))
        for i, r in enumerate(recordings):
            n = len(r.time_s)
            times[i, :n], angles[i, :n] = r.time_s, r.angle_deg
            angles[i, n:] = r.angle_deg[-1]
        n_samples = np.array([len(r.time_s) for r in recordings])[g]
        self._width = width
        self._samples = tuple(torch.tensor(x, dtype=torch.float64) for x in (times, angles))
        self._trial = tuple(torch.tensor(x, dtype=torch.float64) for x in
                            (np.array([r.time_s[0] for r in recordings])[g],
                             np.array([r.time_s[-1] for r in recordings])[g],
                             np.array([r.angle_deg[0] for r in recordings])[g],
                             np.array([r.angle_deg[-1] for r in recordings])[g]))
        self._group = torch.tensor(g, dtype=torch.long)
        self._last_index = torch.tensor(n_samples - 1, dtype=torch.long)
        # the float64 CPU tables (the robot's clock is float64) made now, others on first use
        self._float64_cpu = self._make_tables(torch.float64, torch.device("cpu"))
        self._tables: dict[tuple[torch.dtype, torch.device], _RecordingTables] = {
            (torch.float64, torch.device("cpu")): self._float64_cpu}

    @property
    def batch_size(self) -> int:
        return len(self.assignment)

    @property
    def source(self) -> str:
        return ", ".join(str(r.source) for r in self.recordings)

    def sources(self) -> list[str | None]:
        """Each trial's recording's ``source``."""
        return [self.recordings[g].source for g in self.assignment]

    def peak_speed_deg_s(self) -> np.ndarray:
        per_recording = np.array([float(r.peak_speed_deg_s()[0]) for r in self.recordings])
        return per_recording[list(self.assignment)]

    def duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return self._trial[1].to(dtype=dtype, device=device)

    def _make_tables(self, dtype: torch.dtype, device: torch.device) -> _RecordingTables:
        # the samples in float64 first, then in dtype (as RecordedTrajectory: see RampAndHold._arrays)
        ts, ang = (x.to(dtype=dtype, device=device) for x in self._samples)
        flat_t, flat_a = ts.reshape(-1), ang.reshape(-1)
        before = (torch.arange(flat_t.shape[0], device=device) - 1).clamp(min=0)
        t0, a0 = flat_t[before], flat_a[before]
        # a row's first sample is never a segment's end (lookups clamp to index >= 1), nor a pad past the
        # last sample (clamped to last_index): their entries are unused
        slope = (flat_a - a0) / (flat_t - t0)  # as RecordedTrajectory.reference, element for element
        group = self._group.to(device)
        first, last, angle_first, angle_last = (x.to(dtype=dtype, device=device) for x in self._trial)
        return _RecordingTables(ts, torch.stack([t0, a0, slope], -1), group.unsqueeze(0), self._last_index.to(device),
                                group * self._width, first, last, angle_first, angle_last,
                                torch.zeros((), dtype=dtype, device=device))

    def _lookup_tables(self, dtype: torch.dtype, device: torch.device) -> _RecordingTables:
        """The tables in ``dtype`` on ``device``: made once per pair and kept (eager); traced code
        reads only the float64 CPU tables (moved to ``device``: exact) and makes others in the graph
        (a cache filled while tracing would be a side effect of the graph, and a guard on the cache)."""
        device = torch.device(device)
        if torch.compiler.is_compiling():
            if dtype == torch.float64:
                return self._float64_cpu if device.type == "cpu" else \
                    _RecordingTables(*(x.to(device) for x in self._float64_cpu))
            return self._make_tables(dtype, device)
        key = (dtype, device)
        tables = self._tables.get(key)
        if tables is None:
            tables = self._tables[key] = self._make_tables(dtype, device)
        return tables

    def _columns(self, device: torch.device) -> list[tuple[int, torch.Tensor]]:
        """(recording, the trial columns replaying it) for each recording some trial replays."""
        g = np.asarray(self.assignment)
        return [(int(k), torch.from_numpy(np.flatnonzero(g == k)).to(device)) for k in np.unique(g)]

    def reference(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = self.batch_size
        if t.shape[-1:] != (B,):
            raise ValueError(f"t must have shape (..., {B}) (one column per trial), got {tuple(t.shape)}")
        c = self._lookup_tables(t.dtype, t.device)
        flat = t.reshape(-1, B)  # (L, B)
        L = flat.shape[0]
        G = c.times.shape[0]
        if L == 1 and B > 1 and flat.stride(-1) == 0:  # a step on one clock (an expanded 0-d time, a layout
            # known when traced): each recording searched once, then each trial takes its own's index
            pairs = torch.searchsorted(c.times, flat[:, :1].expand(G, 1).contiguous(), right=True)
            idx = pairs.reshape(G).index_select(0, c.group[0])
            last_index, offset = c.last_index, c.offset
        elif L == 1:  # a step: every (recording, trial) pair in one call, then each trial's own row
            values = flat.reshape(1, B).expand(G, B).contiguous()
            idx = torch.searchsorted(c.times, values, right=True).gather(0, c.group).squeeze(0)
            last_index, offset = c.last_index, c.offset
        else:  # a time grid: each trial's times searched in its own recording only (the same indices)
            idx = torch.empty((L, B), dtype=torch.long, device=t.device)
            for g, cols in self._columns(t.device):
                idx[:, cols] = torch.searchsorted(c.times[g], flat.index_select(1, cols).contiguous(), right=True)
            idx = idx.reshape(L * B)
            last_index, offset = c.last_index.repeat(L), c.offset.repeat(L)
        idx = torch.minimum(idx.clamp(min=1), last_index) + offset  # into the flat table
        t0, a0, slope = c.segment[idx].reshape(L, B, 3).unbind(-1)
        inside = (flat >= c.first) & (flat <= c.last)
        theta = torch.where(flat < c.first, c.angle_first,
                            torch.where(flat > c.last, c.angle_last, a0 + slope * (flat - t0)))
        return theta.reshape(t.shape), torch.where(inside, slope, c.zero).reshape(t.shape)


class PerTrialTrajectory:
    """Several trajectories, each driving some of the batch's trials: ``groups`` of (trajectory,
    trial indices) covering ``range(batch)`` once. ``reference(t)`` with ``t`` (..., B) evaluates each
    on its trials' columns and puts them back in trial order. The :class:`RecordedTrajectory` groups
    are merged into one :class:`RecordedTrajectories` (one lookup per step for all recordings)."""

    def __init__(self, groups: Sequence[tuple[Trajectory, Sequence[int]]], batch: int):
        covered = sorted(int(b) for _, idx in groups for b in idx)
        if covered != list(range(batch)):
            raise TrajectoryError(f"the groups' trial indices must cover 0..{batch - 1} once each, got {covered}")
        recorded = [(tr, list(idx)) for tr, idx in groups if isinstance(tr, RecordedTrajectory)]
        merged: list[tuple[Trajectory, list[int]]] = [(tr, list(idx)) for tr, idx in groups
                                                       if not isinstance(tr, RecordedTrajectory)]
        if recorded:
            # the recorded trials in trial order: a batch that is all recorded then needs no gather
            pairs = sorted((b, g) for g, (_, idx) in enumerate(recorded) for b in idx)
            trials, assignment = [b for b, _ in pairs], [g for _, g in pairs]
            merged.insert(0, (RecordedTrajectories([tr for tr, _ in recorded], assignment), trials))
        self.groups = merged
        self.batch = batch
        order = [b for _, idx in merged for b in idx]
        self._index = [torch.tensor(idx, dtype=torch.long) for _, idx in merged]
        self._inverse = torch.argsort(torch.tensor(order, dtype=torch.long))
        self._in_order = len(merged) == 1 and order == list(range(batch))  # one group in trial order

    @property
    def batch_size(self) -> int:
        return self.batch

    def duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        if self._in_order:
            return self.groups[0][0].duration_s(dtype, device).expand(self.batch)
        parts = [traj.duration_s(dtype, device).expand(len(idx)) for traj, idx in self.groups]
        return torch.cat(parts).index_select(0, self._inverse.to(device=parts[0].device))

    def reference(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self._in_order:  # e.g. every trial recorded, in trial order: no gather
            theta, dot = self.groups[0][0].reference(t)
            return theta.expand(t.shape), dot.expand(t.shape)
        thetas, dots = [], []
        for (traj, _), idx in zip(self.groups, self._index):
            theta, dot = traj.reference(t.index_select(-1, idx.to(t.device)))
            thetas.append(theta.expand(*t.shape[:-1], len(idx)))
            dots.append(dot.expand(*t.shape[:-1], len(idx)))
        inv = self._inverse.to(t.device)
        return torch.cat(thetas, -1).index_select(-1, inv), torch.cat(dots, -1).index_select(-1, inv)
