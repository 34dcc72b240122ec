"""Stretch-reflex controller of the spastic flexors (docs/physics.md §3, the paper's Eq. 1–8 = E5–E9).

Split in two so that a learned reflex can replace the equations:

* a *reflex law* (the :class:`ReflexLaw` contract) — :class:`EquationReflex` here, or a neural law
  (``torchelbow.control.neural``) — maps delayed length, velocity and force of the reflex muscles,
  each (B, R), and its own state to excitation (B, R) and its next state;
* :class:`ReflexLoop` (a plant-level :class:`~torchelbow.sim.rollout.Controller`) owns the delay line
  (a true delay, default 30 ms, fractional delays by linear interpolation so that the delay is
  differentiable), the update period with zero-order hold, the supraspinal drive ``C`` and the
  placement into the plant's muscle vector. The law's state travels inside the loop's state, which
  travels inside the rollout's loop state: nothing is kept on the objects between steps, so a
  rollout may be checkpointed, compiled, or run again with the same objects.

The reflex-law contract
-----------------------
:class:`ReflexLaw`: ``initial_state(batch_size, dtype, device) -> state`` (any pytree of tensors,
``None`` for a memoryless law) and ``__call__(length, velocity, force, state) -> (excitation, state)``,
excitation (B, R) not yet clipped. A plain memoryless ``f(length, velocity, force)`` becomes one
with :func:`memoryless`.

:class:`ConditionedReflexLaw`: a family of laws indexed by the reflex parameters (a neural reflex
conditioned on G and λ): ``bind(params) -> ReflexLaw`` for a batch of trials, one
:class:`ReflexParams` per trial. :func:`bind_reflex_law` is the one place where a law given by the
user meets the trials (``run_stretch(..., law=...)``): a conditioned law is bound to the trials'
parameters, a ready law is used as it is.

The supraspinal drive ``C`` is a plant-level :class:`~torchelbow.sim.rollout.Controller` whose
output is the excitation of every muscle (B, M) (a plain ``f(obs) -> (B, M)`` is wrapped by
:func:`~torchelbow.sim.rollout.as_controller`); its state also travels in the loop's state.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple, Protocol, runtime_checkable

import torch

from torchelbow.conventions import clinical_deg_to_joint_rad
from torchelbow.sim.rollout import Controller, as_controller
from torchelbow.sim.state import Observation

__all__ = [
    "DEFAULT_REFLEX_MUSCLES",
    "ReflexNormalizers",
    "PAPER_NORMALIZERS",
    "derive_normalizers",
    "ReflexParams",
    "SPASTICITY_MODELS",
    "spasticity_preset",
    "ReflexLaw",
    "ConditionedReflexLaw",
    "bind_reflex_law",
    "memoryless",
    "EquationReflex",
    "ReflexConfig",
    "ReflexLoop",
    "ReflexLoopState",
]

DEFAULT_REFLEX_MUSCLES: tuple[str, ...] = ("BIClong", "BICshort", "BRA")  # the paper's LHB, SHB, BRD
SPASTICITY_MODELS = ("none", "length", "velocity", "force", "hybrid")


@dataclass(frozen=True)
class ReflexNormalizers:
    """Per reflex muscle: ``l_0`` (m, length at the stretch's start), ``l_r`` (m, length change over
    the stretch), ``v_max`` (m/s), ``f_max`` (N). Each a tuple of R floats (same for all trials) or a
    tensor (B, R)."""

    muscles: tuple[str, ...]
    l_0: Sequence[float] | torch.Tensor
    l_r: Sequence[float] | torch.Tensor
    v_max: Sequence[float] | torch.Tensor
    f_max: Sequence[float] | torch.Tensor

    def tensors(self, dtype: torch.dtype, device) -> tuple[torch.Tensor, ...]:
        return tuple(torch.as_tensor(getattr(self, k), dtype=dtype, device=device) for k in ("l_0", "l_r", "v_max", "f_max"))


# The paper's table (docs/physics.md §3), for reproducing the published numbers exactly.
PAPER_NORMALIZERS = ReflexNormalizers(
    muscles=DEFAULT_REFLEX_MUSCLES,
    l_0=(0.36, 0.28, 0.12),
    l_r=(0.054, 0.054, 0.024),
    v_max=(0.18, 0.20, 0.13),
    f_max=(729.0, 508.0, 1171.0),
)


def derive_normalizers(plant, muscles: Sequence[str] = DEFAULT_REFLEX_MUSCLES,
                       start_deg: float | torch.Tensor = 80.0, end_deg: float | torch.Tensor = 160.0) -> ReflexNormalizers:
    """Normalisers from the model and the protocol (docs/physics.md §3): ``l_0`` = muscle length at the
    start angle, ``l_r`` = |length change| from start to end angle, ``v_max = 1.5 L0`` per s (L0 =
    MuJoCo's optimal length), ``f_max = 1.2 F0``. Scalar angles give (R,) values, (B,) angles (B, R)."""
    idx = [plant.model.muscles.index(m) for m in muscles]
    start = torch.as_tensor(start_deg, dtype=plant.dtype, device=plant.device)
    end = torch.as_tensor(end_deg, dtype=plant.dtype, device=plant.device)
    batched = start.ndim > 0 or end.ndim > 0
    start, end = torch.broadcast_tensors(start.reshape(-1), end.reshape(-1))
    with torch.no_grad():
        q = clinical_deg_to_joint_rad(torch.cat([start, end]))
        length, _ = plant.paths(q)
        length = length[:, plant.muscle_tendon] * plant.muscle_gear
        l_start, l_end = length[: start.shape[0], idx], length[start.shape[0]:, idx]
    l_0, l_r = l_start, (l_end - l_start).abs()
    v_max = (1.5 * plant.optimal_length[idx]).expand_as(l_0)
    f_max = (1.2 * plant.force[idx]).expand_as(l_0)
    if not batched:
        l_0, l_r, v_max, f_max = (tuple(float(v) for v in x[0]) for x in (l_0, l_r, v_max, f_max))
    return ReflexNormalizers(tuple(muscles), l_0, l_r, v_max, f_max)


@dataclass(frozen=True)
class ReflexParams:
    """Gains (≥ 0) and threshold factors λ (in [0, 1]) of E5–E8, per feedback type.

    Each value is a float, a sequence over the reflex muscles (R,), or a tensor broadcastable to
    (B, R) — tensors may require grad. ``model`` names the spasticity model they came from.
    """

    gain_length: float | Sequence[float] | torch.Tensor = 0.0
    gain_velocity: float | Sequence[float] | torch.Tensor = 0.0
    gain_force: float | Sequence[float] | torch.Tensor = 0.0
    threshold_length: float | Sequence[float] | torch.Tensor = 0.0
    threshold_velocity: float | Sequence[float] | torch.Tensor = 0.0
    threshold_force: float | Sequence[float] | torch.Tensor = 0.0
    model: str = "custom"

    GAINS = ("gain_length", "gain_velocity", "gain_force")
    THRESHOLDS = ("threshold_length", "threshold_velocity", "threshold_force")

    def __post_init__(self) -> None:
        for name in self.GAINS + self.THRESHOLDS:
            value = torch.as_tensor(getattr(self, name)).detach()
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"ReflexParams.{name} must be finite, got {value.tolist()}")
            if name in self.GAINS and bool((value < 0).any()):
                raise ValueError(f"ReflexParams.{name} must be ≥ 0 (allowed range [0, inf)), got {value.tolist()}")
            if name in self.THRESHOLDS and bool(((value < 0) | (value > 1)).any()):
                raise ValueError(f"ReflexParams.{name} must lie in [0, 1], got {value.tolist()}")

    def tensors(self, dtype: torch.dtype, device) -> dict[str, torch.Tensor]:
        return {name: torch.as_tensor(getattr(self, name), dtype=dtype, device=device)
                for name in self.GAINS + self.THRESHOLDS}

    def as_dict(self) -> dict[str, object]:
        def plain(v):
            t = v.detach().cpu() if isinstance(v, torch.Tensor) else torch.as_tensor(v, dtype=torch.float64)
            return float(t) if t.ndim == 0 else t.tolist()
        return {"model": self.model, **{n: plain(getattr(self, n)) for n in self.GAINS + self.THRESHOLDS}}


