"""Shared helpers of the training scripts: configs (JSON + CLI overrides, unknown fields are
errors), seeding, timing, truncated trajectories, data checks."""

from __future__ import annotations

import argparse
import json
import math
import random
import time
from collections.abc import Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchelbow.control.neural import CheckpointError, config_from_dict

__all__ = ["ConfigError", "load_config", "add_config_args", "config_to_json", "seed_everything", "Timer",
           "TruncatedTrajectory", "check_finite", "write_json"]


class ConfigError(CheckpointError):
    """A training config that cannot be used (unknown field, bad value)."""


def config_to_json(config) -> dict[str, Any]:
    def plain(v):
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v
    return {k: plain(v) for k, v in asdict(config).items()}


def load_config(cls, source: str | Path | dict | None = None, overrides: dict[str, Any] | None = None):
    """``cls`` from a JSON file or dict, then ``overrides``; unknown fields raise :class:`ConfigError`
    naming them."""
    data: dict[str, Any] = {}
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: not valid JSON ({e})") from e
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a config must be a JSON object of fields")
    elif isinstance(source, dict):
        data = dict(source)
    elif source is not None:
        raise ConfigError(f"config must be a path or a dict, got {type(source).__name__}")
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        return config_from_dict(cls, data, cls.__name__)
    except CheckpointError as e:
        raise ConfigError(str(e)) from None


def add_config_args(parser: argparse.ArgumentParser, cls) -> None:
    """One ``--field`` option per config field (comma-separated lists for tuples)."""
    for f in fields(cls):
        default = f.default
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, bool):
            parser.add_argument(flag, dest=f.name, default=None, type=_parse_bool, metavar="BOOL",
                                help=f"(default {default})")
        elif isinstance(default, tuple) or default is None and "velocities" in f.name:
            elem = str if default and isinstance(default[0], str) else float
            parser.add_argument(flag, dest=f.name, default=None, metavar="A,B,...",
                                type=lambda s, e=elem: tuple(e(x) for x in s.split(",") if x.strip()),
                                help=f"(default {','.join(map(str, default)) if default else default})")
        elif isinstance(default, (int, float, str)):
            parser.add_argument(flag, dest=f.name, default=None, type=type(default), help=f"(default {default})")


def _parse_bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {s!r}")


def seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


class Timer:
    """Wall-clock sections: ``with timer("name"): ...``; ``timer.as_dict()`` in seconds, plus the
    process CPU time (``cpu_s``: on a shared machine wall time overstates the work)."""

    def __init__(self):
        self.sections: dict[str, float] = {}
        self.start = time.perf_counter()
        self.cpu_start = time.process_time()

    def __call__(self, name: str):
        timer = self

        class _Section:
            def __enter__(self):
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                timer.sections[name] = timer.sections.get(name, 0.0) + time.perf_counter() - self.t

        return _Section()

    def as_dict(self) -> dict[str, float]:
        return {**{k: round(v, 2) for k, v in self.sections.items()},
                "total_s": round(time.perf_counter() - self.start, 2),
                "cpu_s": round(time.process_time() - self.cpu_start, 2)}


class TruncatedTrajectory:
    """A trajectory that ends (for the rollout length) at ``max_duration_s``; its reference is the
    wrapped one's, so a truncated rollout equals the first steps of the full one."""

    def __init__(self, inner, max_duration_s: float):
        if not (math.isfinite(max_duration_s) and max_duration_s > 0):
            raise ValueError(f"max_duration_s must be > 0 s, got {max_duration_s}")
        self.inner = inner
        self.max_duration_s = float(max_duration_s)

    def reference(self, t: torch.Tensor):
        return self.inner.reference(t)

    def duration_s(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return self.inner.duration_s(dtype, device).clamp(max=self.max_duration_s)

    @property
    def batch_size(self) -> int:
        return self.inner.batch_size


def check_finite(name: str, x: torch.Tensor) -> None:
    """ValueError naming ``name`` and the count/first index of NaN/inf entries."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        first = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(f"{name} contains {int(bad.sum())} NaN/inf value(s) (first at index {first})")


def write_json(path: str | Path, data: Any) -> None:
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")


def as_tuple(values: Sequence[float] | None) -> tuple[float, ...]:
    return tuple(float(v) for v in values) if values is not None else ()
