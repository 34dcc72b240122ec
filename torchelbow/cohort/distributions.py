"""Distributions of the cohort's generating parameters, and their sampling.

A distribution is written in the cohort file as a number or a string (``fixed``) or a table with a
``dist`` key; :func:`parse_distribution` turns it into one of the frozen dataclasses below, checking
that its support lies inside the parameter's physical bounds.

Sampling is by inverse CDF of one uniform stream per named parameter: the stream is seeded by
``(seed, crc32(name))`` and patient ``j`` takes its ``j``-th uniform. So a patient's value depends
only on the configuration, the seed, the parameter's name and ``j`` — not on the number of
patients, the shard count or the other parameters' distributions.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from statistics import NormalDist
from typing import Union

import numpy as np

__all__ = [
    "Bounds",
    "CohortConfigError",
    "Fixed",
    "Uniform",
    "LogUniform",
    "Normal",
    "TruncatedNormal",
    "Categorical",
    "Distribution",
    "DISTRIBUTIONS",
    "parse_distribution",
    "uniform_stream",
    "sample",
]


class CohortConfigError(ValueError):
    """A cohort configuration that cannot be run; the message names the field (``reflex.gain.low``)."""


@dataclass(frozen=True)
class Bounds:
    """The physical range of a numeric parameter: ``[low, high]`` (``low_open``: ``(low, high]``)."""

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    unit: str = ""

    def contains(self, x: float) -> bool:
        if not math.isfinite(x):
            return False
        above = x > self.low if self.low_open else x >= self.low
        return above and x <= self.high

    def describe(self) -> str:
        lo = "(" if self.low_open else "["
        hi = "]" if math.isfinite(self.high) else ")"
        unit = f" {self.unit}" if self.unit else ""
        return f"{lo}{self.low:g}, {self.high:g}{hi}{unit}"


@dataclass(frozen=True)
class Fixed:
    """Every patient gets ``value`` (a number or, for categorical parameters, a string)."""

    value: float | str

    def as_dict(self) -> dict:
        return {"dist": "fixed", "value": self.value}


@dataclass(frozen=True)
class Uniform:
    """Uniform on ``[low, high]``."""

    low: float
    high: float

    def as_dict(self) -> dict:
        return {"dist": "uniform", "low": self.low, "high": self.high}


@dataclass(frozen=True)
class LogUniform:
    """``exp(Uniform(log low, log high))``, ``0 < low ≤ high``: for scale factors."""

    low: float
    high: float

    def as_dict(self) -> dict:
        return {"dist": "log_uniform", "low": self.low, "high": self.high}


@dataclass(frozen=True)
class Normal:
    """Normal ``(mean, std)``: unbounded, so only for parameters without physical bounds."""

    mean: float
    std: float

    def as_dict(self) -> dict:
        return {"dist": "normal", "mean": self.mean, "std": self.std}


@dataclass(frozen=True)
class TruncatedNormal:
    """Normal ``(mean, std)`` restricted to ``[low, high]`` (inverse CDF, no rejection)."""

    mean: float
    std: float
    low: float
    high: float

    def as_dict(self) -> dict:
        return {"dist": "truncated_normal", "mean": self.mean, "std": self.std, "low": self.low, "high": self.high}


@dataclass(frozen=True)
class Categorical:
    """One of ``values`` with probabilities ``weights`` (normalised; default equal)."""

    values: tuple
    weights: tuple[float, ...]

    def as_dict(self) -> dict:
        return {"dist": "categorical", "values": list(self.values), "weights": list(self.weights)}


Distribution = Union[Fixed, Uniform, LogUniform, Normal, TruncatedNormal, Categorical]
DISTRIBUTIONS = ("fixed", "uniform", "log_uniform", "normal", "truncated_normal", "categorical")
_KEYS = {"fixed": ("value",), "uniform": ("low", "high"), "log_uniform": ("low", "high"), "normal": ("mean", "std"),
         "truncated_normal": ("mean", "std", "low", "high"), "categorical": ("values", "weights")}
_OPTIONAL = {"categorical": ("weights",)}


def _number(x, field: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise CohortConfigError(f"{field} must be a number, got {x!r}")
    x = float(x)
    if not math.isfinite(x):
        raise CohortConfigError(f"{field} must be finite, got {x}")
    return x


def parse_distribution(spec, field: str, *, bounds: Bounds | None = None,
                       choices: tuple[str, ...] | None = None) -> Distribution:
    """A distribution from its cohort-file form, checked against ``bounds`` (numeric parameters)
    or ``choices`` (categorical ones); errors name ``field``.

    Raises:
        CohortConfigError: unknown ``dist``, missing or unknown keys, a support outside the bounds,
            an unknown choice, bad weights.
    """
    if isinstance(spec, dict):
        spec = dict(spec)
        kind = spec.pop("dist", None)
        if kind not in DISTRIBUTIONS:
            raise CohortConfigError(f"{field}.dist must be one of {', '.join(DISTRIBUTIONS)}; got {kind!r}")
        allowed, optional = _KEYS[kind], _OPTIONAL.get(kind, ())
        unknown = sorted(set(spec) - set(allowed))
        if unknown:
            raise CohortConfigError(f"{field}: unknown key(s) {unknown} for dist={kind!r} (allowed: {list(allowed)})")
        missing = [k for k in allowed if k not in spec and k not in optional]
        if missing:
            raise CohortConfigError(f"{field}: dist={kind!r} needs {missing}")
    else:
        kind, spec = "fixed", {"value": spec}

    if choices is not None:  # a categorical parameter: string values
        if kind == "fixed":
            values, weights = (spec["value"],), (1.0,)
        elif kind == "categorical":
            values = spec["values"]
            if not isinstance(values, (list, tuple)) or not values:
                raise CohortConfigError(f"{field}.values must be a non-empty list, got {values!r}")
            values = tuple(values)
            weights = spec.get("weights")
        else:
            raise CohortConfigError(f"{field} takes one of {list(choices)} (fixed) or dist='categorical'; "
                                    f"got dist={kind!r}")
        for v in values:
            if v not in choices:
                raise CohortConfigError(f"{field}: {v!r} is not one of {list(choices)}")
        if kind == "fixed":
            return Fixed(values[0])
        return Categorical(values, _weights(weights, len(values), field))

    if bounds is None:
        raise TypeError("parse_distribution needs bounds= or choices=")

    def check_in(x: float, key: str) -> None:
        if not bounds.contains(x):
            raise CohortConfigError(f"{field}.{key} = {x:g} lies outside the physical range {bounds.describe()}")

    if kind == "fixed":
        v = _number(spec["value"], f"{field}.value" if isinstance(spec, dict) and field else field)
        if not bounds.contains(v):
            raise CohortConfigError(f"{field} = {v:g} lies outside the physical range {bounds.describe()}")
        return Fixed(v)
    if kind in ("uniform", "log_uniform", "truncated_normal"):
        low, high = _number(spec["low"], f"{field}.low"), _number(spec["high"], f"{field}.high")
        if not low <= high:
            raise CohortConfigError(f"{field}.low ({low:g}) must be ≤ {field}.high ({high:g})")
        check_in(low, "low")
        check_in(high, "high")
        if kind == "uniform":
            return Uniform(low, high)
        if kind == "log_uniform":
            if not low > 0:
                raise CohortConfigError(f"{field}.low must be > 0 for dist='log_uniform', got {low:g}")
            return LogUniform(low, high)
        mean, std = _number(spec["mean"], f"{field}.mean"), _number(spec["std"], f"{field}.std")
        if not std > 0:
            raise CohortConfigError(f"{field}.std must be > 0, got {std:g}")
        return TruncatedNormal(mean, std, low, high)
    if kind == "normal":
        mean, std = _number(spec["mean"], f"{field}.mean"), _number(spec["std"], f"{field}.std")
        if not std > 0:
            raise CohortConfigError(f"{field}.std must be > 0, got {std:g}")
        if math.isfinite(bounds.low) or math.isfinite(bounds.high):
            raise CohortConfigError(f"{field}: dist='normal' is unbounded but the parameter must lie in "
                                    f"{bounds.describe()}; use dist='truncated_normal' with low/high inside it")
        return Normal(mean, std)
    # categorical over numbers
    values = spec["values"]
    if not isinstance(values, (list, tuple)) or not values:
        raise CohortConfigError(f"{field}.values must be a non-empty list of numbers, got {values!r}")
    nums = tuple(_number(v, f"{field}.values[{i}]") for i, v in enumerate(values))
    for i, v in enumerate(nums):
        check_in(v, f"values[{i}]")
    return Categorical(nums, _weights(spec.get("weights"), len(nums), field))


def _weights(weights, n: int, field: str) -> tuple[float, ...]:
    if weights is None:
        return tuple(1.0 / n for _ in range(n))
    if not isinstance(weights, (list, tuple)) or len(weights) != n:
        raise CohortConfigError(f"{field}.weights must be a list of {n} numbers (one per value), got {weights!r}")
    w = [_number(x, f"{field}.weights[{i}]") for i, x in enumerate(weights)]
    if any(x < 0 for x in w) or sum(w) <= 0:
        raise CohortConfigError(f"{field}.weights must be ≥ 0 with a positive sum, got {w}")
    total = sum(w)
    return tuple(x / total for x in w)


def uniform_stream(seed: int, name: str, n: int) -> np.ndarray:
    """The first ``n`` uniforms in [0, 1) of parameter ``name``'s stream (PCG64 seeded by
    ``(seed, crc32(name))``; prefix-stable: the first ``k`` of ``n`` are those of ``k``)."""
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())])))
    return rng.random(n)


_STD_NORMAL = NormalDist()


def _inv_norm(u: np.ndarray) -> np.ndarray:
    # NormalDist.inv_cdf is exact to double precision on (0, 1); u = 0 (probability 2^-53) maps to the lowest value
    tiny = 2.0 ** -54
    return np.array([_STD_NORMAL.inv_cdf(min(max(float(x), tiny), 1 - tiny)) for x in u], dtype=np.float64)


def sample(dist: Distribution, u: np.ndarray) -> np.ndarray:
    """Values of ``dist`` at the uniforms ``u`` (n,) by inverse CDF: float64 (n,), or an object array of
    strings for categorical string values."""
    u = np.asarray(u, dtype=np.float64)
    if isinstance(dist, Fixed):
        return np.full(u.shape, dist.value, dtype=object if isinstance(dist.value, str) else np.float64)
    if isinstance(dist, Uniform):
        return dist.low + (dist.high - dist.low) * u
    if isinstance(dist, LogUniform):
        lo, hi = math.log(dist.low), math.log(dist.high)
        return np.exp(lo + (hi - lo) * u)
    if isinstance(dist, Normal):
        return dist.mean + dist.std * _inv_norm(u)
    if isinstance(dist, TruncatedNormal):
        a = _STD_NORMAL.cdf((dist.low - dist.mean) / dist.std)
        b = _STD_NORMAL.cdf((dist.high - dist.mean) / dist.std)
        if b - a < 1e-12:  # the window lies far in a tail: the mass sits at the nearer bound
            return np.full(u.shape, dist.low if dist.mean < dist.low else dist.high)
        x = dist.mean + dist.std * _inv_norm(a + (b - a) * u)
        return np.clip(x, dist.low, dist.high)  # round-off of the inverse CDF at the window's ends only
    if isinstance(dist, Categorical):
        edges = np.cumsum(dist.weights)
        idx = np.minimum(np.searchsorted(edges, u * edges[-1], side="right"), len(dist.values) - 1)
        values = np.array(dist.values, dtype=object if isinstance(dist.values[0], str) else np.float64)
        return values[idx]
    raise TypeError(f"not a distribution: {dist!r}")