def spasticity_preset(model: Literal["none", "length", "velocity", "force", "hybrid"], gain: float = 0.0,
                      threshold: float | None = None) -> ReflexParams:
    """The paper's Table I models. ``gain`` G and ``threshold`` λ (default 0.1; the hybrid model uses
    the same G and λ for length and velocity, the paper's ranges are G 1–3, hybrid G 1–2, λ 0.1–0.4).
    Values outside the paper's ranges are allowed within the physical ones (G ≥ 0, λ ∈ [0, 1]).
    ``"none"`` (reflexes off) takes neither a gain nor a threshold: giving one is an error, not ignored."""
    if model not in SPASTICITY_MODELS:
        raise ValueError(f"unknown spasticity model {model!r}; choose one of {SPASTICITY_MODELS}")
    if model == "none":
        if gain != 0 or threshold is not None:
            given = ", ".join(f"{k}={v!r}" for k, v in (("gain", gain), ("threshold", threshold))
                              if (k == "gain" and v != 0) or (k == "threshold" and v is not None))
            raise ValueError(f"spasticity model 'none' (reflexes off) takes no gain or threshold, got {given}; "
                             f"choose a reflex model from {SPASTICITY_MODELS[1:]} to use them")
        return ReflexParams(model="none")
    lam = 0.1 if threshold is None else float(threshold)
    if model == "length":
        return ReflexParams(gain_length=gain, threshold_length=lam, model=model)
    if model == "velocity":
        return ReflexParams(gain_velocity=gain, threshold_velocity=lam, model=model)
    if model == "force":
        return ReflexParams(gain_force=gain, threshold_force=lam, model=model)
    return ReflexParams(gain_length=gain, gain_velocity=gain, threshold_length=lam, threshold_velocity=lam,
                        model=model)


