"""Train neural reflexes that stand in for the equation spasticity models (issue 5).

    python -m train.reflex --out DIR [--config cfg.json] [--field value ...]

Design
------
* **One network per model type** (length, velocity, force, hybrid) and architecture (``archs``), each
  **conditioned on the reflex parameters** (the six ReflexParams fields, per muscle; see :mod:`torchelbow.control.neural`). The gain is
  an input, so a network trained on G ∈ ``train_gains`` is evaluated at ``eval_gains`` it never saw.
  One network per type (rather than one for all types) keeps each function simple; the four
  networks still run as one batched rollout (:class:`~torchelbow.control.neural.ConcatLaw`).
* **Data**: one batched rollout of the equation models on every trial (train, held-out velocity,
  held-out gain) with the paper's protocol but short holds (``hold_before_s``/``hold_after_s``).
  The law's inputs/outputs are recorded by wrapping it (:class:`RecordingLaw`); only the *train*
  trials (train velocities × train gains) become imitation data.
* **Imitation** (cheap, no plant): MSE between the network's excitation and the equation's
  excitation ``clip(E, 0, 1)`` on the recorded delayed feedback, plus augmented copies labelled by
  the equation law (it can label any input): jittered feedback, and every recorded state relabelled
  at the *other training gains* (so that the gain dependence is pinned at every visited state; the
  held-out gains are never used). The GRU trains on windows of the recorded sequences with a
  burn-in.
* **Through the plant**: closed-loop rollouts of all train trials with the networks in the loop,
  truncated ``plant_ramp_s`` into the ramp, loss = mean over trials of the per-step squared
  resistance-torque error on the ramp, each trial normalised by its equation peak
  (``((T_nn - T_eq)/max(peak_eq, 1 Nm))^2``), gradients through the differentiable plant (Adam,
  gradient-norm clip). Trials that left the joint range are excluded. The best iterate is kept.
* **Evaluation**: one batched rollout of the networks on all trials vs the equation runs;
  per trial on the ramp (``StretchResult.on_ramp``): RMSE of resistance torque, peaks.

Metrics (``DIR/metrics.json``, issue 15): ``{"imitation": {model: {arch: {split: ...}}}, "from_torque": ...}``;
per split the worst ``reflex_rel_err`` (RMSE of the reflex torque ``T_s`` over the equation reflex's own
peak) and ``excitation_rel_err`` over the trials that neither saturated nor left the joint range and
whose reflex peak is ≥ 0.5 N·m, with the counts (see :mod:`train.evaluate`; the splits:
:func:`eval_groups`; learning from torque curves: :mod:`train.from_torque`).
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchelbow.control.neural import ConcatLaw, NeuralReflex, NeuralReflexConfig, PARAM_FIELDS, save_checkpoint, stack_condition
from torchelbow.conventions import n_steps
from torchelbow.sim.plant import ElbowPlant
from torchelbow.experiment.protocol import StretchProtocol, StretchResult, Trial, protocol_trajectory, run_stretch
from torchelbow.control.reflex import (
    SPASTICITY_MODELS,
    EquationReflex,
    ReflexConfig,
    ReflexNormalizers,
    ReflexParams,
    derive_normalizers,
    spasticity_preset,
)
from torchelbow.sim.rollout import LimitWarning

from .evaluate import compare_trial, passive_analysis, reflex_torque_all, slice_result as _slice_result, summarise_split
from .common import (
    ConfigError,
    Timer,
    TruncatedTrajectory,
    add_config_args,
    check_finite,
    config_to_json,
    load_config,
    seed_everything,
    write_json,
)

__all__ = ["ReflexTrainConfig", "RecordingLaw", "ImitationData", "make_protocol", "make_trials", "build_net",
           "equation_law", "mixed_law", "record_imitation", "train_imitation", "imitation_loss", "clipped_target_loss",
           "PlantLoss", "train_through_plant", "evaluate", "run", "main"]

MODEL_TYPES = tuple(m for m in SPASTICITY_MODELS if m != "none")


@dataclass(frozen=True)
class ReflexTrainConfig:
    """Everything ``python -m train.reflex`` does (defaults = the default configuration).

    Imitation trains on ``train_gains`` × ``train_thresholds`` × ``train_velocities`` (augmented
    copies relabelled at gains drawn *uniformly in [min, max] of train_gains* and thresholds drawn
    from ``train_thresholds``); the evaluation splits hold out gains outside that range, thresholds
    between the trained ones, velocities, the published profile's reflex timing and another delay.
    """

    models: tuple[str, ...] = MODEL_TYPES
    archs: tuple[str, ...] = ("mlp", "gru")
    train_gains: tuple[float, ...] = (1.0, 2.0)
    train_thresholds: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4)
    train_velocities: tuple[float, ...] = (20.0, 40.0, 60.0, 80.0)
    # held-out splits
    eval_gains: tuple[float, ...] = (0.5, 3.0)
    eval_thresholds: tuple[float, ...] = (0.15, 0.35)
    eval_velocities: tuple[float, ...] = (10.0, 50.0, 90.0)
    split_velocities: tuple[float, ...] = (30.0, 70.0)  # velocities of the gain/threshold/profile/delay splits
    eval_threshold: float = 0.1  # λ of the gain, velocity, profile and delay splits
    other_delay_s: float = 0.060  # the "another reflex delay" split
    other_period_s: float = 0.020  # the other profile (published): reflex every 20 ms (ZOH), no delay
    end_deg: float = 160.0  # the stretch ends here (80 -> end_deg); the normalisers are derived for it
    hold_before_s: float = 0.1
    hold_after_s: float = 0.1
    delay_s: float = 0.030
    # architecture
    hidden: int = 64
    layers: int = 3
    gru_hidden: int = 32
    activation: str = "relu"
    conditioning: str = "gain"
    # imitation
    imitation_steps: int = 1500
    imitation_batch: int = 1024
    imitation_lr: float = 3e-3
    jitter: float = 0.02  # std of the jitter, in normalised input units (x_l, x_v, x_f)
    augment_fraction: float = 0.5  # share of each batch jittered and relabelled at a random *train* gain/λ
    gru_window: int = 200
    gru_burn_in: int = 40
    # through the plant (0: imitation only)
    plant_iters: int = 0
    plant_lr: float = 2e-5
    plant_ramp_s: float = 0.5
    plant_velocities: tuple[float, ...] = ()  # empty: the train velocities
    plant_grad_clip: float = 1.0
    compile: bool = False  # run the through-the-plant rollouts with torch.compile (run_stretch(compile=True))
    imitation: bool = True  # False skips part 1 (imitation and its evaluation)
    # learning from torque curves (train.from_torque); False skips it
    from_torque: bool = True
    torque_velocities: tuple[float, ...] = (30.0, 60.0, 90.0)
    torque_eval_velocities: tuple[float, ...] = (10.0, 45.0, 75.0)
    torque_iters: int = 150  # the force patient's GRU needed more than 60 (held out 0.115 at 60, 0.045 at 150, constant step)
    torque_lr: float = 2e-2  # Adam, the from-torque networks
    torque_fit_iters: int = 40
    torque_end_deg: float = 150.0
    torque_mcpherson: bool = True
    # misc
    seed: int = 0
    threads: int = 1  # torch intra-op threads (0: torch's default). 1 is fastest for these small ops and
    # avoids a 5-10x slow-down when the 2 cores are shared with other processes
    evaluate: bool = True
    figure: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        unknown = [m for m in self.models if m not in MODEL_TYPES]
        if unknown or not self.models:
            raise ValueError(f"models must be a non-empty subset of {MODEL_TYPES}, got {list(self.models)}")
        if not self.archs or any(a not in ("mlp", "gru") for a in self.archs):
            raise ValueError(f"archs must be a non-empty subset of ('mlp', 'gru'), got {list(self.archs)}")
        for name in ("train_velocities", "train_gains", "train_thresholds"):
            if not getattr(self, name):
                raise ValueError(f"{name} must not be empty")
        for name in ("train_velocities", "eval_velocities", "split_velocities", "plant_velocities",
                     "torque_velocities", "torque_eval_velocities"):
            bad = [v for v in getattr(self, name) if not (math.isfinite(v) and v > 0)]
            if bad:
                raise ValueError(f"{name} must be > 0 deg/s, got {bad}")
        for name in ("train_gains", "eval_gains"):
            bad = [g for g in getattr(self, name) if not (math.isfinite(g) and g >= 0)]
            if bad:
                raise ValueError(f"{name} must be ≥ 0, got {bad}")
        for name in ("train_thresholds", "eval_thresholds"):
            bad = [x for x in getattr(self, name) if not 0 <= x <= 1]
            if bad:
                raise ValueError(f"{name} must lie in [0, 1], got {bad}")
        lo, hi = min(self.train_gains), max(self.train_gains)
        inside = [g for g in self.eval_gains if lo <= g <= hi]
        if inside:
            raise ValueError(f"eval_gains {inside} lie inside the trained gain range [{lo}, {hi}]: not held out")
        for a, b in (("train_thresholds", "eval_thresholds"), ("train_velocities", "eval_velocities"),
                     ("torque_velocities", "torque_eval_velocities")):
            overlap = set(getattr(self, a)) & set(getattr(self, b))
            if overlap:
                raise ValueError(f"{b} {sorted(overlap)} are also {a}: not held out")
        if not 0 <= self.eval_threshold <= 1:
            raise ValueError(f"eval_threshold must lie in [0, 1], got {self.eval_threshold}")
        for name in ("delay_s", "other_delay_s"):
            if not 0 <= getattr(self, name) <= 0.2:
                raise ValueError(f"{name} must lie in [0, 0.2] s, got {getattr(self, name)}")
        if not (math.isfinite(self.other_period_s) and self.other_period_s > 0):
            raise ValueError(f"other_period_s must be > 0 s, got {self.other_period_s}")
        for name in ("imitation_steps", "plant_iters", "threads", "gru_burn_in", "torque_iters", "torque_fit_iters"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)}")
        for name in ("imitation_batch", "gru_window"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        if self.gru_burn_in >= self.gru_window:
            raise ValueError(f"gru_burn_in ({self.gru_burn_in}) must be smaller than gru_window ({self.gru_window})")
        for name in ("imitation_lr", "plant_lr", "plant_ramp_s", "plant_grad_clip", "torque_lr"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (0 <= self.jitter and 0 <= self.augment_fraction <= 1):
            raise ValueError("jitter must be ≥ 0 and augment_fraction in [0, 1]")
        if not 90.0 <= self.end_deg <= 160.0:
            raise ValueError(f"end_deg must lie in [90, 160] deg, got {self.end_deg}")
        if not 90.0 <= self.torque_end_deg <= 160.0:
            raise ValueError(f"torque_end_deg must lie in [90, 160] deg, got {self.torque_end_deg}")
        # architecture fields are checked by NeuralReflexConfig
        for arch in self.archs:
            self.net_config("custom", arch)

    def net_config(self, model: str, arch: str = "mlp") -> NeuralReflexConfig:
        return NeuralReflexConfig(arch=arch, hidden=self.hidden, layers=self.layers, gru_hidden=self.gru_hidden,
                                  activation=self.activation, conditioning=self.conditioning, model=model)


# ------------------------------------------------------------------------------------ building blocks
def make_protocol(cfg: ReflexTrainConfig, plant: ElbowPlant) -> tuple[StretchProtocol, ReflexNormalizers]:
    """The training protocol (paper defaults except the holds, the end angle and the delay) with its
    derived normalisers fixed explicitly (the networks store the same ones)."""
    base = StretchProtocol(end_deg=cfg.end_deg)
    norms = derive_normalizers(plant, base.reflex.muscles, base.start_deg, base.end_deg)
    return StretchProtocol(end_deg=cfg.end_deg, hold_before_s=cfg.hold_before_s, hold_after_s=cfg.hold_after_s,
                           reflex=ReflexConfig(delay_s=cfg.delay_s), normalizers=norms), norms


def make_trials(models: Sequence[str], gains: Sequence[float], velocities: Sequence[float],
                threshold: float | Sequence[float]) -> list[Trial]:
    """model-major, then gain, then threshold, then velocity (contiguous per model, as ConcatLaw needs)."""
    lams = [float(threshold)] if isinstance(threshold, (int, float)) else [float(x) for x in threshold]
    return [Trial(spasticity_preset(m, float(g), lam), float(v), f"{m} G={g:g} λ={lam:g} v={v:g}")
            for m in models for g in gains for lam in lams for v in velocities]


def build_net(cfg: ReflexTrainConfig, model: str, norms: ReflexNormalizers, dtype=torch.float64,
              arch: str = "mlp") -> NeuralReflex:
    return NeuralReflex(cfg.net_config(model, arch), norms, dtype=dtype)


def _params_from_condition(condition: torch.Tensor) -> ReflexParams:
    return ReflexParams(**{name: condition[..., i] for i, name in enumerate(PARAM_FIELDS)}, model="batch")


def equation_law(condition: torch.Tensor, norms: ReflexNormalizers) -> EquationReflex:
    """The equation law E5–E9 for a (B, R, 6) condition."""
    return EquationReflex(_params_from_condition(condition), norms, dtype=condition.dtype, device=condition.device)


class RecordingLaw(nn.Module):
    """Wraps a reflex law (a :class:`~torchelbow.control.reflex.ReflexLaw`, and one itself) and stores
    every call's inputs and output (detached): after a rollout, :meth:`stacked` gives (B, calls, R)
    tensors of length, velocity, force and excitation."""

    def __init__(self, law):
        super().__init__()
        self.law = law
        self.calls: list[tuple[torch.Tensor, ...]] = []

    def initial_state(self, batch_size, dtype, device):
        return self.law.initial_state(batch_size, dtype, device)

    def forward(self, length, velocity, force, state):
        out, state = self.law(length, velocity, force, state)
        self.calls.append(tuple(x.detach() for x in (length, velocity, force, out)))
        return out, state

    def stacked(self) -> dict[str, torch.Tensor]:
        if not self.calls:
            raise ValueError("the recording law was never called")
        names = ("length", "velocity", "force", "excitation")
        return {n: torch.stack([c[i] for c in self.calls], dim=1) for i, n in enumerate(names)}


def mixed_law(trials: Sequence[Trial], keys: Sequence[str], nets: dict[str, NeuralReflex],
              norms: ReflexNormalizers, dtype=torch.float64) -> ConcatLaw:
    """One law for a batch: trial ``b`` uses ``nets[keys[b]]`` or the equations for key ``"eq"``
    (contiguous runs of equal keys become one sub-law)."""
    R = len(norms.muscles)
    laws, sizes, start = [], [], 0
    while start < len(trials):
        end = start
        while end < len(trials) and keys[end] == keys[start]:
            end += 1
        cond = stack_condition(trials[start:end], R, dtype)
        laws.append(equation_law(cond, norms) if keys[start] == "eq" else nets[keys[start]].bind(trials[start:end]))
        sizes.append(end - start)
        start = end
    return ConcatLaw(laws, sizes)


@dataclass
class ImitationData:
    """Feedback → excitation pairs. length/velocity/force/target: (N, T, R); condition (N, R, 6);
    mask (N, T) valid steps; model: (N,) model type per sequence."""

    length: torch.Tensor
    velocity: torch.Tensor
    force: torch.Tensor
    target: torch.Tensor
    condition: torch.Tensor
    mask: torch.Tensor
    models: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in ("length", "velocity", "force", "target", "condition"):
            check_finite(f"imitation data '{name}'", getattr(self, name))
        N, T, R = self.length.shape
        for name in ("velocity", "force", "target"):
            if getattr(self, name).shape != (N, T, R):
                raise ValueError(f"imitation data '{name}' must have shape {(N, T, R)}, got "
                                 f"{tuple(getattr(self, name).shape)}")
        if self.condition.shape != (N, R, len(PARAM_FIELDS)):
            raise ValueError(f"imitation data 'condition' must have shape {(N, R, len(PARAM_FIELDS))}, "
                             f"got {tuple(self.condition.shape)}")
        if self.mask.shape != (N, T) or self.mask.dtype != torch.bool:
            raise ValueError(f"imitation data 'mask' must be a bool tensor of shape {(N, T)}")
        if not bool(self.mask.any()):
            raise ValueError("imitation data has no valid samples")
        if bool(((self.target < 0) | (self.target > 1)).any()):
            raise ValueError("imitation data 'target' must lie in [0, 1] (clipped excitation)")

    def select(self, model: str) -> ImitationData:
        idx = [i for i, m in enumerate(self.models) if m == model]
        if not idx:
            raise ValueError(f"no imitation data for model {model!r}; have {sorted(set(self.models))}")
        i = torch.tensor(idx)
        return ImitationData(self.length[i], self.velocity[i], self.force[i], self.target[i], self.condition[i],
                             self.mask[i], [model] * len(idx))

    @property
    def n_samples(self) -> int:
        return int(self.mask.sum())


def record_imitation(result: StretchResult, recorder: RecordingLaw, trial_index: Sequence[int],
                     period_steps: int = 1) -> ImitationData:
    """Imitation data of the trials ``trial_index`` of a recorded equation run (target = the
    equation's excitation clipped to [0, 1], as the ReflexLoop applies it with C = 0). With a ZOH
    period the recorded pairs include the steps whose output the loop discards: they are valid
    input → output pairs of the (memoryless) law all the same."""
    rec = recorder.stacked()
    idx = torch.as_tensor(list(trial_index))
    calls = rec["length"].shape[1]
    # the ReflexLoop calls the law every plant step (also with a ZOH period, whose output it then
    # holds); an older loop called it once per update: map calls to steps either way
    T = result.record.q.shape[1]
    step_of_call = torch.arange(calls) * (1 if calls == T else period_steps)
    mask = step_of_call.unsqueeze(0) < result.n_steps[idx].unsqueeze(1)
    cond = stack_condition([result.trials[i] for i in trial_index], rec["length"].shape[2], rec["length"].dtype)
    return ImitationData(rec["length"][idx], rec["velocity"][idx], rec["force"][idx],
                         rec["excitation"][idx].clamp(0.0, 1.0), cond, mask,
                         [result.trials[i].params.model for i in trial_index])


def imitation_loss(net: NeuralReflex, data: ImitationData) -> float:
    """MSE over every valid sample (no jitter)."""
    with torch.no_grad():
        out, _ = net.sequence(data.length, data.velocity, data.force, data.condition)
        err = (out - data.target) ** 2
        return float(err[data.mask].mean())


def clipped_target_loss(raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample squared error of ``clip(raw, 0, 1)`` against a target in [0, 1] that keeps a
    gradient where the clip would kill it: ``relu(raw)^2`` where the target is 0, ``relu(1-raw)^2``
    where it is 1, ``(raw - target)^2`` in between. Zero exactly where ``clip(raw) == target``.
    (With the plain clipped MSE, a unit whose output starts below 0 where the target is small but
    positive gets only the clip's leak gradient and stays dead.)"""
    lo, hi = target <= 0, target >= 1
    return torch.where(lo, torch.relu(raw) ** 2, torch.where(hi, torch.relu(1 - raw) ** 2, (raw - target) ** 2))


def _jitter(net: NeuralReflex, length, velocity, force, scale: float, generator):
    """Jittered feedback (normalised noise of std ``scale``), force kept ≥ 0."""
    def noise(x):
        return torch.randn(x.shape, generator=generator, dtype=x.dtype)
    length = length + scale * net.l_r * noise(length)
    velocity = velocity + scale * net.v_max * noise(velocity)
    force = (force + scale * net.f_max * noise(force)).clamp(min=0.0)
    return length, velocity, force


def _regain(condition: torch.Tensor, gains: torch.Tensor | None, generator, gain_range: tuple[float, float] | None = None,
            thresholds: torch.Tensor | None = None) -> torch.Tensor:
    """The condition (n, ..., R, 6) with its model gain G (every nonzero gain field) replaced per
    row by a gain drawn uniformly in ``gain_range`` (or from the values ``gains``), and, with
    ``thresholds``, the thresholds of those feedback types by one drawn from ``thresholds`` (the
    spasticity presets use one G and one λ for all their active feedback types). Gains stay as
    they are when neither ``gains`` nor ``gain_range`` is given."""
    n = condition.shape[0]
    shape = (n, *([1] * (condition.ndim - 1)))
    G = len(ReflexParams.GAINS)
    if gain_range is None and gains is None:
        new = None
    elif gain_range is not None:
        lo, hi = gain_range
        new = lo + (hi - lo) * torch.rand(n, generator=generator, dtype=condition.dtype)
    else:
        new = gains[torch.randint(len(gains), (n,), generator=generator)].to(condition.dtype)
    g, lam = condition[..., :G], condition[..., G:]
    active = g > 0
    if new is not None:
        g = torch.where(active, new.reshape(shape).expand_as(g), g)
    if thresholds is not None:
        new_lam = thresholds[torch.randint(len(thresholds), (n,), generator=generator)].to(condition.dtype)
        lam = torch.where(active, new_lam.reshape(shape).expand_as(lam), lam)
    return torch.cat([g, lam], dim=-1)


def train_imitation(net: NeuralReflex, data: ImitationData, norms: ReflexNormalizers, *, steps: int,
                    batch: int, lr: float, jitter: float = 0.0, augment_fraction: float = 0.0,
                    relabel_gains: Sequence[float] | None = None, relabel_gain_range: bool = False,
                    relabel_thresholds: Sequence[float] | None = None, window: int = 200, burn_in: int = 40,
                    generator: torch.Generator | None = None, progress: bool = False,
                    desc: str = "imitation") -> list[float]:
    """Supervised training on feedback → excitation pairs; returns the loss per step.

    MLP: minibatches of ``batch`` (trial, step) samples (all R muscles each). GRU: ``batch // window``
    windows of ``window`` steps (at least 4), from random offsets (a quarter at offset 0), loss
    after ``burn_in`` steps (from the start for windows at offset 0).

    Augmentation (an ``augment_fraction`` of each batch), labelled with the equation law, which
    can label any input: the feedback jittered by ``jitter`` (normalised units), and the gain
    replaced by one of ``relabel_gains`` (use the *training* gains only, so that held-out gains stay
    held out) — or, with ``relabel_gain_range``, by one drawn uniformly in their [min, max] — and
    the threshold by one of ``relabel_thresholds`` (the trained ones: values between stay held out). Relabelling gives every visited state a label at every training gain; without it
    a state seen at one gain only leaves the gain dependence there undetermined.
    """
    from tqdm.auto import tqdm

    g = generator or torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1), eta_min=lr * 0.03)
    N, T, R = data.length.shape
    valid = data.mask.nonzero()  # (S, 2)
    lengths = data.mask.sum(1)
    gains = torch.as_tensor(list(relabel_gains), dtype=data.length.dtype) if relabel_gains else None
    g_range = (min(relabel_gains), max(relabel_gains)) if relabel_gains and relabel_gain_range else None
    lams = torch.as_tensor(list(relabel_thresholds), dtype=data.length.dtype) if relabel_thresholds else None
    augment = augment_fraction > 0 and (jitter > 0 or gains is not None or lams is not None)
    losses: list[float] = []
    net.train()
    bar = tqdm(range(steps), desc=desc, disable=not progress, leave=False, mininterval=1.0)
    for _ in bar:
        if not net.recurrent:
            pick = valid[torch.randint(len(valid), (batch,), generator=g)]
            n, t = pick[:, 0], pick[:, 1]
            l, v, f, y, c = data.length[n, t], data.velocity[n, t], data.force[n, t], data.target[n, t], data.condition[n]
            m = torch.ones_like(y, dtype=torch.bool)
            c_eq = c
            rows = batch
        else:
            nb = max(4, batch // window)
            n = torch.randint(N, (nb,), generator=g)
            W = min(window, T)
            span = (lengths[n] - W).clamp(min=0)
            start = (torch.rand(nb, generator=g, dtype=torch.float64) * (span + 1)).floor().long()
            start = torch.where(torch.rand(nb, generator=g) < 0.25, torch.zeros_like(start), start)
            t = (start.unsqueeze(1) + torch.arange(W).unsqueeze(0)).clamp(max=T - 1)  # (nb, W)
            nn_ = n.unsqueeze(1).expand_as(t)
            l, v, f, y = data.length[nn_, t], data.velocity[nn_, t], data.force[nn_, t], data.target[nn_, t]
            c = data.condition[n]
            m = data.mask[nn_, t] & ((torch.arange(W).unsqueeze(0) >= burn_in) | (start.unsqueeze(1) == 0))
            m = m.unsqueeze(-1).expand_as(y)
            rows = nb
        if augment:
            k = int(round(rows * augment_fraction))
            lk, vk, fk, ck = l[:k], v[:k], f[:k], c[:k]
            if jitter > 0:
                lk, vk, fk = _jitter(net, lk, vk, fk, jitter, g)
            if gains is not None or lams is not None:
                ck = _regain(ck, gains, g, g_range, lams)
            law_c = ck if not net.recurrent else ck.unsqueeze(1)
            yk = equation_law(law_c, norms).excitation(lk, vk, fk).clamp(0.0, 1.0)
            l, v, f = torch.cat([lk, l[k:]]), torch.cat([vk, v[k:]]), torch.cat([fk, f[k:]])
            y, c = torch.cat([yk, y[k:]]), torch.cat([ck, c[k:]])
        if not net.recurrent:
            raw, _ = net(l, v, f, c, clip=False)
        else:
            raw, _ = net.sequence(l, v, f, c, clip=False)
        loss = clipped_target_loss(raw, y)[m].mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress and len(losses) % 50 == 0:
            bar.set_postfix(loss=f"{sum(losses[-50:]) / 50:.2e}")
    net.eval()
    return losses


# ------------------------------------------------------------------------------------ through the plant
class PlantLoss:
    """Closed-loop loss of the networks on ``trials`` against equation torques.

    The rollout is truncated ``ramp_s`` into the ramp (:class:`~train.common.TruncatedTrajectory`);
    ``eq_torque`` (B, ≥T) is the equation run's resistance torque on the same trials and protocol
    (its first T steps are what a truncated equation run gives: the rollout is causal).
    """

    def __init__(self, trials: Sequence[Trial], protocol: StretchProtocol, plant: ElbowPlant,
                 norms: ReflexNormalizers, eq_result: StretchResult, eq_index: Sequence[int], ramp_s: float,
                 compile: bool = False):
        self.compile = compile
        self.trials = list(trials)
        self.protocol = protocol
        self.plant = plant
        self.norms = norms
        vel = tuple(t.velocity_deg_s for t in self.trials)
        full = protocol_trajectory(protocol, vel)  # the ramp the equation run eq_result used
        self.trajectory = TruncatedTrajectory(full, protocol.hold_before_s + ramp_s)
        h = plant.timestep
        self.n_steps = n_steps(float(self.trajectory.duration_s().max()), h)
        idx = torch.as_tensor(list(eq_index))
        if eq_result.record.q.shape[1] < self.n_steps:
            raise ValueError("the equation run is shorter than the truncated rollout")
        self.eq_torque = eq_result.resistance_torque_nm[idx, : self.n_steps].detach()
        mask = eq_result.on_ramp[idx, : self.n_steps]
        q = eq_result.record.q[idx, : self.n_steps]
        lo, hi = plant.q_range
        self.excluded = ((q < lo) | (q > hi)).any(dim=1)
        self.mask = mask & ~self.excluded.unsqueeze(1)
        peak = torch.where(self.mask, self.eq_torque.abs(), torch.zeros_like(self.eq_torque)).amax(dim=1)
        self.scale = peak.clamp(min=1.0)
        self.last_result: StretchResult | None = None

    def __call__(self, nets: dict[str, NeuralReflex]) -> torch.Tensor:
        keys = [t.params.model for t in self.trials]
        law = mixed_law(self.trials, keys, nets, self.norms, self.plant.dtype)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LimitWarning)
            result = run_stretch(self.trials, self.protocol, plant=self.plant, law=law, trajectory=self.trajectory,
                                 **({"compile": True} if self.compile else {}))
        self.last_result = result
        T = min(result.record.q.shape[1], self.n_steps)
        err = ((result.resistance_torque_nm[:, :T] - self.eq_torque[:, :T]) / self.scale.unsqueeze(1)) ** 2
        m = self.mask[:, :T]
        per_trial = torch.where(m, err, torch.zeros_like(err)).sum(1) / m.sum(1).clamp(min=1)
        use = m.any(1)
        return per_trial[use].mean()


