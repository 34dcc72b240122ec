"""Train neural reflexes that stand in for the equation spasticity models (issue 5).

    python -m train.reflex --out DIR [--config cfg.json] [--field value ...]

Design
------
* **One network per model type** (length, velocity, force, hybrid), each **conditioned on the reflex
  parameters** (the six ReflexParams fields, per muscle; see :mod:`torchelbow.control.neural`). The gain is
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

Metrics (``DIR/metrics.json``), per model type and split (``train``, ``heldout_velocity``,
``heldout_gain``): ``torque_rmse_nm`` = mean over trials of the per-trial RMSE (N·m) of the
resistance torque on the ramp, aligned per time step; ``peak_torque_nm`` = the equation model's mean
peak resistance torque on the ramp; ``peak_torque_rel_err`` = mean ``|peak_nn - peak_eq| / peak_eq``;
``torque_rmse_rel`` = torque_rmse_nm / peak_torque_nm; ``n_trials``, ``n_saturated_eq`` (the
robot hit its torque limit in the equation run), ``n_left_range_eq``.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchelbow.control.neural import ConcatLaw, NeuralReflex, NeuralReflexConfig, PARAM_FIELDS, save_checkpoint, stack_condition
from torchelbow.sim.plant import ElbowPlant
from torchelbow.experiment.protocol import StretchProtocol, StretchResult, Trial, run_stretch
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
from torchelbow.control.trajectory import RampAndHold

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
    """Everything ``python -m train.reflex`` does (defaults = the default configuration)."""

    models: tuple[str, ...] = MODEL_TYPES
    threshold: float = 0.1  # λ of every trial (the paper's Table I)
    train_velocities: tuple[float, ...] = (10.0, 30.0, 50.0, 70.0, 90.0)
    eval_velocities: tuple[float, ...] = (20.0, 40.0, 60.0, 80.0)
    train_gains: tuple[float, ...] = (1.0, 3.0)
    eval_gains: tuple[float, ...] = (2.0,)
    gain_eval_velocities: tuple[float, ...] = ()  # empty: the train velocities
    hold_before_s: float = 0.1
    hold_after_s: float = 0.2
    delay_s: float = 0.030
    # architecture
    arch: str = "mlp"
    hidden: int = 64
    layers: int = 3
    gru_hidden: int = 32
    activation: str = "relu"
    conditioning: str = "film"
    # imitation
    imitation_steps: int = 1500
    imitation_batch: int = 1024
    imitation_lr: float = 3e-3
    jitter: float = 0.02  # std of the jitter, in normalised input units (x_l, x_v, x_f)
    augment_fraction: float = 0.5  # share of each batch jittered and relabelled at a random *train* gain
    gru_window: int = 200
    gru_burn_in: int = 40
    # through the plant
    plant_iters: int = 8
    plant_lr: float = 2e-5
    plant_ramp_s: float = 0.5
    plant_velocities: tuple[float, ...] = ()  # empty: the train velocities
    plant_grad_clip: float = 1.0
    compile: bool = False  # run the through-the-plant rollouts with torch.compile (run_stretch(compile=True))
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
        for name in ("train_velocities", "train_gains"):
            if not getattr(self, name):
                raise ValueError(f"{name} must not be empty")
        for name in ("train_velocities", "eval_velocities", "gain_eval_velocities", "plant_velocities"):
            bad = [v for v in getattr(self, name) if not (math.isfinite(v) and v > 0)]
            if bad:
                raise ValueError(f"{name} must be > 0 deg/s, got {bad}")
        for name in ("train_gains", "eval_gains"):
            bad = [g for g in getattr(self, name) if not (math.isfinite(g) and g >= 0)]
            if bad:
                raise ValueError(f"{name} must be ≥ 0, got {bad}")
        overlap = set(self.train_gains) & set(self.eval_gains)
        if overlap:
            raise ValueError(f"eval_gains {sorted(overlap)} are also train_gains: they would not be held out")
        overlap = set(self.train_velocities) & set(self.eval_velocities)
        if overlap:
            raise ValueError(f"eval_velocities {sorted(overlap)} are also train_velocities: not held out")
        if not 0 <= self.threshold <= 1:
            raise ValueError(f"threshold must lie in [0, 1], got {self.threshold}")
        for name in ("imitation_steps", "plant_iters", "threads", "gru_burn_in"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)}")
        for name in ("imitation_batch", "gru_window"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        if self.gru_burn_in >= self.gru_window:
            raise ValueError(f"gru_burn_in ({self.gru_burn_in}) must be smaller than gru_window ({self.gru_window})")
        for name in ("imitation_lr", "plant_lr", "plant_ramp_s", "plant_grad_clip"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (0 <= self.jitter and 0 <= self.augment_fraction <= 1):
            raise ValueError("jitter must be ≥ 0 and augment_fraction in [0, 1]")
        # architecture fields are checked by NeuralReflexConfig
        self.net_config("custom")

    def net_config(self, model: str) -> NeuralReflexConfig:
        return NeuralReflexConfig(arch=self.arch, hidden=self.hidden, layers=self.layers, gru_hidden=self.gru_hidden,
                                  activation=self.activation, conditioning=self.conditioning, model=model)


# ------------------------------------------------------------------------------------ building blocks
def make_protocol(cfg: ReflexTrainConfig, plant: ElbowPlant) -> tuple[StretchProtocol, ReflexNormalizers]:
    """The training protocol (paper defaults except the holds and the delay) with its derived
    normalisers fixed explicitly (the networks store the same ones)."""
    base = StretchProtocol(hold_before_s=cfg.hold_before_s, hold_after_s=cfg.hold_after_s,
                           reflex=ReflexConfig(delay_s=cfg.delay_s))
    norms = derive_normalizers(plant, base.reflex.muscles, base.start_deg, base.end_deg)
    return StretchProtocol(hold_before_s=cfg.hold_before_s, hold_after_s=cfg.hold_after_s,
                           reflex=ReflexConfig(delay_s=cfg.delay_s), normalizers=norms), norms


def make_trials(models: Sequence[str], gains: Sequence[float], velocities: Sequence[float],
                threshold: float) -> list[Trial]:
    """model-major, then gain, then velocity (contiguous per model, as ConcatLaw needs)."""
    return [Trial(spasticity_preset(m, float(g), threshold), float(v), f"{m} G={g:g} v={v:g}")
            for m in models for g in gains for v in velocities]


def build_net(cfg: ReflexTrainConfig, model: str, norms: ReflexNormalizers, dtype=torch.float64) -> NeuralReflex:
    return NeuralReflex(cfg.net_config(model), norms, dtype=dtype)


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


def _regain(condition: torch.Tensor, gains: torch.Tensor, generator) -> torch.Tensor:
    """The condition (n, ..., R, 6) with its model gain G (every nonzero gain field) replaced by a
    gain drawn from ``gains`` per row (the spasticity presets use one G for all their gain fields)."""
    n = condition.shape[0]
    new = gains[torch.randint(len(gains), (n,), generator=generator)].to(condition.dtype)
    new = new.reshape(n, *([1] * (condition.ndim - 1)))
    g = condition[..., : len(ReflexParams.GAINS)]
    g = torch.where(g > 0, new.expand_as(g), g)
    return torch.cat([g, condition[..., len(ReflexParams.GAINS):]], dim=-1)


def train_imitation(net: NeuralReflex, data: ImitationData, norms: ReflexNormalizers, *, steps: int,
                    batch: int, lr: float, jitter: float = 0.0, augment_fraction: float = 0.0,
                    relabel_gains: Sequence[float] | None = None, window: int = 200, burn_in: int = 40,
                    generator: torch.Generator | None = None, progress: bool = False,
                    desc: str = "imitation") -> list[float]:
    """Supervised training on feedback → excitation pairs; returns the loss per step.

    MLP: minibatches of ``batch`` (trial, step) samples (all R muscles each). GRU: ``batch // window``
    windows of ``window`` steps (at least 4), from random offsets (a quarter at offset 0), loss
    after ``burn_in`` steps (from the start for windows at offset 0).

    Augmentation (an ``augment_fraction`` of each batch), labelled with the equation law, which
    can label any input: the feedback jittered by ``jitter`` (normalised units), and the gain
    replaced by one of ``relabel_gains`` (use the *training* gains only, so that held-out gains stay
    held out). Relabelling gives every visited state a label at every training gain; without it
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
    augment = augment_fraction > 0 and (jitter > 0 or gains is not None)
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
            if gains is not None:
                ck = _regain(ck, gains, g)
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
        full = RampAndHold(protocol.start_deg, protocol.end_deg, vel, protocol.hold_before_s, protocol.hold_after_s)
        self.trajectory = TruncatedTrajectory(full, protocol.hold_before_s + ramp_s)
        h = plant.timestep
        self.n_steps = int(math.ceil(float(self.trajectory.duration_s().max()) / h - 1e-9)) + 1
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
def _trial_metrics(result: StretchResult, b: int, eq_torque: torch.Tensor, eq_mask: torch.Tensor) -> dict[str, float]:
    m = eq_mask
    tq_n = result.resistance_torque_nm[b][m]
    tq_e = eq_torque[m]
    rmse = float(torch.sqrt(((tq_n - tq_e) ** 2).mean()))
    pe, pn = float(tq_e.max()), float(tq_n.max())
    return {"torque_rmse_nm": rmse, "peak_eq_nm": pe, "peak_nn_nm": pn, "peak_rel_err": abs(pn - pe) / max(abs(pe), 1e-9)}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    if not rows:
        return {}
    n = len(rows)
    peak = sum(r["peak_eq_nm"] for r in rows) / n
    rmse = sum(r["torque_rmse_nm"] for r in rows) / n
    return {"torque_rmse_nm": rmse, "peak_torque_nm": peak,
            "peak_torque_rel_err": sum(r["peak_rel_err"] for r in rows) / n,
            "torque_rmse_rel": rmse / peak if peak else math.nan,
            "n_trials": n, "n_saturated_eq": sum(int(r["saturated_eq"]) for r in rows),
            "n_left_range_eq": sum(int(r["left_range_eq"]) for r in rows)}