# ----------------------------------------------------------------------------- the reflex-law contract
@runtime_checkable
class ReflexLaw(Protocol):
    """Delayed feedback of the R reflex muscles → reflex excitation (B, R), with explicit state.

    ``initial_state(batch_size, dtype, device)`` → the law's state at a rollout's start: any pytree
    of tensors (e.g. a GRU's hidden state (B, R, H)), ``None`` for a memoryless law.
    ``__call__(length, velocity, force, state)`` → ``(excitation, next_state)``: length (m),
    lengthening velocity (m/s) and tension (N, ≥ 0), each (B, R) in the order of the loop's reflex
    muscles; excitation (B, R) before the clip to [0, 1] (the loop adds the drive and clips, E5).
    The law keeps nothing between calls: the state it returns is all it remembers.
    """

    def initial_state(self, batch_size: int, dtype: torch.dtype, device: torch.device | str | None) -> Any: ...

    def __call__(self, length: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor,
                 state: Any) -> tuple[torch.Tensor, Any]: ...


@runtime_checkable
class ConditionedReflexLaw(Protocol):
    """A family of reflex laws indexed by the reflex parameters (e.g. a neural reflex conditioned on
    G and λ): ``bind(params)`` → the :class:`ReflexLaw` for a batch of trials, ``params`` one
    :class:`ReflexParams` per trial in batch order (or one ReflexParams broadcastable to (B, R))."""

    def bind(self, params: Sequence[ReflexParams] | ReflexParams) -> ReflexLaw: ...