def train_through_plant(nets: dict[str, NeuralReflex], loss_fn: PlantLoss, *, iters: int, lr: float,
                        grad_clip: float = 1.0, progress: bool = False) -> list[float]:
    """Adam on the networks through closed-loop rollouts; keeps the best iterate (the loss is
    evaluated once more after the last step). Returns the loss per evaluation (iters + 1)."""
    from tqdm.auto import tqdm

    params = [p for net in nets.values() for p in net.parameters()]
    opt = torch.optim.Adam(params, lr=lr)
    history: list[float] = []
    best = (math.inf, None)
    bar = tqdm(range(iters + 1), desc="through the plant", disable=not progress, leave=False)
    for it in bar:
        last = it == iters
        with torch.set_grad_enabled(not last):
            loss = loss_fn(nets)
        value = float(loss.detach())
        history.append(value)
        if math.isfinite(value) and value < best[0]:
            best = (value, {k: copy.deepcopy(n.state_dict()) for k, n in nets.items()})
        bar.set_postfix(loss=f"{value:.3e}", best=f"{best[0]:.3e}")
        if last:
            break
        if not math.isfinite(value):
            break
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
        opt.step()
    if best[1] is not None:
        for k, n in nets.items():
            n.load_state_dict(best[1][k])
    return history


