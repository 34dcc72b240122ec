"""The cohort description: a typed, validated configuration read from TOML or JSON.

Every field is checked when the file is read, before any simulation; errors name the field as
it is written in the file (``reflex.threshold.high``) and its allowed range. The README section
"Virtual-patient cohorts" documents the format; ``assets/cohorts/default.toml`` is the default.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

from torchelbow.cohort.distributions import (
    Bounds,
    Categorical,
    CohortConfigError,
    Distribution,
    Fixed,
    LogUniform,
    TruncatedNormal,
    Uniform,
    parse_distribution,
)
from torchelbow.control.reflex import DEFAULT_REFLEX_MUSCLES, SPASTICITY_MODELS, ReflexConfig
from torchelbow.conventions import joint_rad_to_clinical_deg
from torchelbow.sim.compiled import COMPILE_MODES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the same parser, packaged for Python 3.10 (a dependency there)
    import tomli as tomllib

__all__ = [
    "CohortConfig",
    "ProtocolSpec",
    "ReflexSpec",
    "MuscleSpec",
    "SimulationSpec",
    "PROFILES",
    "DEFAULT_MUSCLE_GROUPS",
    "load_config",
    "default_config_path",
    "parse_config",
]

PROFILES = ("published", "physiological")
#: The model's muscles by function (MyoSuite names): strength and passive force are scaled per group.
DEFAULT_MUSCLE_GROUPS: dict[str, tuple[str, ...]] = {
    "flexors": ("BIClong", "BICshort", "BRA"),
    "extensors": ("TRIlong", "TRIlat", "TRImed"),
}
MAX_DELAY_MS = 1000.0 * ReflexConfig().max_delay_s  # the reflex loop's delay line (ReflexConfig.max_delay_s)
MAX_VELOCITY_DEG_S = 180.0  # StretchProtocol.max_velocity_deg_s: what the robot may be asked to track
GAIN_BOUNDS = Bounds(0.0, math.inf)
THRESHOLD_BOUNDS = Bounds(0.0, 1.0)
DELAY_BOUNDS = Bounds(0.0, MAX_DELAY_MS, unit="ms")
STRENGTH_BOUNDS = Bounds(0.0, math.inf, low_open=True)
PASSIVE_BOUNDS = Bounds(0.0, math.inf)


@dataclass(frozen=True)
class ProtocolSpec:
    """How every patient is stretched: the protocol profile (published / physiological, see
    :func:`torchelbow.cohort.runner.profile_protocol`), the start angle (clinical deg), the end
    angle and the velocities (deg/s, every patient at every one)."""

    profile: Distribution = Fixed("physiological")
    start_deg: Distribution = Fixed(80.0)
    end_deg: float = 160.0
    velocities_deg_s: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)
    hold_before_s: float | None = None  # None: the profile's
    hold_after_s: float | None = None


@dataclass(frozen=True)
class ReflexSpec:
    """The spasticity model and its gain G, threshold λ (the paper's presets: the hybrid model ties
    length and velocity) and feedback delay (``"profile"``: the profile's own, else ms). With
    ``per_muscle`` every reflex muscle draws its own G and λ; with ``per_muscle_delay`` its own
    delay from ``delay_ms`` (which must then be a distribution, not ``"profile"``)."""

    model: Distribution = Fixed("hybrid")
    gain: Distribution = Fixed(1.0)
    threshold: Distribution = Fixed(0.1)
    delay_ms: Distribution | str = "profile"
    per_muscle: bool = False
    per_muscle_delay: bool = False
    muscles: tuple[str, ...] = DEFAULT_REFLEX_MUSCLES


@dataclass(frozen=True)
class MuscleSpec:
    """Per muscle group: strength (scale of F0, > 0) and passive force (scale of F0·fpmax·FP, ≥ 0)."""

    groups: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(DEFAULT_MUSCLE_GROUPS))
    strength: dict[str, Distribution] = field(default_factory=dict)  # group -> distribution (missing: 1)
    passive: dict[str, Distribution] = field(default_factory=dict)


@dataclass(frozen=True)
class SimulationSpec:
    """Numerics: dtype, ``torch.compile`` (``compile`` of :func:`~torchelbow.sim.rollout.rollout`:
    ``false``, ``true``/``"step"``, cached on disk, or ``"scan"``, faster per step at large batch
    but built in every process; not ``"aot"``, whose builds are per parameter values: one per shard;
    changes results at round-off, so it is part of the dataset's identity), and the time-series
    sampling period (ms, a multiple of the model's 2 ms step)."""

    dtype: str = "float64"
    compile: bool | str = False
    timeseries_period_ms: float = 10.0


@dataclass(frozen=True)
class CohortConfig:
    """A virtual-patient population: what is sampled, how each patient is stretched, the seed."""

    seed: int
    name: str = ""
    description: str = ""
    protocol: ProtocolSpec = field(default_factory=ProtocolSpec)
    reflex: ReflexSpec = field(default_factory=ReflexSpec)
    muscles: MuscleSpec = field(default_factory=MuscleSpec)
    simulation: SimulationSpec = field(default_factory=SimulationSpec)
    source: str = ""  # the file it was read from (not part of its identity)

    def as_dict(self) -> dict:
        """The fully expanded configuration (defaults filled in), JSON-serialisable."""
        def d(x):
            return x.as_dict() if hasattr(x, "as_dict") else x
        p, r, m, s = self.protocol, self.reflex, self.muscles, self.simulation
        return {
            "seed": self.seed, "name": self.name, "description": self.description,
            "protocol": {"profile": d(p.profile), "start_deg": d(p.start_deg), "end_deg": p.end_deg,
                         "velocities_deg_s": list(p.velocities_deg_s), "hold_before_s": p.hold_before_s,
                         "hold_after_s": p.hold_after_s},
            "reflex": {"model": d(r.model), "gain": d(r.gain), "threshold": d(r.threshold),
                       "delay_ms": d(r.delay_ms), "per_muscle": r.per_muscle, "per_muscle_delay": r.per_muscle_delay,
                       "muscles": list(r.muscles)},
            "muscles": {"groups": {k: list(v) for k, v in m.groups.items()},
                        "strength": {k: d(v) for k, v in m.strength.items()},
                        "passive": {k: d(v) for k, v in m.passive.items()}},
            "simulation": {"dtype": s.dtype, "compile": s.compile, "timeseries_period_ms": s.timeseries_period_ms},
        }

    def identity(self) -> dict:
        """What the dataset depends on: everything but ``name``, ``description`` and ``source``."""
        out = self.as_dict()
        out.pop("name")
        out.pop("description")
        return out

    @property
    def hash(self) -> str:
        """sha256 of the canonical JSON of :meth:`identity`."""
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(text.encode()).hexdigest()


def default_config_path() -> Path:
    """The shipped default cohort (``assets/cohorts/default.toml``)."""
    from torchelbow.assets import asset_path

    return Path(asset_path("cohorts/default.toml"))


def load_config(path: str | Path | None = None) -> CohortConfig:
    """Read and validate a cohort file (``.toml`` or ``.json``); ``None`` = the default cohort.

    Raises:
        CohortConfigError: unreadable file, syntax error, unknown or invalid field (named).
    """
    path = default_config_path() if path is None else Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CohortConfigError(f"--config {path}: cannot read the cohort file ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise CohortConfigError(f"--config {path}: not a UTF-8 text file (a cohort file is TOML or JSON)") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            data = json.loads(text)
        elif suffix == ".toml":
            data = tomllib.loads(text)
        else:
            raise CohortConfigError(f"--config {path}: the file name must end in .toml or .json")
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CohortConfigError(f"--config {path}: {suffix[1:].upper()} syntax error: {exc}") from None
    if not isinstance(data, dict):
        raise CohortConfigError(f"--config {path}: the top level must be a table/object")
    return parse_config(data, source=str(path))


def _table(data: dict, key: str, allowed: tuple[str, ...], prefix: str = "") -> dict:
    sub = data.get(key, {})
    name = f"{prefix}{key}"
    if not isinstance(sub, dict):
        raise CohortConfigError(f"{name} must be a table, got {sub!r}")
    unknown = sorted(set(sub) - set(allowed))
    if unknown:
        raise CohortConfigError(f"{name}: unknown field(s) {unknown} (allowed: {list(allowed)})")
    return sub


def _bool(x, name: str) -> bool:
    if not isinstance(x, bool):
        raise CohortConfigError(f"{name} must be true or false, got {x!r}")
    return x


def _float(x, name: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
        raise CohortConfigError(f"{name} must be a finite number, got {x!r}")
    return float(x)


def parse_config(data: dict, source: str = "") -> CohortConfig:
    """Validate a cohort description given as a dict (the parsed file); see :func:`load_config`."""
    from torchelbow.sim.load import load_model

    top = ("seed", "name", "description", "protocol", "reflex", "muscles", "simulation")
    unknown = sorted(set(data) - set(top))
    if unknown:
        raise CohortConfigError(f"unknown top-level field(s) {unknown} (allowed: {list(top)})")
    if "seed" not in data:
        raise CohortConfigError("seed is required (an integer ≥ 0): the dataset is a function of (config, seed)")
    seed = data["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise CohortConfigError(f"seed must be an integer in [0, 2^63), got {seed!r}")
    for k in ("name", "description"):
        if not isinstance(data.get(k, ""), str):
            raise CohortConfigError(f"{k} must be a string")

    model = load_model(None)
    muscle_names = tuple(model.muscles.names)
    q_lo, q_hi = model.joint.range_rad
    angle_lo, angle_hi = joint_rad_to_clinical_deg(q_hi), joint_rad_to_clinical_deg(q_lo)

    # --- protocol
    p = _table(data, "protocol", ("profile", "start_deg", "end_deg", "velocities_deg_s", "hold_before_s",
                                  "hold_after_s"))
    profile = parse_distribution(p.get("profile", "physiological"), "protocol.profile", choices=PROFILES)
    end_deg = _float(p.get("end_deg", 160.0), "protocol.end_deg")
    if not angle_lo < end_deg <= angle_hi:
        raise CohortConfigError(f"protocol.end_deg = {end_deg:g} must lie in the joint range "
                                f"({angle_lo:.2f}, {angle_hi:.2f}] deg (clinical angle, 180 = extended)")
    start = parse_distribution(p.get("start_deg", 80.0), "protocol.start_deg",
                               bounds=Bounds(angle_lo, end_deg, unit="deg (joint range up to protocol.end_deg)"))
    if _support_high(start) >= end_deg:
        raise CohortConfigError(f"protocol.start_deg must stay below protocol.end_deg = {end_deg:g} "
                                "(a stretch extends the elbow)")
    vel = p.get("velocities_deg_s", list(ProtocolSpec.velocities_deg_s))
    if not isinstance(vel, (list, tuple)) or not vel:
        raise CohortConfigError(f"protocol.velocities_deg_s must be a non-empty list of numbers, got {vel!r}")
    velocities = tuple(_float(v, f"protocol.velocities_deg_s[{i}]") for i, v in enumerate(vel))
    for i, v in enumerate(velocities):
        if not 0 < v <= MAX_VELOCITY_DEG_S:
            raise CohortConfigError(f"protocol.velocities_deg_s[{i}] = {v:g} must lie in (0, {MAX_VELOCITY_DEG_S:g}] "
                                    "deg/s (what the robot can track)")
    if len(set(velocities)) != len(velocities):
        raise CohortConfigError(f"protocol.velocities_deg_s has repeated values: {list(velocities)}")
    velocities = tuple(sorted(velocities))
    holds = {}
    for k in ("hold_before_s", "hold_after_s"):
        if k in p:
            v = _float(p[k], f"protocol.{k}")
            if not 0 <= v <= 10:
                raise CohortConfigError(f"protocol.{k} = {v:g} must lie in [0, 10] s")
            holds[k] = v
    protocol = ProtocolSpec(profile, start, end_deg, velocities, holds.get("hold_before_s"), holds.get("hold_after_s"))

    reflex = _reflex_spec(data, muscle_names, profile)

    # --- muscles
    m = _table(data, "muscles", ("groups", "strength", "passive"))
    groups_raw = m.get("groups", {k: list(v) for k, v in DEFAULT_MUSCLE_GROUPS.items()})
    if not isinstance(groups_raw, dict) or not groups_raw:
        raise CohortConfigError("muscles.groups must be a table: group name -> list of muscle names")
    groups: dict[str, tuple[str, ...]] = {}
    seen: dict[str, str] = {}
    for g, names in groups_raw.items():
        if not isinstance(names, (list, tuple)) or not names:
            raise CohortConfigError(f"muscles.groups.{g} must be a non-empty list of muscle names")
        for n in names:
            if n not in muscle_names:
                raise CohortConfigError(f"muscles.groups.{g}: {n!r} is not a muscle of the model {list(muscle_names)}")
            if n in seen:
                raise CohortConfigError(f"muscles.groups: {n!r} is in both {seen[n]!r} and {g!r}")
            seen[n] = g
        groups[g] = tuple(names)
    missing = [n for n in muscle_names if n not in seen]
    if missing:
        raise CohortConfigError(f"muscles.groups must assign every muscle to a group; missing {missing}")
    scales = {}
    for kind, bounds in (("strength", STRENGTH_BOUNDS), ("passive", PASSIVE_BOUNDS)):
        sub = m.get(kind, {})
        if not isinstance(sub, dict):
            raise CohortConfigError(f"muscles.{kind} must be a table: group name -> distribution")
        for g in sub:
            if g not in groups:
                raise CohortConfigError(f"muscles.{kind}.{g}: no such muscle group (groups: {list(groups)})")
        scales[kind] = {g: parse_distribution(sub[g], f"muscles.{kind}.{g}", bounds=bounds) for g in sub}
    muscles = MuscleSpec(groups, scales["strength"], scales["passive"])

    # --- simulation
    s = _table(data, "simulation", ("dtype", "compile", "timeseries_period_ms"))
    dtype = s.get("dtype", "float64")
    if dtype not in ("float32", "float64"):
        raise CohortConfigError(f"simulation.dtype must be 'float32' or 'float64', got {dtype!r}")
    period = _float(s.get("timeseries_period_ms", 10.0), "simulation.timeseries_period_ms")
    step_ms = 1000.0 * model.timestep
    ratio = period / step_ms
    if not (ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
        raise CohortConfigError(f"simulation.timeseries_period_ms = {period:g} must be a positive multiple of the "
                                f"model's timestep {step_ms:g} ms")
    compile = s.get("compile", False)
    cohort_modes = [m for m in COMPILE_MODES if m != "aot"]
    if compile == "aot":
        raise CohortConfigError("simulation.compile = 'aot' is not for cohorts: an ahead-of-time build holds its "
                                "parameter values, so every shard (other patients) would be a new build of about a "
                                f"minute; use true, false or one of {cohort_modes}")
    if not (isinstance(compile, bool) or compile in cohort_modes):
        raise CohortConfigError(f"simulation.compile must be true, false or one of {cohort_modes}, got "
                                f"{compile!r}")
    simulation = SimulationSpec(dtype, compile, period)
    return CohortConfig(seed, data.get("name", ""), data.get("description", ""), protocol, reflex, muscles,
                        simulation, source)


def _reflex_spec(data: dict, muscle_names: tuple[str, ...], profile: Distribution) -> ReflexSpec:
    """The ``reflex`` table: model, G, λ, delay (shared or per reflex muscle) and the reflex muscles."""
    r = _table(data, "reflex", ("model", "gain", "threshold", "delay_ms", "per_muscle", "per_muscle_delay", "muscles"))
    rmuscles = r.get("muscles", list(DEFAULT_REFLEX_MUSCLES))
    if not isinstance(rmuscles, (list, tuple)) or not rmuscles:
        raise CohortConfigError("reflex.muscles must be a non-empty list of muscle names")
    for m in rmuscles:
        if m not in muscle_names:
            raise CohortConfigError(f"reflex.muscles: {m!r} is not a muscle of the model {list(muscle_names)}")
    if len(set(rmuscles)) != len(rmuscles):
        raise CohortConfigError(f"reflex.muscles has repeated names: {rmuscles}")
    profiles = {profile.value} if isinstance(profile, Fixed) else set(profile.values)
    if "published" in profiles and tuple(rmuscles) != DEFAULT_REFLEX_MUSCLES:
        raise CohortConfigError(f"reflex.muscles = {list(rmuscles)}: the published profile (protocol.profile) uses "
                                f"the paper's normalisers, which exist for {list(DEFAULT_REFLEX_MUSCLES)} only; "
                                "use those muscles or the physiological profile")
    delay = r.get("delay_ms", "profile")
    delay = delay if delay == "profile" else parse_distribution(delay, "reflex.delay_ms", bounds=DELAY_BOUNDS)
    per_muscle_delay = _bool(r.get("per_muscle_delay", False), "reflex.per_muscle_delay")
    if per_muscle_delay and delay == "profile":
        raise CohortConfigError('reflex.per_muscle_delay = true needs a reflex.delay_ms distribution to draw each '
                                'reflex muscle\'s delay from; reflex.delay_ms = "profile" (the profile\'s one '
                                'delay) leaves nothing to draw: give reflex.delay_ms or set per_muscle_delay = false')
    return ReflexSpec(
        model=parse_distribution(r.get("model", "hybrid"), "reflex.model", choices=SPASTICITY_MODELS),
        gain=parse_distribution(r.get("gain", 1.0), "reflex.gain", bounds=GAIN_BOUNDS),
        threshold=parse_distribution(r.get("threshold", 0.1), "reflex.threshold", bounds=THRESHOLD_BOUNDS),
        delay_ms=delay, per_muscle=_bool(r.get("per_muscle", False), "reflex.per_muscle"),
        per_muscle_delay=per_muscle_delay, muscles=tuple(rmuscles))


def _support_high(dist: Distribution) -> float:
    if isinstance(dist, Fixed):
        return float(dist.value)
    if isinstance(dist, Categorical):
        return float(max(dist.values))
    if isinstance(dist, (Uniform, LogUniform, TruncatedNormal)):
        return float(dist.high)
    return math.inf  # Normal