def bind_reflex_law(law: ReflexLaw | ConditionedReflexLaw, params: Sequence[ReflexParams]) -> ReflexLaw:
    """The law for a batch of trials with reflex parameters ``params`` (one per trial): a
    :class:`ConditionedReflexLaw` is bound to them, a :class:`ReflexLaw` is used as it is (its own
    parameters hold; the trials' are then labels). Anything else is a ``TypeError``."""
    is_law, is_family = isinstance(law, ReflexLaw), isinstance(law, ConditionedReflexLaw)
    if is_law and is_family:
        raise TypeError(f"{type(law).__name__} implements both ReflexLaw (initial_state, __call__) and "
                        "ConditionedReflexLaw (bind): it is ambiguous whether to bind it to the trials")
    if is_family:
        bound = law.bind(list(params))
        if not isinstance(bound, ReflexLaw):
            raise TypeError(f"{type(law).__name__}.bind returned a {type(bound).__name__}, not a ReflexLaw "
                            "(initial_state(batch_size, dtype, device), __call__(length, velocity, force, state))")
        return bound
    if is_law:
        return law
    raise TypeError(f"law must be a ReflexLaw (initial_state(batch_size, dtype, device) and "
                    f"__call__(length, velocity, force, state) -> (excitation, state)) or a ConditionedReflexLaw "
                    f"(bind(params) -> ReflexLaw), got {type(law).__name__}; wrap a memoryless "
                    "f(length, velocity, force) with torchelbow.control.reflex.memoryless(f)")


class _MemorylessLaw(torch.nn.Module):
    """A memoryless ``f(length, velocity, force) -> (B, R)`` as a :class:`ReflexLaw` (state ``None``)."""

    def __init__(self, fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]):
        super().__init__()
        self.fn = fn  # an nn.Module is registered as a submodule: its parameters are the law's

    def initial_state(self, batch_size: int, dtype: torch.dtype, device) -> None:
        return None

    def forward(self, length: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor,
                state: None) -> tuple[torch.Tensor, None]:
        return self.fn(length, velocity, force), None


def memoryless(fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]) -> ReflexLaw:
    """The :class:`ReflexLaw` of a memoryless ``fn(length, velocity, force) -> excitation`` (B, R)."""
    if not callable(fn):
        raise TypeError(f"memoryless needs a callable f(length, velocity, force), got {type(fn).__name__}")
    return _MemorylessLaw(fn)


def _batch_last(x: torch.Tensor) -> torch.Tensor:
    """A (B, R) tensor as a (differentiable) copy whose storage is (R, B); other shapes unchanged."""
    return x.T.contiguous().T if x.ndim == 2 else x


class EquationReflex(torch.nn.Module):
    """The equation reflex law E5–E9 (without the drive ``C``, added by :class:`ReflexLoop`), a
    memoryless :class:`ReflexLaw` (state ``None``).

    ``excitation(length, velocity, force)``, each (B, R) with force = tension ≥ 0 (N), is the reflex
    excitation ``G_l R_l + G_v R_v + G_f R_f`` (B, R), not yet clipped; ``law(length, velocity,
    force, state)`` returns it with the (``None``) state.
    """

    def __init__(self, params: ReflexParams, normalizers: ReflexNormalizers, dtype=torch.float64, device=None):
        super().__init__()
        self.params = params
        self.muscles = normalizers.muscles
        # per-trial (B, R) values are kept as views of (R, B) storage: the loop calls the law with
        # batch-last-backed inputs, and a compiled step then vectorises the law along the batch
        p = {k: _batch_last(v) for k, v in params.tensors(dtype, device).items()}
        self.gains = {k: p[k] for k in ReflexParams.GAINS}
        self.thresholds = {k: p[k] for k in ReflexParams.THRESHOLDS}
        self.l_0, self.l_r, self.v_max, self.f_max = (_batch_last(x) for x in normalizers.tensors(dtype, device))
        # thresholds and scale do not change during a rollout: made once here unless a parameter is
        # being differentiated (then in every step's graph, so each backward has its own)
        constant = not any(x.requires_grad for x in (*p.values(), self.l_0, self.l_r, self.v_max, self.f_max))
        self._constants = self._threshold_terms() if constant else None

    def _threshold_terms(self) -> tuple[torch.Tensor, ...]:
        """(A, l_t, v_t, f_t, l_0 + l_r), each (B, R) or broadcasting to it (E6–E9)."""
        l_0, l_r, v_max, f_max = self.l_0, self.l_r, self.v_max, self.f_max
        span = l_0 + l_r
        scale = 3 * l_r / span  # E9: A
        l_t = l_0 + self.thresholds["threshold_length"] * l_r  # E6
        v_t = self.thresholds["threshold_velocity"] * v_max  # E7
        f_t = self.thresholds["threshold_force"] * f_max  # E8
        return scale, l_t, v_t, f_t, span

    def initial_state(self, batch_size: int, dtype: torch.dtype, device) -> None:
        return None

    def excitation(self, length: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor) -> torch.Tensor:
        scale, l_t, v_t, f_t, span = self._threshold_terms() if self._constants is None else self._constants
        r_l = torch.relu(length - l_t) / span
        r_v = scale * torch.relu(velocity - v_t) / self.v_max
        r_f = scale * torch.relu(force - f_t) / self.f_max
        return (self.gains["gain_length"] * r_l + self.gains["gain_velocity"] * r_v
                + self.gains["gain_force"] * r_f)  # E5 without C

    def forward(self, length: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor,
                state: None) -> tuple[torch.Tensor, None]:
        return self.excitation(length, velocity, force), state


