"""Learned stand-ins for the equation reflex (docs/physics.md §3) and a voluntary (supraspinal) policy.

Neural reflex
-------------
:class:`NeuralReflex` maps the delayed feedback of the reflex muscles — length (m), lengthening
velocity (m/s), tension (N), each (B, R) — to reflex excitation in [0, 1] (B, R), like
:class:`~torchelbow.control.reflex.EquationReflex`. One small network is shared by the R muscles (a
one-hot muscle code is an input). It is **conditioned on the reflex parameters** of each trial (the
six :class:`~torchelbow.control.reflex.ReflexParams` fields G_l, G_v, G_f, λ_l, λ_v, λ_f, per muscle), so a
network trained on some gains can be evaluated at others: the gain is an input, not baked in.

Inputs are normalised inside the module with the reflex normalisers (buffers ``l_0``, ``l_r``,
``v_max``, ``f_max``, from :func:`~torchelbow.control.reflex.derive_normalizers`):
``x_l = (l - l_0)/l_r`` (0 at the stretch's start, 1 at its end), ``x_v = v/v_max``, ``x_f = f/f_max``.

Output: ``clip(raw, 0, 1)`` — exactly 0 (no reflex) and exactly 1 are reachable, as for the
equations below threshold. ``forward(..., clip=False)`` gives ``raw`` for losses that need a
gradient where the clip is flat (``train.reflex.clipped_target_loss``); an optional straight-through
``leak`` gives the clip a small gradient outside [0, 1] (the value stays the exact clip).

Two architectures (``NeuralReflexConfig.arch``):

* ``"mlp"``: memoryless, ``features -> MLP -> (FiLM by the condition) -> linear -> clip``.
* ``"gru"``: ``features -> MLP encoder -> GRU -> (FiLM) -> linear head -> clip`` (the head also
  sees the encoder features). The GRU advances once per call of the law. The
  :class:`~torchelbow.control.reflex.ReflexLoop` calls the law at every plant step, also with a ZOH
  ``period_s`` (it then uses the output only at the updates), so the GRU's time step is the plant
  step; training data recorded through the same loop (``train.reflex.RecordingLaw``) matches.

Using it as a reflex law
------------------------
A :class:`NeuralReflex` is a :class:`~torchelbow.control.reflex.ConditionedReflexLaw`: its
:meth:`~NeuralReflex.bind` gives, for a batch of trials, a
:class:`~torchelbow.control.reflex.ReflexLaw` — a :class:`BoundNeuralReflex` holding the (B, R, 6)
condition::

    net = load_reflex_checkpoint("hybrid.pt")
    run_stretch(trials, protocol, law=net)             # bound to the trials' parameters, or backend="mujoco"
    law = net.bind(trials)                             # the same, by hand
    state = law.initial_state(len(trials), torch.float64, "cpu")
    excitation, state = law(length, velocity, force, state)

The GRU's hidden state (B, R, gru_hidden) is the law's state: it starts at zero
(:meth:`BoundNeuralReflex.initial_state`) and is carried in the rollout's loop state, not on the
object — so a bound law may be reused across rollouts, and GRU laws work with ``checkpoint_every``
(the recomputed chunks start from their saved state). The MLP's state is ``None``.

Checkpoints
-----------
:func:`save_checkpoint` stores the architecture config, the normalisers, the weights and optional
metadata (e.g. the training config); :func:`load_reflex_checkpoint` / :func:`load_policy_checkpoint`
rebuild the module and raise :class:`CheckpointError` naming the problem (wrong kind, unknown or
invalid config fields, missing/unexpected keys, shape mismatches).

Voluntary policy
----------------
:class:`VoluntaryPolicy` maps (target angle, q, qdot, muscle lengths, activations) to the
excitation of all six muscles in [0, 1] (sigmoid); :meth:`VoluntaryPolicy.as_drive` turns it into
the supraspinal drive ``C`` of the stretch experiment (``run_stretch(..., drive=...)``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchelbow.control.reflex import DEFAULT_REFLEX_MUSCLES, ReflexLaw, ReflexNormalizers, ReflexParams
from torchelbow.sim.state import Observation
from torchelbow.conventions import clinical_deg_to_joint_rad

__all__ = [
    "PARAM_FIELDS",
    "CheckpointError",
    "NeuralReflexConfig",
    "NeuralReflex",
    "BoundNeuralReflex",
    "ConcatLaw",
    "stack_condition",
    "VoluntaryPolicyConfig",
    "VoluntaryPolicy",
    "save_checkpoint",
    "load_checkpoint",
    "load_reflex_checkpoint",
    "load_policy_checkpoint",
    "config_from_dict",
]

PARAM_FIELDS: tuple[str, ...] = ReflexParams.GAINS + ReflexParams.THRESHOLDS  # the condition, in this order
CHECKPOINT_FORMAT = "torchelbow.control.neural"
CHECKPOINT_VERSION = 1
_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU, "elu": nn.ELU}


class CheckpointError(ValueError):
    """A checkpoint or config that cannot be loaded (message names the field or key)."""


def config_from_dict(cls, data: dict[str, Any], what: str | None = None):
    """Build the dataclass ``cls`` from ``data``; unknown fields are an error naming them and the
    valid ones; list values become tuples; the dataclass' own checks run (ValueError)."""
    what = what or cls.__name__
    if not isinstance(data, dict):
        raise CheckpointError(f"{what} must be a dict of fields, got {type(data).__name__}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise CheckpointError(f"{what}: unknown field(s) {unknown}; valid fields are {sorted(names)}")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{what}: invalid config: {e}") from e