def evaluate(nets: dict[str, NeuralReflex], trials: Sequence[Trial], splits: Sequence[str],
             eq_result: StretchResult, protocol: StretchProtocol, plant: ElbowPlant,
             norms: ReflexNormalizers) -> tuple[dict, list[dict], StretchResult]:
    """Run the networks on ``trials`` (one batch) and compare with ``eq_result`` (the equation
    run of the same trials, same order). Returns (metrics per model and split, per-trial rows, result)."""
    keys = [t.params.model for t in trials]
    law = mixed_law(trials, keys, nets, norms, plant.dtype)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", LimitWarning)
        result = run_stretch(list(trials), protocol, plant=plant, law=law)
    rows = []
    for b, (t, split) in enumerate(zip(trials, splits)):
        r = _trial_metrics(result, b, eq_result.resistance_torque_nm[b], eq_result.on_ramp[b])
        r.update(model=t.params.model, split=split, velocity_deg_s=t.velocity_deg_s, label=t.label,
                 gain=_gain_of(t.params), saturated_eq=bool(eq_result.saturated[b]),
                 saturated_nn=bool(result.saturated[b]), left_range_eq=bool(eq_result.record.left_joint_range[b]),
                 left_range_nn=bool(result.record.left_joint_range[b]))
        rows.append(r)
    metrics: dict[str, dict] = {}
    for model in dict.fromkeys(keys):
        metrics[model] = {s: summarise([r for r in rows if r["model"] == model and r["split"] == s])
                          for s in ("heldout_velocity", "heldout_gain", "train")}
    return metrics, rows, result