@dataclass(frozen=True)
class ReflexConfig:
    """Timing and muscles of the reflex loop.

    ``delay_s``: feedback delay τ_r (default 0.030 s; may require grad): a float (or 0-d tensor),
    one delay shared by every trial and reflex muscle; a (B,) tensor, one per trial; or a (B, R)
    tensor, one per trial and reflex muscle (column r delays the feedback of ``muscles[r]``, R =
    ``len(muscles)``); each in [0, ``max_delay_s``] s. ``period_s``: reflex update period with
    zero-order hold (``None`` = every plant step; the published MyoSuite code used 0.020 s and no
    delay); ``muscles``: the reflex muscles by name.
    """

    delay_s: float | torch.Tensor = 0.030
    period_s: float | None = None
    muscles: tuple[str, ...] = field(default=DEFAULT_REFLEX_MUSCLES)
    max_delay_s: float = 0.2

    def __post_init__(self) -> None:
        if not self.muscles:
            raise ValueError("ReflexConfig.muscles must name at least one muscle")
        d = torch.as_tensor(self.delay_s).detach()
        R = len(self.muscles)
        if not (d.ndim <= 1 or (d.ndim == 2 and d.shape[1] == R)):
            raise ValueError(f"reflex delay_s must be a float, a (B,) tensor (one delay per trial) or a (B, R) "
                             f"tensor (one per trial and reflex muscle, R = len(muscles) = {R}), got shape "
                             f"{tuple(d.shape)}")
        if not bool(torch.isfinite(d).all()) or bool((d < 0).any()) or bool((d > self.max_delay_s).any()):
            raise ValueError(f"reflex delay_s must lie in [0, {self.max_delay_s}] s, got {d.tolist()}")
        if self.period_s is not None and not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"reflex period_s must be > 0 s or None (every step), got {self.period_s}")

    def delay_batch_size(self) -> int | None:
        """The batch ``delay_s`` is given for (B of a (B,) or (B, R) delay), ``None`` for a shared delay."""
        d = torch.as_tensor(self.delay_s)
        return None if d.ndim == 0 else int(d.shape[0])


class ReflexLoopState(NamedTuple):
    """The loop's state; its own tensors batch-last (the batch innermost, so that a compiled step
    vectorises along it).

    ``history`` (H, 3, R, B): a ring buffer of the last H samples of (length, velocity, tension),
    the sample of step k in slot ``k % H`` (one slot written per step, nothing shifted);
    ``first`` (3, R, B): the sample of step 0, which stands for every sample before t0;
    ``held`` (R, B): the reflex excitation held between updates; ``step`` () long, steps taken (a
    tensor, so that compiled steps do not specialise on it); ``law`` the reflex law's state (its
    :meth:`ReflexLaw.initial_state` layout, ``None`` for a memoryless law); ``drive`` the drive's
    state (``None`` without a drive or for a stateless one).
    """

    history: torch.Tensor
    first: torch.Tensor
    held: torch.Tensor
    step: torch.Tensor
    law: Any = None
    drive: Any = None