# ------------------------------------------------------------------------------------ evaluation
@dataclass
class EvalGroup:
    """Trials of one protocol evaluated together: ``splits[b]`` names the split of ``trials[b]``."""

    name: str
    protocol: StretchProtocol
    trials: list[Trial]
    splits: list[str]


def eval_groups(cfg: ReflexTrainConfig, protocol: StretchProtocol) -> list[EvalGroup]:
    """The evaluation trials, model-major within each protocol (see the module docstring):

    * ``train``: trained gains × the extreme trained thresholds at one trained velocity (in distribution);
    * ``heldout_gain``: ``eval_gains`` (outside the trained range) at ``split_velocities``;
    * ``heldout_threshold``: ``eval_thresholds`` at the middle of the trained gain range;
    * ``heldout_velocity``: trained gains at ``eval_velocities``;
    * ``other_profile``: trained gains at ``split_velocities`` with the published profile's reflex
      timing (update every ``other_period_s`` with a zero-order hold, no delay);
    * ``other_delay``: the same trials with a reflex delay of ``other_delay_s``.
    """
    lam = cfg.eval_threshold
    g_mid = 0.5 * (min(cfg.train_gains) + max(cfg.train_gains))
    v_train = [cfg.train_velocities[len(cfg.train_velocities) // 2]]
    lam_train = sorted({min(cfg.train_thresholds), max(cfg.train_thresholds)})
    main_sets = [("train", cfg.train_gains, lam_train, v_train),
                 ("heldout_gain", cfg.eval_gains, [lam], cfg.split_velocities),
                 ("heldout_threshold", [g_mid], cfg.eval_thresholds, cfg.split_velocities),
                 ("heldout_velocity", cfg.train_gains, [lam], cfg.eval_velocities)]
    groups = []

    def group(name, proto, sets):
        trials, splits = [], []
        for m in cfg.models:
            for split, gains, lams, vels in sets:
                if not gains or not lams or not vels:
                    continue
                ts = make_trials([m], gains, vels, lams)
                trials += ts
                splits += [split] * len(ts)
        if trials:
            groups.append(EvalGroup(name, proto, trials, splits))

    group("training protocol", protocol, main_sets)
    other = replace(protocol, reflex=replace(protocol.reflex, delay_s=0.0, period_s=cfg.other_period_s))
    group("published reflex timing", other, [("other_profile", cfg.train_gains, [lam], cfg.split_velocities)])
    delayed = replace(protocol, reflex=replace(protocol.reflex, delay_s=cfg.other_delay_s))
    group(f"delay {cfg.other_delay_s * 1e3:g} ms", delayed,
          [("other_delay", cfg.train_gains, [lam], cfg.split_velocities)])
    return groups


SPLITS = ("train", "heldout_gain", "heldout_threshold", "heldout_velocity", "other_profile", "other_delay")


def evaluate_group(group: EvalGroup, nets: dict[str, dict[str, NeuralReflex]], plant: ElbowPlant,
                   norms: ReflexNormalizers) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Equation run and one batched run of every (arch, model) network on the group's trials;
    per-trial rows (:func:`train.evaluate.compare_trial`) and the runs (for the figure)."""
    archs = list(nets)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", LimitWarning)
        passive = passive_analysis(group.protocol, [t.velocity_deg_s for t in group.trials], plant)
        eq = run_stretch(group.trials, group.protocol, plant=plant)
        # all architectures in one batch: arch-major copies of the trials
        trials = [t for _ in archs for t in group.trials]
        keys = [f"{a}:{t.params.model}" for a in archs for t in group.trials]
        flat = {f"{a}:{m}": net for a, by in nets.items() for m, net in by.items()}
        nn_all = run_stretch(trials, group.protocol, plant=plant, law=mixed_law(trials, keys, flat, norms, plant.dtype))
    B = len(group.trials)
    rows = []
    for k, arch in enumerate(archs):
        nn_k = _slice_result(nn_all, k * B, (k + 1) * B)
        ts_eq, ts_nn = reflex_torque_all(passive, eq), reflex_torque_all(passive, nn_k)
        for b, (t, split) in enumerate(zip(group.trials, group.splits)):
            r = compare_trial(passive, eq, nn_k, b, ts_eq, ts_nn)
            r.update(model=t.params.model, arch=arch, split=split, group=group.name, velocity_deg_s=t.velocity_deg_s,
                     gain=_gain_of(t.params), threshold=_threshold_of(t.params), label=t.label)
            rows.append(r)
    return rows, {"eq": eq, "nn": nn_all, "passive": passive, "archs": archs}


def imitation_metrics(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{model: {arch: {split: summary}}}`` (issue 15's schema; :func:`train.evaluate.summarise_split`)."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(r["model"], {}).setdefault(r["arch"], {})
    for m, by in out.items():
        for a in by:
            for s in SPLITS:
                sel = [r for r in rows if r["model"] == m and r["arch"] == a and r["split"] == s]
                if sel:
                    by[a][s] = summarise_split(sel)
    return out


def _gain_of(p: ReflexParams) -> float:
    d = p.as_dict()
    return float(max(d["gain_length"], d["gain_velocity"], d["gain_force"]))


def _threshold_of(p: ReflexParams) -> float:
    d = p.as_dict()
    for g, lam in zip(ReflexParams.GAINS, ReflexParams.THRESHOLDS):
        if d[g] != 0:
            return float(d[lam])
    return 0.0


def plot_imitation(path: Path, group: EvalGroup, runs: dict[str, Any]) -> None:
    """Reflex torque ``T_s`` vs angle on the ramp: rows = models, columns = the group's splits ×
    architectures; solid = equation, dashed = learned."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eq, nn_all, passive, archs = runs["eq"], runs["nn"], runs["passive"], runs["archs"]
    models = list(dict.fromkeys(t.params.model for t in group.trials))
    splits = list(dict.fromkeys(group.splits))
    cols = [(s, a) for s in splits for a in archs]
    fig, axs = plt.subplots(len(models), len(cols), figsize=(3.6 * len(cols), 2.8 * len(models)), squeeze=False)
    B = len(group.trials)
    ts_eq_all, ts_nn_all = reflex_torque_all(passive, eq), reflex_torque_all(passive, nn_all)
    for b, (t, s) in enumerate(zip(group.trials, group.splits)):
        m_eq = eq.on_ramp[b].cpu().numpy()
        ang = eq.angle_deg[b].cpu().numpy()
        ts = ts_eq_all[b, : int(eq.n_steps[b])]
        for k, a in enumerate(archs):
            ax = axs[models.index(t.params.model), cols.index((s, a))]
            n = int(eq.n_steps[b])
            line, = ax.plot(ang[:n][m_eq[:n]], ts[m_eq[:n]], lw=1.2,
                            label=f"G={_gain_of(t.params):g} λ={_threshold_of(t.params):g} {t.velocity_deg_s:g}°/s")
            j = k * B + b
            m_nn = nn_all.on_ramp[j].cpu().numpy()
            n2 = int(nn_all.n_steps[j])
            ts_nn = ts_nn_all[j, :n2]
            ax.plot(nn_all.angle_deg[j].cpu().numpy()[:n2][m_nn[:n2]], ts_nn[m_nn[:n2]], "--", lw=1.0,
                    color=line.get_color())
    for i, model in enumerate(models):
        for j, (s, a) in enumerate(cols):
            ax = axs[i, j]
            ax.set_title(f"{model} {a}: {s}", fontsize=8)
            ax.set_xlabel("elbow angle (deg)", fontsize=7)
            ax.set_ylabel("reflex torque T_s (N·m)", fontsize=7)
            ax.tick_params(labelsize=6)
            ax.legend(fontsize=5)
    fig.suptitle(f"{group.name}: solid equation, dashed learned", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ------------------------------------------------------------------------------------ pipeline
def train_imitation_nets(cfg: ReflexTrainConfig, protocol: StretchProtocol, plant: ElbowPlant,
                         norms: ReflexNormalizers, gen: torch.Generator, timer: Timer, log=print
                         ) -> tuple[dict[str, dict[str, NeuralReflex]], dict[str, Any]]:
    """Record the equation runs of the training trials, then train one network per (arch, model) by
    imitation (and through the plant with ``plant_iters``). Returns ``({arch: {model: net}}, history)``."""
    models = list(cfg.models)
    trials = make_trials(models, cfg.train_gains, cfg.train_velocities, cfg.train_thresholds)
    log(f"[train.reflex] imitation data: {len(trials)} equation trials in one rollout ...", flush=True)
    with timer("equation_rollout_s"), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", LimitWarning)
        R = len(norms.muscles)
        recorder = RecordingLaw(equation_law(stack_condition(trials, R, plant.dtype), norms))
        eq_result = run_stretch(trials, protocol, plant=plant, law=recorder)
    period = 1 if protocol.reflex.period_s is None else round(protocol.reflex.period_s / plant.timestep)
    index = list(range(len(trials)))
    data = record_imitation(eq_result, recorder, index, period)
    del recorder
    log(f"  equation rollout: {timer.sections['equation_rollout_s']:.1f} s, {data.n_samples} imitation samples "
        f"x {R} muscles", flush=True)
    nets: dict[str, dict[str, NeuralReflex]] = {}
    history: dict[str, Any] = {}
    with timer("imitation_s"):
        for arch in cfg.archs:
            nets[arch] = {}
            for m in models:
                torch.manual_seed(cfg.seed + models.index(m) + 1 + 100 * cfg.archs.index(arch))
                net = build_net(cfg, m, norms, plant.dtype, arch)
                d = data.select(m)
                before = imitation_loss(net, d)
                losses = train_imitation(net, d, norms, steps=cfg.imitation_steps, batch=cfg.imitation_batch,
                                         lr=cfg.imitation_lr, jitter=cfg.jitter, augment_fraction=cfg.augment_fraction,
                                         relabel_gains=cfg.train_gains, relabel_gain_range=True,
                                         relabel_thresholds=cfg.train_thresholds,
                                         window=cfg.gru_window, burn_in=cfg.gru_burn_in, generator=gen,
                                         progress=cfg.progress, desc=f"imitation {arch} {m}")
                after = imitation_loss(net, d)
                history[f"{arch}:{m}"] = {"mse_before": before, "mse_after": after, "curve": losses[::50]}
                log(f"  imitation {arch} {m}: excitation MSE {before:.3e} -> {after:.3e}", flush=True)
                nets[arch][m] = net
    if cfg.plant_iters > 0:
        pvel = set(cfg.plant_velocities or cfg.train_velocities)
        pidx = [i for i in index if trials[i].velocity_deg_s in pvel]
        ploss = PlantLoss([trials[i] for i in pidx], protocol, plant, norms, eq_result, pidx, cfg.plant_ramp_s,
                          compile=cfg.compile)
        with timer("through_plant_s"):
            for arch in cfg.archs:
                h = train_through_plant(nets[arch], ploss, iters=cfg.plant_iters, lr=cfg.plant_lr,
                                        grad_clip=cfg.plant_grad_clip, progress=cfg.progress)
                history[f"{arch}:plant"] = h
                log(f"  through the plant ({arch}): normalised torque MSE {h[0]:.3e} -> best {min(h):.3e}", flush=True)
    return nets, history


def run(cfg: ReflexTrainConfig, out: str | Path) -> dict[str, Any]:
    """The whole pipeline; writes ``out/metrics.json`` (issue 15's schema), ``out/trials.json`` (every
    evaluated trial), ``out/imitation_<group>.png``, the from-torque outputs (:mod:`train.from_torque`),
    ``out/checkpoints/<arch>_<model>.pt``, ``out/config.json``, ``out/history.json``. Returns the summary."""
    out = Path(out)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    gen = seed_everything(cfg.seed)
    timer = Timer()
    write_json(out / "config.json", config_to_json(cfg))
    plant = ElbowPlant(gravity=False)
    protocol, norms = make_protocol(cfg, plant)
    log = print
    nets, history = train_imitation_nets(cfg, protocol, plant, norms, gen, timer, log) if cfg.imitation else ({}, {})
    for arch, by in nets.items():
        for m, net in by.items():
            save_checkpoint(net, out / "checkpoints" / f"{arch}_{m}.pt",
                            metadata={"train_config": config_to_json(cfg), "model": m, "arch": arch,
                                      "train_gains": list(cfg.train_gains),
                                      "train_thresholds": list(cfg.train_thresholds),
                                      "train_velocities": list(cfg.train_velocities)})
    metrics: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []
    if cfg.evaluate and cfg.imitation:
        with timer("evaluation_s"):
            for k, group in enumerate(eval_groups(cfg, protocol)):
                log(f"  evaluating '{group.name}': {len(group.trials)} trials x {len(nets)} architectures", flush=True)
                g_rows, runs = evaluate_group(group, nets, plant, norms)
                rows += g_rows
                if cfg.figure:
                    plot_imitation(out / f"imitation_{k}_{group.name.replace(' ', '_')}.png", group, runs)
        metrics["imitation"] = imitation_metrics(rows)
    if cfg.from_torque:
        from .from_torque import run_from_torque

        with timer("from_torque_s"):
            ft, ft_rows = run_from_torque(cfg, plant, out, log=log)
        metrics["from_torque"] = ft
        rows += ft_rows
    summary: dict[str, Any] = {"history": history, "metrics": metrics}
    summary["timing_s"] = timer.as_dict()
    metrics["timing_s"] = summary["timing_s"]
    write_json(out / "metrics.json", metrics)
    write_json(out / "trials.json", rows)
    write_json(out / "history.json", {"history": history, "timing_s": summary["timing_s"]})
    if "imitation" in metrics:
        log(format_table(metrics["imitation"]))
    log(f"[train.reflex] wall times: {summary['timing_s']}", flush=True)
    return summary


def _fmt(x: float | None, spec: str = "7.3f") -> str:
    return format(x, spec) if x is not None else " " * (int(spec.split(".")[0]) - 1) + "-"


def format_table(metrics: dict) -> str:
    lines = [f"{'model':<9} {'arch':<4} {'split':<18} {'Ts err':>7} {'exc err':>7} {'small':>5} {'sat':>7}"]
    for m, by_arch in metrics.items():
        for a, by in by_arch.items():
            for s, v in by.items():
                lines.append(f"{m:<9} {a:<4} {s:<18} {_fmt(v['reflex_rel_err'])} {_fmt(v['excitation_rel_err'])} "
                             f"{v['n_small_reflex']:>5} {v['n_saturated'] + v['n_out_of_range']:>3}/{v['n_trials']:<3}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.reflex", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--config", help="JSON file of ReflexTrainConfig fields (CLI options override it)")
    add_config_args(parser, ReflexTrainConfig)
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if k not in ("out", "config")}
    try:
        cfg = load_config(ReflexTrainConfig, args.config, overrides)
    except ConfigError as e:
        parser.error(str(e))
    run(cfg, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