def _gain_of(p: ReflexParams) -> float:
    d = p.as_dict()
    return float(max(d["gain_length"], d["gain_velocity"], d["gain_force"]))


def plot_curves(path: Path, trials, splits, eq_result: StretchResult, nn_result: StretchResult) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(dict.fromkeys(t.params.model for t in trials))
    cols = [s for s in ("heldout_velocity", "heldout_gain", "train") if s in splits]
    fig, axs = plt.subplots(len(models), len(cols), figsize=(5 * len(cols), 3.2 * len(models)), squeeze=False)
    for b, (t, s) in enumerate(zip(trials, splits)):
        ax = axs[models.index(t.params.model), cols.index(s)]
        m = eq_result.on_ramp[b]
        ang = eq_result.angle_deg[b][m]
        line, = ax.plot(ang, eq_result.resistance_torque_nm[b][m], lw=1.2,
                        label=f"G={_gain_of(t.params):g} {t.velocity_deg_s:g}°/s")
        mn = nn_result.on_ramp[b]
        ax.plot(nn_result.angle_deg[b][mn], nn_result.resistance_torque_nm[b][mn], "--", lw=1.0, color=line.get_color())
    for i, model in enumerate(models):
        for j, s in enumerate(cols):
            ax = axs[i, j]
            ax.set_title(f"{model}: {s} (solid equation, dashed learned)", fontsize=9)
            ax.set_xlabel("elbow angle (deg)")
            ax.set_ylabel("resistance torque (N·m)")
            ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------------ pipeline