class ReflexLoop:
    """Delay line + update period + reflex law + drive → muscle excitation (B, M) for the plant.

    A plant-level :class:`~torchelbow.sim.rollout.Controller`: ``initial_state(batch_size, dtype,
    device)`` and ``__call__(obs, state) -> (excitation (B, M), state)``.

    Args:
        plant: the plant (for muscle indices, dtype, device, timestep).
        law: a :class:`ReflexLaw` ``(length, velocity, tension, state) -> (excitation, state)``, (B, R),
            excitation unclipped. It is called at every plant step (also with a ZOH ``period_s``,
            whose updates then use its output every period), so a recurrent law's time step is the
            plant step.
        config: timing and muscles.
        drive: supraspinal drive ``C``: ``None`` (relaxed, 0), a :class:`~torchelbow.sim.rollout.Controller`
            ``(obs, state) -> (excitation (B, M), state)`` or a plain ``f(obs) -> (B, M)``: the
            excitation of every muscle; the reflex muscles get ``C + reflex``, the others ``C``; all
            clipped to [0, 1] (E5).
    """

    def __init__(self, plant, law: ReflexLaw, config: ReflexConfig | None = None,
                 drive: Controller | Callable[[Observation], torch.Tensor] | None = None):
        self.config = config or ReflexConfig()
        if isinstance(law, ConditionedReflexLaw) and not isinstance(law, ReflexLaw):
            raise TypeError(f"ReflexLoop needs a ReflexLaw; bind the {type(law).__name__} to the trials first "
                            "(its bind(params), or bind_reflex_law(law, params))")
        law = bind_reflex_law(law, [])  # a ReflexLaw as it is; anything else: the contract's TypeError
        self.law = law
        self.drive = None if drive is None else as_controller(drive)
        self.n_muscles = plant.n_muscles
        ids = [plant.model.muscles.index(m) for m in self.config.muscles]
        self.index = torch.tensor(ids, device=plant.device)
        # muscle row m of the excitation takes reflex row rows[m] (R = a zero row), a gather
        self._unique = len(set(ids)) == len(ids)
        self._rows = torch.tensor([ids.index(m) if m in ids else len(ids) for m in range(self.n_muscles)],
                                  device=plant.device)
        h = plant.timestep
        self.timestep = h
        # delay in plant steps: () shared, (B,) per trial, or per (muscle, trial) (R, B), the layout of
        # one feedback sample's (3, R, B) (a (B, R) delay_s transposed, differentiably)
        delay_steps = torch.as_tensor(self.config.delay_s, dtype=plant.dtype, device=plant.device) / h
        self.delay_steps = delay_steps.T.contiguous() if delay_steps.ndim == 2 else delay_steps
        self._delay_batch = self.config.delay_batch_size()
        max_steps = float(self.delay_steps.detach().max())
        self.history_len = int(math.floor(max_steps + 1e-9)) + 2
        # a delay that is not being differentiated is split into whole steps and a fraction once
        # (not at every step); one that requires grad is split in each step's graph
        self._delay_split = None if self.delay_steps.requires_grad else self._split_delay()
        if self.config.period_s is None:
            self.period_steps = 1
        else:
            ratio = self.config.period_s / h
            self.period_steps = round(ratio)
            if abs(ratio - self.period_steps) > 1e-9 or self.period_steps < 1:
                raise ValueError(f"reflex period_s={self.config.period_s} must be a positive multiple of the "
                                 f"plant timestep {h} s")

    def _feedback_t(self, obs: Observation) -> torch.Tensor:
        i = self.index
        return torch.stack([obs.muscle_length.T[i], obs.muscle_velocity.T[i], -obs.muscle_force.T[i]], dim=0)

    def feedback(self, obs: Observation) -> torch.Tensor:
        """(B, 3, R): length (m), lengthening velocity (m/s), tension = -actuator_force (N)."""
        return self._feedback_t(obs).permute(2, 0, 1)

    def initial_state(self, batch_size: int, dtype: torch.dtype, device) -> ReflexLoopState:
        R = len(self.index)
        if self._delay_batch is not None and self._delay_batch != batch_size:
            raise ValueError(f"reflex delay_s is given for {self._delay_batch} trials ((B,) or (B, R)), the batch has "
                             f"{batch_size}: give one delay per trial (B = {batch_size}) or a float")
        drive = self.drive.initial_state(batch_size, dtype, device) if self.drive is not None else None
        return ReflexLoopState(torch.zeros(self.history_len, 3, R, batch_size, dtype=dtype, device=device),
                               torch.zeros(3, R, batch_size, dtype=dtype, device=device),
                               torch.zeros(R, batch_size, dtype=dtype, device=device),
                               torch.zeros((), dtype=torch.long, device=device),
                               self.law.initial_state(batch_size, dtype, device), drive)

    def delayed(self, state: ReflexLoopState) -> torch.Tensor:
        """Feedback ``delay_steps`` before the newest sample of ``state`` (whose ``step`` counts the
        samples written, newest included), linearly interpolated between samples: (3, R, B).

        ``delay_steps`` () reads one slot of the ring buffer for the whole batch; (B,) one slot per
        trial and (R, B) one per (muscle, trial), both by a gather along the history axis."""
        history, first = state.history, state.first
        H = history.shape[0]
        d = self.delay_steps
        whole, frac, rest = self._split_delay() if self._delay_split is None else self._delay_split
        newest = state.step - 1 - whole  # step index of the sample `whole` steps back
        if d.ndim == 0:  # index_select, not history[k]: no data-dependent indexing for torch.compile
            def sample(k):
                picked = history.index_select(0, (k % H).reshape(1))[0]
                return torch.where(k >= 0, picked, first)
        else:  # slot per trial (B,) or per (muscle, trial) (R, B), the same for length, velocity, force
            def sample(k):
                idx = (k % H).expand(history.shape[2:]).unsqueeze(0).unsqueeze(0).expand(1, *history.shape[1:])
                return torch.where(k >= 0, history.gather(0, idx)[0], first)
        return sample(newest) * rest + sample(newest - 1) * frac

    def _split_delay(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``delay_steps`` as (whole steps, long; the fraction of a step; 1 - fraction), each (), (B,)
        or (R, B); the fraction broadcasts against a (3, R, B) sample."""
        d = self.delay_steps
        whole = torch.floor(d.detach() + 1e-9).clamp(max=self.history_len - 2)
        frac = (d - whole).clamp(min=0.0)
        return whole.long(), frac, 1 - frac

    def __call__(self, obs: Observation, state: ReflexLoopState) -> tuple[torch.Tensor, ReflexLoopState]:
        fb = self._feedback_t(obs)  # (3, R, B)
        step = state.step
        first = torch.where(step == 0, fb, state.first)  # before the first sample the plant is taken as at t0
        history = state.history.index_copy(0, (step % self.history_len).reshape(1), fb.unsqueeze(0))
        written = ReflexLoopState(history, first, state.held, step + 1)
        delayed = self.delayed(written)
        # the law is batch-first: (B, R)
        reflex, law_state = self.law(*delayed.transpose(1, 2).unbind(0), state.law)
        reflex = reflex.T.expand(len(self.index), obs.q.shape[0])
        if self.period_steps != 1:  # zero-order hold: the law is evaluated every step, its output used every period
            update = (state.step % self.period_steps) == 0
            reflex = torch.where(update, reflex, state.held)
        if self._unique:
            placed = torch.cat([reflex, torch.zeros_like(reflex[:1])], dim=0)[self._rows]  # (M, B)
        else:
            placed = torch.zeros(self.n_muscles, reflex.shape[1], dtype=reflex.dtype,
                                 device=reflex.device).index_add(0, self.index, reflex)
        drive_state = state.drive
        if self.drive is None:
            excitation = placed
        else:
            drive, drive_state = self.drive(obs, state.drive)
            excitation = drive.T + placed
        return excitation.clamp(0.0, 1.0).T, ReflexLoopState(history, first, reflex, step + 1, law_state,
                                                             drive_state)  # E5 clip to [0, 1]
