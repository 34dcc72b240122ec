"""Sampling a cohort's patients: every generating parameter of patients ``0 … n-1``.

Each named parameter has its own uniform stream (:func:`~torchelbow.cohort.distributions.uniform_stream`),
so patient ``j`` is the same whatever ``n`` and the shard count are, and changing one parameter's
distribution leaves the others' draws unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchelbow.cohort.config import CohortConfig
from torchelbow.cohort.distributions import Fixed, sample, uniform_stream
from torchelbow.control.reflex import ReflexParams

__all__ = ["Patients", "sample_patients", "shard_ranges", "PATIENT_FEEDBACK"]

#: The reflex feedback types, in ReflexParams order.
PATIENT_FEEDBACK = ("length", "velocity", "force")
# which feedback types each spasticity model drives with its G and λ (the paper's presets)
_MODEL_FEEDBACK = {"none": (), "length": ("length",), "velocity": ("velocity",), "force": ("force",),
                   "hybrid": ("length", "velocity")}


@dataclass(frozen=True)
class Patients:
    """Generating parameters of patients ``patient_id`` (n,), as columns.

    ``profile``, ``model``: (n,) str. ``start_deg``: (n,) clinical deg. ``gain``/``threshold``:
    dict ``"gain_length"`` … ``"threshold_force"`` → (n, R) over ``reflex_muscles``. ``delay_ms``:
    (n, R) ms, the feedback delay of each reflex muscle (equal columns unless the cohort's
    ``reflex.per_muscle_delay``), NaN = the profile's delay. ``force_scale``, ``passive_scale``:
    (n, M) over ``muscle_names``.
    """

    patient_id: np.ndarray
    profile: np.ndarray
    model: np.ndarray
    start_deg: np.ndarray
    reflex: dict[str, np.ndarray]
    delay_ms: np.ndarray
    force_scale: np.ndarray
    passive_scale: np.ndarray
    reflex_muscles: tuple[str, ...]
    muscle_names: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.patient_id.shape[0])

    def select(self, index: np.ndarray | slice) -> Patients:
        """The patients at ``index`` (rows)."""
        return Patients(self.patient_id[index], self.profile[index], self.model[index], self.start_deg[index],
                        {k: v[index] for k, v in self.reflex.items()}, self.delay_ms[index],
                        self.force_scale[index], self.passive_scale[index], self.reflex_muscles, self.muscle_names)

    def reflex_params(self, j: int) -> ReflexParams:
        """Row ``j`` as :class:`ReflexParams` ((R,) tuples; ``model`` names the spasticity model)."""
        return ReflexParams(**{k: tuple(float(x) for x in v[j]) for k, v in self.reflex.items()},
                            model=str(self.model[j]))


def shard_ranges(n: int, shards: int) -> list[tuple[int, int]]:
    """Patients ``[start, stop)`` of each of ``shards`` contiguous shards (sizes differ by ≤ 1)."""
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"--n (number of patients) must be an integer ≥ 1, got {n!r}")
    if not (isinstance(shards, int) and 1 <= shards <= n):
        raise ValueError(f"--shards must be an integer in [1, --n={n}], got {shards!r}")
    edges = [(n * i) // shards for i in range(shards + 1)]
    return [(edges[i], edges[i + 1]) for i in range(shards)]


def _draw(config: CohortConfig, name: str, dist, n: int) -> np.ndarray:
    if isinstance(dist, Fixed):  # no stream needed
        return sample(dist, np.zeros(n))
    return sample(dist, uniform_stream(config.seed, name, n))


def sample_patients(config: CohortConfig, n: int, muscle_names: tuple[str, ...]) -> Patients:
    """Patients ``0 … n-1`` of ``config`` (deterministic in ``config``, ``config.seed`` and the index)."""
    r, m, p = config.reflex, config.muscles, config.protocol
    R = len(r.muscles)
    profile = _draw(config, "protocol.profile", p.profile, n).astype(object)
    start = _draw(config, "protocol.start_deg", p.start_deg, n).astype(np.float64)
    model = _draw(config, "reflex.model", r.model, n).astype(object)

    def per_muscle(name: str, dist, shared: bool) -> np.ndarray:
        if shared:
            return np.repeat(_draw(config, name, dist, n)[:, None], R, axis=1)
        return np.stack([_draw(config, f"{name}.{mus}", dist, n) for mus in r.muscles], axis=1)

    gain = per_muscle("reflex.gain", r.gain, not r.per_muscle).astype(np.float64)
    lam = per_muscle("reflex.threshold", r.threshold, not r.per_muscle).astype(np.float64)
    reflex = {}
    for fb in PATIENT_FEEDBACK:
        on = np.array([fb in _MODEL_FEEDBACK[str(x)] for x in model], dtype=bool)[:, None]
        reflex[f"gain_{fb}"] = np.where(on, gain, 0.0)
        reflex[f"threshold_{fb}"] = np.where(on, lam, 0.0)
    if r.delay_ms == "profile":
        delay = np.full((n, R), np.nan)
    else:  # shared: the stream "reflex.delay_ms"; per muscle: "reflex.delay_ms.<muscle>" each (as G and λ)
        delay = per_muscle("reflex.delay_ms", r.delay_ms, not r.per_muscle_delay).astype(np.float64)

    force = np.ones((n, len(muscle_names)))
    passive = np.ones((n, len(muscle_names)))
    for kind, table, out in (("strength", m.strength, force), ("passive", m.passive, passive)):
        for group, dist in table.items():
            values = _draw(config, f"muscles.{kind}.{group}", dist, n).astype(np.float64)
            for mus in m.groups[group]:
                out[:, muscle_names.index(mus)] = values
    return Patients(np.arange(n, dtype=np.int64), profile, model, start, reflex, delay, force, passive,
                    tuple(r.muscles), tuple(muscle_names))