def _mlp(n_in: int, hidden: int, layers: int, n_out: int | None, activation: str) -> nn.Sequential:
    act = _ACTIVATIONS[activation]
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), act()]
        width = hidden
    if n_out is not None:
        mods.append(nn.Linear(width, n_out))
    return nn.Sequential(*mods)


def leaky_clip(x: torch.Tensor, leak: float, low: float = 0.0, high: float = 1.0) -> torch.Tensor:
    """``clamp(x, low, high)`` in value; gradient 1 inside and ``leak`` outside (straight-through)."""
    y = x.clamp(low, high)
    if leak > 0 and x.requires_grad:
        y = y + leak * (x - x.detach())
    return y


# --------------------------------------------------------------------------------------- reflex
@dataclass(frozen=True)
class NeuralReflexConfig:
    """Architecture of a :class:`NeuralReflex`.

    arch: ``"mlp"`` or ``"gru"``. hidden/layers: width and number of hidden layers of the MLP (the
    GRU's encoder). gru_hidden: GRU state size. conditioning: how the six reflex parameters enter.
    ``"film"``: the thresholds λ are trunk inputs (they shape the response), and the last
    hidden features are scaled by an affine function of all six, ``h * (1 + W c + b)``, before the
    linear output layer — so the excitation before the clip is *affine in the gains* for a given
    feedback, as in E5, and a gain between two trained gains is interpolated, not guessed.
    Affine is *not* proportional: the FiLM output keeps a gain-independent intercept, which data at
    G ∈ [1, 2] pins only approximately, and its error grows with the distance from the trained gains.
    ``"gain"`` (default): E5's own structure, ``raw = Σ_k G_k · head_k(h(x, λ))`` with one head per feedback
    type k (length, velocity, force) — the thresholds are trunk inputs, the gains multiply: zero
    excitation at G = 0 and exact proportionality in each gain hold by construction, so a held-out
    gain *outside* the trained range is an exact rescaling of what was learned (measured in the
    README, "Learned reflexes").
    ``"concat"``: all six are plain trunk inputs (the network may use the gains non-linearly). activation: ``relu`` (default: the equations are
    piecewise linear), ``tanh``, ``silu``, ``elu``. leak: gradient slope of the output clip outside
    [0, 1] (value unaffected; default 0. Imitation trains on the pre-clip output with a loss that
    keeps gradients, and in closed loop the ReflexLoop and the plant's ctrlrange clamp again, so a
    leak only matters for custom losses on the module's own output). floor: the lowest output value
    (default 0): trained through the plant with a leak, set it to the muscles' ctrlrange low (0.001
    in this model), whose clamp in the plant passes no gradient below it — a network whose outputs
    all fall below it otherwise gets a gradient of exactly 0 (at the floor the clamp passes half).
    muscles: the reflex muscles, in the law's column order.
    model: label of the spasticity model it stands in for (``"custom"`` if none).
    """

    arch: str = "mlp"
    hidden: int = 64
    layers: int = 3
    gru_hidden: int = 32
    activation: str = "relu"
    conditioning: str = "gain"
    leak: float = 0.0
    floor: float = 0.0
    muscles: tuple[str, ...] = field(default=DEFAULT_REFLEX_MUSCLES)
    model: str = "custom"

    def __post_init__(self) -> None:
        if self.arch not in ("mlp", "gru"):
            raise ValueError(f"NeuralReflexConfig.arch must be 'mlp' or 'gru', got {self.arch!r}")
        for name in ("hidden", "layers", "gru_hidden"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"NeuralReflexConfig.{name} must be an integer ≥ 1, got {v!r}")
        if self.conditioning not in ("film", "gain", "concat"):
            raise ValueError(f"NeuralReflexConfig.conditioning must be 'film', 'gain' or 'concat', "
                             f"got {self.conditioning!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"NeuralReflexConfig.activation must be one of {sorted(_ACTIVATIONS)}, "
                             f"got {self.activation!r}")
        if not (isinstance(self.leak, (int, float)) and math.isfinite(self.leak) and 0 <= self.leak < 1):
            raise ValueError(f"NeuralReflexConfig.leak must lie in [0, 1), got {self.leak!r}")
        if not (isinstance(self.floor, (int, float)) and math.isfinite(self.floor) and 0 <= self.floor < 1):
            raise ValueError(f"NeuralReflexConfig.floor must lie in [0, 1), got {self.floor!r}")
        if not self.muscles or not all(isinstance(m, str) for m in self.muscles):
            raise ValueError(f"NeuralReflexConfig.muscles must be a non-empty tuple of names, got {self.muscles!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["muscles"] = list(self.muscles)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NeuralReflexConfig:
        return config_from_dict(cls, data, "NeuralReflexConfig")


def _params_tensor(params: ReflexParams, dtype, device) -> torch.Tensor:
    """(..., R, 6) or broadcastable: the six fields stacked on the last axis."""
    p = params.tensors(dtype, device)
    return torch.stack(torch.broadcast_tensors(*(p[k] for k in PARAM_FIELDS)), dim=-1)


def stack_condition(params: ReflexParams | Sequence[ReflexParams] | Sequence[Any], n_muscles: int,
                    dtype=torch.float64, device=None) -> torch.Tensor:
    """Condition tensor (B, R, 6) (or (1, R, 6) for one unbatched ReflexParams) from a ReflexParams
    with values broadcastable to (B, R), a sequence of ReflexParams, or a sequence of
    :class:`~torchelbow.experiment.protocol.Trial` (anything with ``.params``)."""
    if isinstance(params, ReflexParams):
        c = _params_tensor(params, dtype, device)
        if c.ndim == 1:
            c = c.expand(n_muscles, -1)
        if c.ndim == 2:
            c = c.unsqueeze(0)
        if c.ndim != 3 or c.shape[1] not in (1, n_muscles):
            raise ValueError(f"reflex parameters must broadcast to (B, R={n_muscles}), got condition shape "
                             f"{tuple(c.shape[:-1])}")
        return c.expand(-1, n_muscles, -1)
    items = list(params)
    if not items:
        raise ValueError("cannot bind a neural reflex to an empty list of trials/parameters")
    rows = []
    for i, it in enumerate(items):
        p = it if isinstance(it, ReflexParams) else getattr(it, "params", None)
        if not isinstance(p, ReflexParams):
            raise TypeError(f"item {i} is {type(it).__name__}; expected ReflexParams or a Trial")
        c = _params_tensor(p, dtype, device)
        if c.ndim == 1:
            c = c.expand(n_muscles, -1)
        if c.shape != (n_muscles, len(PARAM_FIELDS)):
            raise ValueError(f"item {i}: reflex parameters must be scalars or (R={n_muscles},) per field")
        rows.append(c)
    return torch.stack(rows)


class NeuralReflex(nn.Module):
    """A learned reflex law conditioned on the reflex parameters (see the module docstring).

    Args:
        config: architecture.
        normalizers: R-muscle normalisers with scalar values per muscle (a float tuple or (R,)
            tensor each), stored as buffers ``l_0``, ``l_r``, ``v_max``, ``f_max``.
    """

    kind = "neural_reflex"

    def __init__(self, config: NeuralReflexConfig, normalizers: ReflexNormalizers,
                 dtype: torch.dtype = torch.float64, device=None):
        super().__init__()
        self.config = config
        if tuple(normalizers.muscles) != tuple(config.muscles):
            raise ValueError(f"normalizers are for {normalizers.muscles}, the config's muscles are {config.muscles}")
        R = len(config.muscles)
        for name, value in zip(("l_0", "l_r", "v_max", "f_max"), normalizers.tensors(dtype, device)):
            value = value.detach().reshape(-1) if value.ndim <= 1 or value.shape[0] == 1 else value
            if value.shape != (R,):
                raise ValueError(f"normalizer {name} must have one value per reflex muscle (R={R},), got "
                                 f"{tuple(value.shape)}; per-trial normalisers are not supported by the neural reflex")
            if not bool(torch.isfinite(value).all()) or (name != "l_0" and bool((value <= 0).any())):
                raise ValueError(f"normalizer {name} must be finite{'' if name == 'l_0' else ' and > 0'}, "
                                 f"got {value.tolist()}")
            self.register_buffer(name, value.clone())
        self.register_buffer("muscle_code", torch.eye(R, dtype=dtype, device=device))
        n_cond = len(ReflexParams.THRESHOLDS) if config.conditioning in ("film", "gain") else len(PARAM_FIELDS)
        self.n_features = 3 + n_cond + R
        c = config
        self.encoder = _mlp(self.n_features, c.hidden, c.layers, None, c.activation)
        n_head = c.hidden
        if c.arch == "gru":
            self.gru = nn.GRU(c.hidden, c.gru_hidden, batch_first=True)
            n_head += c.gru_hidden
        if c.conditioning == "film":
            self.film = nn.Linear(len(PARAM_FIELDS), n_head)
            with torch.no_grad():
                self.film.weight.mul_(0.1)
                self.film.bias.zero_()
        # "gain": one output per feedback type, weighted by its gain (E5: Σ_k G_k · s_k)
        self.head = nn.Linear(n_head, len(ReflexParams.GAINS) if c.conditioning == "gain" else 1)
        self.to(dtype=dtype, device=device)

    def _head(self, h: torch.Tensor, condition: torch.Tensor, clip: bool = True) -> torch.Tensor:
        if self.config.conditioning == "film":
            h = h * (1 + self.film(condition.expand(*h.shape[:-1], condition.shape[-1])))
        if self.config.conditioning == "gain":
            gains = condition[..., : len(ReflexParams.GAINS)].expand(*h.shape[:-1], len(ReflexParams.GAINS))
            raw = (self.head(h) * gains).sum(-1)
        else:
            raw = self.head(h).squeeze(-1)
        return leaky_clip(raw, self.config.leak, low=self.config.floor) if clip else raw

    # ---------------------------------------------------------------- helpers
    @property
    def muscles(self) -> tuple[str, ...]:
        return tuple(self.config.muscles)

    @property
    def n_muscles(self) -> int:
        return len(self.config.muscles)

    @property
    def recurrent(self) -> bool:
        return self.config.arch == "gru"

    @property
    def dtype(self) -> torch.dtype:
        return self.l_0.dtype

    def normalizers(self) -> ReflexNormalizers:
        return ReflexNormalizers(self.muscles, *(tuple(float(v) for v in getattr(self, k))
                                                 for k in ("l_0", "l_r", "v_max", "f_max")))

    def features(self, length: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor,
                 condition: torch.Tensor) -> torch.Tensor:
        """(..., R, F) trunk input from (..., R) feedback and a (..., R, 6)-broadcastable condition:
        normalised feedback, the condition (``"concat"``) or only its thresholds (``"film"``: the
        gains enter through the FiLM gate only), and the muscle code."""
        x = torch.stack([(length - self.l_0) / self.l_r, velocity / self.v_max, force / self.f_max], dim=-1)
        lead = x.shape[:-1]
        if self.config.conditioning in ("film", "gain"):
            condition = condition[..., len(ReflexParams.GAINS):]
        cond = condition.expand(*lead, condition.shape[-1])
        code = self.muscle_code.expand(*lead, self.n_muscles)
        return torch.cat([x, cond, code], dim=-1)

    def _check_inputs(self, length, velocity, force, condition):
        R = self.n_muscles
        for name, x in (("length", length), ("velocity", velocity), ("force", force)):
            if not isinstance(x, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
            if x.shape[-1] != R:
                raise ValueError(f"{name} must have R={R} columns (reflex muscles {self.muscles}), got {tuple(x.shape)}")
        if condition.shape[-1] != len(PARAM_FIELDS) or condition.shape[-2] not in (1, R):
            raise ValueError(f"condition must be (..., R={R}, {len(PARAM_FIELDS)}) = fields {PARAM_FIELDS}, "
                             f"got {tuple(condition.shape)}")

    # ---------------------------------------------------------------- functional forms
    def forward(self, length: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor,
                condition: torch.Tensor, hidden: torch.Tensor | None = None,
                clip: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One reflex update. length/velocity/force (B, R); condition (B, R, 6) (or broadcastable);
        hidden (B, R, gru_hidden) or ``None`` (zeros) for the GRU. Returns ``(excitation (B, R) in
        [0, 1], next hidden or None)``; ``clip=False`` returns the output before the clip (for
        losses that need it)."""
        self._check_inputs(length, velocity, force, condition)
        e = self.encoder(self.features(length, velocity, force, condition))  # (B, R, H)
        if not self.recurrent:
            return self._head(e, condition, clip), None
        B, R = length.shape
        h0 = None if hidden is None else hidden.reshape(1, B * R, -1)
        out, hn = self.gru(e.reshape(B * R, 1, -1), h0)
        return self._head(torch.cat([out.reshape(B, R, -1), e], dim=-1), condition, clip), hn.reshape(B, R, -1)

    def sequence(self, length: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor,
                 condition: torch.Tensor, hidden: torch.Tensor | None = None,
                 clip: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Teacher-forced sequence (for imitation): inputs (B, T, R), condition (B, R, 6) or
        (B, 1, R, 6) / (B, T, R, 6). Returns excitation (B, T, R) and the final hidden (GRU),
        identical to calling :meth:`forward` T times."""
        if condition.ndim == 3:
            condition = condition.unsqueeze(1)
        self._check_inputs(length, velocity, force, condition)
        e = self.encoder(self.features(length, velocity, force, condition))  # (B, T, R, H)
        if not self.recurrent:
            return self._head(e, condition, clip), None
        B, T, R, _ = e.shape
        seq = e.permute(0, 2, 1, 3).reshape(B * R, T, -1)
        h0 = None if hidden is None else hidden.reshape(1, B * R, -1)
        out, hn = self.gru(seq, h0)
        out = out.reshape(B, R, T, -1).permute(0, 2, 1, 3)
        return self._head(torch.cat([out, e], dim=-1), condition, clip), hn.reshape(B, R, -1)

    def bind(self, params: ReflexParams | Sequence[Any]) -> BoundNeuralReflex:
        """The :class:`~torchelbow.control.reflex.ReflexLaw` of this network for a batch of trials
        (the :class:`~torchelbow.control.reflex.ConditionedReflexLaw` contract).

        ``params``: the trials (anything with ``.params``), ReflexParams per trial, or one
        ReflexParams broadcastable to (B, R). Warns when the trials' spasticity model differs from
        the one the network was trained for (``config.model``)."""
        items = [params] if isinstance(params, ReflexParams) else list(params)
        models = {getattr(getattr(p, "params", p), "model", "custom") for p in items}
        foreign = sorted(models - {self.config.model, "custom", "batch"})
        if self.config.model != "custom" and foreign:
            warnings.warn(f"neural reflex trained for the {self.config.model!r} model is bound to {foreign} trials; "
                          "it conditions on their parameters but never saw that model", UserWarning, stacklevel=2)
        return BoundNeuralReflex(self, stack_condition(params, self.n_muscles, self.dtype, self.l_0.device))


class BoundNeuralReflex(nn.Module):
    """A :class:`NeuralReflex` bound to a (B, R, 6) condition: a
    :class:`~torchelbow.control.reflex.ReflexLaw` ``law(length, velocity, tension, state) ->
    (excitation (B, R) in [0, 1], state)``. Its parameters are the network's (shared, not copied).

    The state is the GRU's hidden state (B, R, gru_hidden) (``None`` for the MLP), from
    :meth:`initial_state`; the module keeps none itself, so one bound law serves any number of
    rollouts, checkpointed or compiled.
    """

    def __init__(self, net: NeuralReflex, condition: torch.Tensor):
        super().__init__()
        self.net = net
        self.condition = condition

    @property
    def muscles(self) -> tuple[str, ...]:
        return self.net.muscles

    @property
    def stateful(self) -> bool:
        return self.net.recurrent

    def _condition(self, B: int) -> torch.Tensor:
        cond = self.condition
        if cond.shape[0] not in (1, B):
            raise ValueError(f"the law is bound to {cond.shape[0]} trials but was called with a batch of {B}")
        return cond.expand(B, -1, -1)

    def initial_state(self, batch_size: int, dtype: torch.dtype | None = None, device=None) -> torch.Tensor | None:
        """Zero hidden state (B, R, gru_hidden) for the GRU, ``None`` for the MLP."""
        self._condition(batch_size)
        if not self.net.recurrent:
            return None
        return torch.zeros(batch_size, self.net.n_muscles, self.net.config.gru_hidden,
                           dtype=dtype or self.net.dtype, device=device or self.net.l_0.device)

    def forward(self, length: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor,
                state: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One step: excitation (B, R) and the next state (GRU hidden, or ``None``)."""
        B = length.shape[0]
        if state is not None and state.shape[0] != B:
            raise ValueError(f"the state is for a batch of {state.shape[0]}, the feedback for {B}")
        if self.net.recurrent and state is None:
            raise ValueError("a GRU law needs its state: start from initial_state(batch_size, dtype, device)")
        return self.net(length, velocity, force, self._condition(B), state)


class ConcatLaw(nn.Module):
    """Several reflex laws side by side on consecutive batch slices (e.g. one network per
    spasticity model type in one rollout): ``sizes[i]`` batch rows go to ``laws[i]``. A
    :class:`~torchelbow.control.reflex.ReflexLaw` whose state is the tuple of the laws' states."""

    def __init__(self, laws: Sequence[nn.Module], sizes: Sequence[int]):
        super().__init__()
        if len(laws) != len(sizes) or not laws:
            raise ValueError("ConcatLaw needs one size per law (and at least one law)")
        bad = [i for i, law in enumerate(laws) if not isinstance(law, ReflexLaw)]
        if bad:
            raise TypeError(f"ConcatLaw: law(s) {bad} are not ReflexLaws (initial_state, __call__(length, velocity, "
                            "force, state)); bind a NeuralReflex to its trials first")
        self.laws = nn.ModuleList(laws)
        self.sizes = [int(s) for s in sizes]

    def _check(self, B: int) -> None:
        if B != sum(self.sizes):
            raise ValueError(f"ConcatLaw expects a batch of {sum(self.sizes)}, got {B}")

    def initial_state(self, batch_size: int, dtype: torch.dtype, device) -> tuple:
        self._check(batch_size)
        return tuple(law.initial_state(n, dtype, device) for law, n in zip(self.laws, self.sizes))

    def forward(self, length, velocity, force, state: tuple) -> tuple[torch.Tensor, tuple]:
        self._check(length.shape[0])
        parts = zip(length.split(self.sizes), velocity.split(self.sizes), force.split(self.sizes), state)
        outs = [law(l, v, f, s) for law, (l, v, f, s) in zip(self.laws, parts)]
        return torch.cat([o[0] for o in outs], dim=0), tuple(o[1] for o in outs)


# --------------------------------------------------------------------------------------- policy
@dataclass(frozen=True)
class VoluntaryPolicyConfig:
    """Architecture of a :class:`VoluntaryPolicy`.

    hidden/layers/activation: the MLP. use_lengths / use_activation: feed the six muscle lengths
    (normalised by the buffers ``length_mean``/``length_scale``) and activations. n_muscles: 6.
    q_low/q_high: joint range (rad) used to normalise angles. qdot_scale: rad/s. bias_init: initial
    output bias (sigmoid(-3) ≈ 0.05, a relaxed start).
    """

    hidden: int = 64
    layers: int = 2
    activation: str = "tanh"
    use_lengths: bool = True
    use_activation: bool = True
    n_muscles: int = 6
    q_low: float = 0.0
    q_high: float = 2.26893
    qdot_scale: float = 5.0
    bias_init: float = -3.0

    def __post_init__(self) -> None:
        for name in ("hidden", "layers", "n_muscles"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"VoluntaryPolicyConfig.{name} must be an integer ≥ 1, got {v!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"VoluntaryPolicyConfig.activation must be one of {sorted(_ACTIVATIONS)}, "
                             f"got {self.activation!r}")
        if not (self.q_high > self.q_low and self.qdot_scale > 0):
            raise ValueError("VoluntaryPolicyConfig needs q_high > q_low and qdot_scale > 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VoluntaryPolicyConfig:
        return config_from_dict(cls, data, "VoluntaryPolicyConfig")


class VoluntaryPolicy(nn.Module):
    """Supraspinal controller: ``forward(target_q (B,), obs) -> excitation (B, M)`` in [0, 1].

    Inputs (normalised): target and current joint angle, their difference, qdot, and optionally
    the muscle lengths and activations. Stateless.
    """

    kind = "voluntary_policy"

    def __init__(self, config: VoluntaryPolicyConfig, length_mean: Sequence[float] | torch.Tensor | None = None,
                 length_scale: Sequence[float] | torch.Tensor | None = None,
                 dtype: torch.dtype = torch.float64, device=None):
        super().__init__()
        self.config = config
        M = config.n_muscles
        lm = torch.zeros(M) if length_mean is None else torch.as_tensor(length_mean).reshape(-1)
        ls = torch.ones(M) if length_scale is None else torch.as_tensor(length_scale).reshape(-1)
        if lm.shape != (M,) or ls.shape != (M,) or bool((ls <= 0).any()):
            raise ValueError(f"length_mean/length_scale must be (M={M},) with scale > 0")
        self.register_buffer("length_mean", lm.to(dtype=dtype, device=device).clone())
        self.register_buffer("length_scale", ls.to(dtype=dtype, device=device).clone())
        n_in = 4 + (M if config.use_lengths else 0) + (M if config.use_activation else 0)
        self.net = _mlp(n_in, config.hidden, config.layers, M, config.activation)
        with torch.no_grad():
            self.net[-1].bias.fill_(config.bias_init)
            self.net[-1].weight.mul_(0.1)
        self.to(dtype=dtype, device=device)

    @property
    def dtype(self) -> torch.dtype:
        return self.length_mean.dtype

    def _norm_q(self, q: torch.Tensor) -> torch.Tensor:
        c = self.config
        return 2 * (q - c.q_low) / (c.q_high - c.q_low) - 1

    def forward(self, target_q: torch.Tensor, obs: Observation) -> torch.Tensor:
        c = self.config
        target_q = torch.as_tensor(target_q, dtype=obs.q.dtype, device=obs.q.device).expand_as(obs.q)
        parts = [self._norm_q(target_q), self._norm_q(obs.q), (target_q - obs.q) * 2 / (c.q_high - c.q_low),
                 obs.qdot / c.qdot_scale]
        x = [torch.stack(parts, dim=-1)]
        if c.use_lengths:
            x.append((obs.muscle_length - self.length_mean) / self.length_scale)
        if c.use_activation:
            x.append(obs.act)
        return torch.sigmoid(self.net(torch.cat(x, dim=-1)))

    def as_drive(self, target_deg, gain: float | torch.Tensor = 1.0):
        """Supraspinal drive ``C``: ``f(obs) -> (B, M)`` moving to / holding the clinical elbow angle
        ``target_deg`` (180 = extended): a scalar, a (B,) tensor, or a callable ``t (B,) -> (B,)`` deg
        (e.g. a trajectory's reference, for a subject who follows the robot). ``gain`` scales the
        excitation (0 = relaxed; a scalar or (B,))."""

        def drive(obs: Observation) -> torch.Tensor:
            theta = target_deg(obs.time) if callable(target_deg) else target_deg
            theta = torch.as_tensor(theta, dtype=obs.q.dtype, device=obs.q.device)
            g = torch.as_tensor(gain, dtype=obs.q.dtype, device=obs.q.device)
            g = g.unsqueeze(-1) if g.ndim == 1 else g
            return g * self(clinical_deg_to_joint_rad(theta), obs)

        return drive


# --------------------------------------------------------------------------------------- checkpoints
_KINDS = {"neural_reflex": (NeuralReflex, NeuralReflexConfig), "voluntary_policy": (VoluntaryPolicy, VoluntaryPolicyConfig)}


def save_checkpoint(module: NeuralReflex | VoluntaryPolicy, path: str | Path,
                    config: NeuralReflexConfig | VoluntaryPolicyConfig | dict | None = None,
                    metadata: dict[str, Any] | None = None) -> Path:
    """Write ``module`` to ``path``: kind, architecture config, normaliser buffers, weights (float64
    and CPU in the file), and ``metadata`` (JSON-like, e.g. the training config and metrics).

    ``config``: the architecture config (default: ``module.config``); given, it must equal it.
    """
    if not isinstance(module, (NeuralReflex, VoluntaryPolicy)):
        raise TypeError(f"save_checkpoint takes a NeuralReflex or VoluntaryPolicy, got {type(module).__name__}")
    if config is not None:
        cfg_dict = config if isinstance(config, dict) else config.to_dict()
        if cfg_dict != module.config.to_dict():
            raise ValueError(f"config {cfg_dict} differs from the module's own config {module.config.to_dict()}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "kind": module.kind,
               "config": module.config.to_dict(), "dtype": str(module.dtype).replace("torch.", ""),
               "state_dict": state, "metadata": metadata or {}}
    torch.save(payload, path)
    return path


def load_checkpoint(path: str | Path, kind: str | None = None, dtype: torch.dtype | None = None,
                    device=None) -> tuple[NeuralReflex | VoluntaryPolicy, dict[str, Any]]:
    """Rebuild a module from a checkpoint; returns ``(module, metadata)``. ``kind``: expected kind
    (``"neural_reflex"``/``"voluntary_policy"``, ``None`` = any). ``dtype`` default: the stored one."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a torchelbow neural checkpoint (missing format={CHECKPOINT_FORMAT!r})")
    for key in ("kind", "config", "state_dict"):
        if key not in payload:
            raise CheckpointError(f"{path}: checkpoint is missing the {key!r} entry")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')} is not supported "
                              f"(expected {CHECKPOINT_VERSION})")
    k = payload["kind"]
    if k not in _KINDS:
        raise CheckpointError(f"{path}: unknown module kind {k!r}; expected one of {sorted(_KINDS)}")
    if kind is not None and k != kind:
        raise CheckpointError(f"{path}: checkpoint holds a {k!r}, expected a {kind!r}")
    cls, cfg_cls = _KINDS[k]
    config = config_from_dict(cfg_cls, payload["config"], f"{path}: {cfg_cls.__name__}")
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: state_dict must map names to tensors")
    stored = getattr(torch, str(payload.get("dtype", "float64")), torch.float64)
    dtype = dtype or stored
    if cls is NeuralReflex:
        missing = [n for n in ("l_0", "l_r", "v_max", "f_max") if n not in state]
        if missing:
            raise CheckpointError(f"{path}: checkpoint is missing the normaliser buffer(s) {missing}")
        norms = ReflexNormalizers(tuple(config.muscles), *(state[n].tolist() for n in ("l_0", "l_r", "v_max", "f_max")))
        try:
            module = NeuralReflex(config, norms, dtype=dtype, device=device)
        except ValueError as e:
            raise CheckpointError(f"{path}: {e}") from e
    else:
        module = VoluntaryPolicy(config, dtype=dtype, device=device)
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not match the architecture {config.to_dict()}: "
                              f"missing keys {missing}, unexpected keys {unexpected}")
    bad = [f"{n}: checkpoint {tuple(state[n].shape)} vs architecture {tuple(v.shape)}"
           for n, v in expected.items() if tuple(state[n].shape) != tuple(v.shape)]
    if bad:
        raise CheckpointError(f"{path}: weight shapes do not match the architecture: " + "; ".join(bad))
    nonfinite = [n for n, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if nonfinite:
        raise CheckpointError(f"{path}: checkpoint tensors contain NaN/inf: {nonfinite}")
    module.load_state_dict(state)
    module.to(dtype=dtype)
    return module, dict(payload.get("metadata") or {})


def load_reflex_checkpoint(path: str | Path, dtype: torch.dtype | None = None, device=None) -> NeuralReflex:
    """Load a :class:`NeuralReflex` saved by :func:`save_checkpoint` (bind it to trials to use it)."""
    module, _ = load_checkpoint(path, "neural_reflex", dtype, device)
    return module  # type: ignore[return-value]


def load_policy_checkpoint(path: str | Path, dtype: torch.dtype | None = None, device=None) -> VoluntaryPolicy:
    """Load a :class:`VoluntaryPolicy` saved by :func:`save_checkpoint`."""
    module, _ = load_checkpoint(path, "voluntary_policy", dtype, device)
    return module  # type: ignore[return-value]