def run(cfg: ReflexTrainConfig, out: str | Path) -> dict[str, Any]:
    """The whole pipeline; writes ``out/metrics.json``, ``out/trials.json``, ``out/curves.png``,
    ``out/checkpoints/<model>.pt``, ``out/config.json``, ``out/history.json``. Returns the summary."""
    out = Path(out)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    gen = seed_everything(cfg.seed)
    timer = Timer()
    write_json(out / "config.json", config_to_json(cfg))
    plant = ElbowPlant(gravity=False)
    protocol, norms = make_protocol(cfg, plant)
    models = list(cfg.models)
    gain_vel = cfg.gain_eval_velocities or cfg.train_velocities
    split_trials = {"train": make_trials(models, cfg.train_gains, cfg.train_velocities, cfg.threshold),
                    "heldout_velocity": make_trials(models, cfg.train_gains, cfg.eval_velocities, cfg.threshold),
                    "heldout_gain": make_trials(models, cfg.eval_gains, gain_vel, cfg.threshold)}
    if not cfg.evaluate:
        split_trials = {"train": split_trials["train"]}
    # model-major order over all splits, so that one ConcatLaw slice per model covers every split
    trials, splits = [], []
    for m in models:
        for s, ts in split_trials.items():
            for t in ts:
                if t.params.model == m:
                    trials.append(t)
                    splits.append(s)
    train_index = [i for i, s in enumerate(splits) if s == "train"]
    log = print
    log(f"[train.reflex] {len(trials)} equation trials ({len(train_index)} train) in one rollout ...", flush=True)

    # 1. equation runs, recording the law's inputs/outputs
    with timer("equation_rollout_s"), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", LimitWarning)
        R = len(norms.muscles)
        recorder = RecordingLaw(equation_law(stack_condition(trials, R, plant.dtype), norms))
        eq_result = run_stretch(trials, protocol, plant=plant, law=recorder)
    period = 1 if protocol.reflex.period_s is None else round(protocol.reflex.period_s / plant.timestep)
    data = record_imitation(eq_result, recorder, train_index, period)
    del recorder
    log(f"  equation rollout: {timer.sections['equation_rollout_s']:.1f} s, {data.n_samples} imitation samples "
        f"x {R} muscles", flush=True)

    # 2. imitation, one network per model type
    nets: dict[str, NeuralReflex] = {}
    history: dict[str, Any] = {"imitation": {}, "plant": []}
    with timer("imitation_s"):
        for m in models:
            torch.manual_seed(cfg.seed + models.index(m) + 1)
            net = build_net(cfg, m, norms, plant.dtype)
            d = data.select(m)
            before = imitation_loss(net, d)
            losses = train_imitation(net, d, norms, steps=cfg.imitation_steps, batch=cfg.imitation_batch,
                                     lr=cfg.imitation_lr, jitter=cfg.jitter, augment_fraction=cfg.augment_fraction,
                                     relabel_gains=cfg.train_gains,
                                     window=cfg.gru_window, burn_in=cfg.gru_burn_in, generator=gen,
                                     progress=cfg.progress, desc=f"imitation {m}")
            after = imitation_loss(net, d)
            history["imitation"][m] = {"mse_before": before, "mse_after": after, "curve": losses[::50]}
            log(f"  imitation {m}: excitation MSE {before:.3e} -> {after:.3e}", flush=True)
            nets[m] = net
    # 3. through the plant
    if cfg.plant_iters > 0:
        pvel = set(cfg.plant_velocities or cfg.train_velocities)
        pidx = [i for i in train_index if trials[i].velocity_deg_s in pvel]
        ploss = PlantLoss([trials[i] for i in pidx], protocol, plant, norms, eq_result, pidx, cfg.plant_ramp_s,
                          compile=cfg.compile)
        log(f"  through the plant: {len(pidx)} trials x {ploss.n_steps} steps, {cfg.plant_iters} iterations "
            f"({int(ploss.excluded.sum())} excluded: left the joint range)", flush=True)
        with timer("through_plant_s"):
            history["plant"] = train_through_plant(nets, ploss, iters=cfg.plant_iters, lr=cfg.plant_lr,
                                                   grad_clip=cfg.plant_grad_clip, progress=cfg.progress)
        log(f"  through the plant: normalised torque MSE {history['plant'][0]:.3e} -> best {min(history['plant']):.3e} "
            f"({timer.sections['through_plant_s']:.1f} s)", flush=True)
        for m in models:
            history["imitation"][m]["mse_after_plant"] = imitation_loss(nets[m], data.select(m))
    # 4. checkpoints
    for m, net in nets.items():
        save_checkpoint(net, out / "checkpoints" / f"{m}.pt",
                        metadata={"train_config": config_to_json(cfg), "model": m,
                                  "train_gains": list(cfg.train_gains), "train_velocities": list(cfg.train_velocities)})
    summary: dict[str, Any] = {"history": history}
    # 5. evaluation
    if cfg.evaluate:
        with timer("evaluation_s"):
            metrics, rows, nn_result = evaluate(nets, trials, splits, eq_result, protocol, plant, norms)
        write_json(out / "metrics.json", metrics)
        write_json(out / "trials.json", rows)
        summary["metrics"] = metrics
        if cfg.figure:
            with timer("figure_s"):
                plot_curves(out / "curves.png", trials, splits, eq_result, nn_result)
    summary["timing_s"] = timer.as_dict()
    write_json(out / "history.json", {"history": history, "timing_s": summary["timing_s"]})
    if cfg.evaluate:
        log(format_table(summary["metrics"]))
    log(f"[train.reflex] wall times: {summary['timing_s']}", flush=True)
    return summary


def format_table(metrics: dict) -> str:
    lines = [f"{'model':<9} {'split':<17} {'rmse Nm':>8} {'rmse/pk':>8} {'peak Nm':>8} {'peak err':>8} {'sat':>4}"]
    for m, by in metrics.items():
        for s, v in by.items():
            if v:
                lines.append(f"{m:<9} {s:<17} {v['torque_rmse_nm']:8.3f} {v['torque_rmse_rel']:8.3f} "
                             f"{v['peak_torque_nm']:8.2f} {v['peak_torque_rel_err']:8.3f} "
                             f"{v['n_saturated_eq']:>2}/{v['n_trials']}")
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
