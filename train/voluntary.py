"""Train a voluntary (supraspinal) elbow controller through the differentiable plant (issue 5).

    python -m train.voluntary --out DIR [--config cfg.json] [--field value ...]

The counterpart of the published work's RL-trained human controller, trained here by
backpropagation through plant rollouts (no RL): a :class:`~torchelbow.control.neural.VoluntaryPolicy`
maps (target angle, q, qdot, muscle lengths, activations) to the excitation of all six muscles
and learns to move the elbow to a target angle and hold it there.

* **Robot passive**: the motor's control is 0 (the plant is run directly with
  :func:`torchelbow.sim.rollout.rollout`).
* **Gravity off** by default, as in the stretch protocol where the policy is used as the drive
  ``C`` (``gravity=true`` trains a policy for the upright arm instead; it is not the protocol's).
* **Episodes**: batches of (start angle, target) pairs; start angles uniform in the target range,
  targets from ``train_targets_deg`` (clinical angles, 180 = extended). Rollouts are truncated to
  ``horizon_s``, growing from ``horizon_start_s`` (curriculum) over the first ``curriculum`` share
  of the iterations.
* **Loss** per episode: mean over all steps of the squared angle error (rad²) + ``hold_weight`` ×
  the mean over the hold phase (t ≥ ``settle_s``) of the smooth-L1 norm
  ``sqrt(err² + (velocity_weight·qdot)² + 0.01²) - 0.01`` (rad) + ``effort`` × the mean squared
  excitation.
* **Evaluation** on held-out targets ``eval_targets_deg`` (none of them trained on) from several
  start angles, over a longer horizon (``eval_horizon_s``): RMS angle error over the hold phase
  (t ≥ ``settle_s``), in degrees.
* **Stretch demo**: the paper's stretch with the policy as the drive (``run_stretch(...,
  drive=policy.as_drive(...))``), relaxed vs active, with and without a reflex.

Writes ``DIR/policy.pt`` (checkpoint with config), ``DIR/metrics.json``, ``DIR/tracking.png``,
``DIR/stretch_active.png``, ``DIR/config.json``.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchelbow.control.neural import VoluntaryPolicy, VoluntaryPolicyConfig, save_checkpoint
from torchelbow.sim.plant import ElbowPlant
from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch
from torchelbow.control.reflex import spasticity_preset
from torchelbow.sim.rollout import LimitWarning, Record, rollout

from .common import ConfigError, Timer, add_config_args, config_to_json, load_config, seed_everything, write_json
from torchelbow.conventions import clinical_deg_to_joint_rad, joint_rad_to_clinical_deg

__all__ = ["VoluntaryTrainConfig", "build_policy", "policy_rollout", "episode_loss", "train_policy",
           "evaluate_tracking", "run", "main"]


@dataclass(frozen=True)
class VoluntaryTrainConfig:
    """Everything ``python -m train.voluntary`` does (defaults = the default configuration)."""

    gravity: bool = False
    train_targets_deg: tuple[float, ...] = (60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 120.0, 130.0, 140.0, 150.0, 160.0)
    eval_targets_deg: tuple[float, ...] = (65.0, 85.0, 105.0, 125.0, 145.0, 155.0)
    eval_starts_deg: tuple[float, ...] = (70.0, 115.0, 160.0)
    batch: int = 32
    iters: int = 60
    lr: float = 5e-3
    horizon_start_s: float = 0.3
    horizon_s: float = 0.6
    curriculum: float = 0.4
    settle_s: float = 0.3
    hold_weight: float = 1.0
    velocity_weight: float = 0.1
    effort: float = 0.01
    grad_clip: float = 1.0
    compile: bool = False  # training rollouts through torch.compile (torchelbow.sim.rollout(compile=True))
    eval_horizon_s: float = 1.2
    hidden: int = 64
    layers: int = 2
    activation: str = "tanh"
    seed: int = 0
    threads: int = 1
    progress: bool = True
    stretch_demo: bool = True
    figure: bool = True

    def __post_init__(self) -> None:
        for name in ("train_targets_deg", "eval_targets_deg", "eval_starts_deg"):
            v = getattr(self, name)
            if not v:
                raise ValueError(f"{name} must not be empty")
            bad = [x for x in v if not (math.isfinite(x) and 50.0 <= x <= 180.0)]
            if bad:
                raise ValueError(f"{name} must lie in [50, 180] deg (clinical angle, inside the joint range), got {bad}")
        overlap = set(self.train_targets_deg) & set(self.eval_targets_deg)
        if overlap:
            raise ValueError(f"eval_targets_deg {sorted(overlap)} are also train targets: not held out")
        for name in ("batch", "hidden", "layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        if self.iters < 0 or self.threads < 0:
            raise ValueError("iters and threads must be ≥ 0")
        for name in ("lr", "horizon_start_s", "horizon_s", "eval_horizon_s", "grad_clip"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if self.horizon_start_s > self.horizon_s:
            raise ValueError("horizon_start_s must be ≤ horizon_s")
        if not (0 <= self.settle_s < min(self.horizon_s, self.eval_horizon_s)):
            raise ValueError(f"settle_s ({self.settle_s}) must be ≥ 0 and shorter than horizon_s and "
                             "eval_horizon_s (the hold phase must exist)")
        for name in ("hold_weight", "velocity_weight", "effort", "curriculum"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be ≥ 0")
        VoluntaryPolicyConfig(hidden=self.hidden, layers=self.layers, activation=self.activation)


def _deg_to_q(theta_deg: torch.Tensor) -> torch.Tensor:
    return clinical_deg_to_joint_rad(theta_deg)


def build_policy(cfg: VoluntaryTrainConfig, plant: ElbowPlant) -> VoluntaryPolicy:
    """A policy with its muscle-length normalisation from the plant over the joint range."""
    lo, hi = plant.q_range
    q = torch.linspace(lo, hi, 41, dtype=plant.dtype)
    with torch.no_grad():
        obs = plant.observe(plant.initial_state(q, 0.0, 0.0))
    L = obs.muscle_length
    mean, half = (L.max(0).values + L.min(0).values) / 2, ((L.max(0).values - L.min(0).values) / 2).clamp(min=1e-4)
    pcfg = VoluntaryPolicyConfig(hidden=cfg.hidden, layers=cfg.layers, activation=cfg.activation,
                                 n_muscles=plant.n_muscles, q_low=lo, q_high=hi)
    return VoluntaryPolicy(pcfg, mean, half, dtype=plant.dtype)


def policy_rollout(policy: VoluntaryPolicy, plant: ElbowPlant, start_deg: torch.Tensor, target_deg: torch.Tensor,
                   horizon_s: float, compile: bool = False) -> tuple[Record, torch.Tensor]:
    """Closed loop of the policy with the robot passive (motor ctrl 0). Returns the record and
    the target joint angle (B,)."""
    target_q = _deg_to_q(target_deg.to(plant.dtype))
    state = plant.initial_state(_deg_to_q(start_deg.to(plant.dtype)), 0.0, 0.0)

    def controller(obs):
        return plant.make_ctrl(excitation=policy(target_q, obs))

    n = int(round(horizon_s / plant.timestep))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LimitWarning)
        rec = rollout(plant, state, controller=controller, n_steps=n, **({"compile": True} if compile else {}))
    return rec, target_q


def episode_loss(rec: Record, target_q: torch.Tensor, cfg: VoluntaryTrainConfig, muscle_index: torch.Tensor) -> torch.Tensor:
    err = rec.q - target_q.unsqueeze(1)
    hold = (rec.time >= cfg.settle_s).to(err.dtype)
    n_hold = hold.sum(1).clamp(min=1)
    track = (err ** 2).mean(1)
    # hold phase: smooth L1 (its gradient does not vanish for small errors, which fixes the steady
    # state offsets a squared error leaves) of the angle error and of velocity_weight * qdot
    smooth = torch.sqrt(err ** 2 + (cfg.velocity_weight * rec.qdot) ** 2 + 1e-4) - 1e-2
    hold_term = (smooth * hold).sum(1) / n_hold
    effort = (rec.ctrl[..., muscle_index] ** 2).mean((1, 2))
    return (track + cfg.hold_weight * hold_term + cfg.effort * effort).mean()


def train_policy(policy: VoluntaryPolicy, plant: ElbowPlant, cfg: VoluntaryTrainConfig,
                 generator: torch.Generator) -> list[dict[str, float]]:
    """Backprop through truncated rollouts with a growing horizon; returns the history."""
    from tqdm.auto import tqdm

    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.iters, 1), eta_min=cfg.lr * 0.1)
    targets = torch.tensor(cfg.train_targets_deg, dtype=plant.dtype)
    lo_deg, hi_deg = float(targets.min()), float(targets.max())
    idx = torch.as_tensor(plant.model.muscles.actuator_ids)
    history = []
    bar = tqdm(range(cfg.iters), desc="voluntary policy", disable=not cfg.progress, mininterval=1.0)
    for it in bar:
        frac = min(1.0, it / max(1.0, cfg.curriculum * cfg.iters)) if cfg.curriculum > 0 else 1.0
        horizon = cfg.horizon_start_s + frac * (cfg.horizon_s - cfg.horizon_start_s)
        tgt = targets[torch.randint(len(targets), (cfg.batch,), generator=generator)]
        start = lo_deg + (hi_deg - lo_deg) * torch.rand(cfg.batch, generator=generator, dtype=plant.dtype)
        rec, tq = policy_rollout(policy, plant, start, tgt, horizon, cfg.compile)
        loss = episode_loss(rec, tq, cfg, idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip))
        opt.step()
        sched.step()
        with torch.no_grad():
            hold = rec.time >= cfg.settle_s
            rms = float(torch.rad2deg(torch.sqrt(((rec.q - tq.unsqueeze(1)) ** 2)[hold].mean()))) if bool(
                hold.any()) else float("nan")
        history.append({"iter": it, "horizon_s": horizon, "loss": float(loss.detach()), "hold_rms_deg": rms,
                        "grad_norm": gnorm})
        bar.set_postfix(loss=f"{float(loss.detach()):.3e}", hold_rms=f"{rms:.2f}deg", T=f"{horizon:.2f}s")
    return history


def evaluate_tracking(policy: VoluntaryPolicy, plant: ElbowPlant, targets_deg: Sequence[float],
                      starts_deg: Sequence[float], horizon_s: float, settle_s: float) -> tuple[dict[str, Any], Record, torch.Tensor]:
    """Every (start, target) pair, one batch; RMS angle error over t ≥ settle_s (deg) per episode."""
    pairs = [(s, t) for t in targets_deg for s in starts_deg]
    start = torch.tensor([p[0] for p in pairs], dtype=plant.dtype)
    tgt = torch.tensor([p[1] for p in pairs], dtype=plant.dtype)
    with torch.no_grad():
        rec, tq = policy_rollout(policy, plant, start, tgt, horizon_s)
    hold = rec.time >= settle_s
    err_deg = torch.rad2deg(rec.q - tq.unsqueeze(1))
    per = torch.sqrt(torch.where(hold, err_deg ** 2, torch.zeros_like(err_deg)).sum(1) / hold.sum(1))
    final = err_deg[:, -1].abs()
    metrics = {"hold_rms_deg": float(torch.sqrt((per ** 2).mean())), "hold_rms_deg_mean": float(per.mean()),
               "hold_rms_deg_max": float(per.max()), "final_abs_err_deg_mean": float(final.mean()),
               "n_episodes": len(pairs), "settle_s": settle_s, "horizon_s": horizon_s,
               "left_joint_range": int(rec.left_joint_range.sum()),
               "mean_excitation_hold": float(rec.ctrl[..., torch.as_tensor(plant.model.muscles.actuator_ids)][hold].mean()),
               "episodes": [{"start_deg": s, "target_deg": t, "hold_rms_deg": float(e)} for (s, t), e in zip(pairs, per)]}
    return metrics, rec, tgt


def stretch_demo(policy: VoluntaryPolicy, velocities=(30.0, 90.0), hold_gain: float = 0.2) -> tuple[dict[str, Any], Any]:
    """Stretches (short holds) with the policy as the drive ``C``, all in one batch: ``relaxed``
    (C = 0), ``hold_start`` (the subject holds the start angle at ``hold_gain`` of the policy's
    excitation), ``follow_robot`` (the subject moves with the robot: target = the robot's reference);
    each with the reflex off and the hybrid G = 1 reflex."""
    from torchelbow.experiment.protocol import protocol_trajectory

    protocol = StretchProtocol(hold_before_s=0.1, hold_after_s=0.2)
    cases = {"relaxed": 0.0, f"hold_start_{int(hold_gain * 100)}pct": hold_gain, "follow_robot": 1.0}
    reflexes = {"no_reflex": spasticity_preset("none"), "hybrid_G1": spasticity_preset("hybrid", 1.0)}
    keys = [(r, c, v) for r in reflexes for c in cases for v in velocities]
    trials = [Trial(reflexes[r], v, f"{r} {c} {v:g}") for r, c, v in keys]
    ref = protocol_trajectory(protocol, tuple(v for _, _, v in keys))  # the robot's own reference
    follow = torch.tensor([c == "follow_robot" for _, c, _ in keys])
    gain = torch.tensor([cases[c] for _, c, _ in keys], dtype=policy.dtype)

    def target(t):
        return torch.where(follow, ref.reference(t)[0], torch.full_like(t, protocol.start_deg))

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", LimitWarning)
        r = run_stretch(trials, protocol, drive=policy.as_drive(target, gain=gain))
    out: dict[str, Any] = {}
    for b, (rn, c, v) in enumerate(keys):
        d = out.setdefault(f"{rn}/{c}", {})
        d[f"peak_torque_nm_{v:g}deg_s"] = float(r.resistance_torque_nm[b][r.on_ramp[b]].max())
        d[f"saturated_{v:g}deg_s"] = bool(r.saturated[b])
    return out, (r, keys)


def _plot_tracking(path: Path, rec: Record, targets: torch.Tensor) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    t = rec.time[0]
    for b in range(rec.q.shape[0]):
        line, = axs[0].plot(t, joint_rad_to_clinical_deg(rec.q[b]), lw=0.8)
        axs[0].axhline(float(targets[b]), color=line.get_color(), lw=0.4, ls=":")
    axs[0].set_xlabel("time (s)")
    axs[0].set_ylabel("elbow angle (deg)")
    axs[0].set_title("held-out targets (dotted)")
    exc = rec.ctrl[..., 1:].mean(0)
    axs[1].plot(t, exc)
    axs[1].set_xlabel("time (s)")
    axs[1].set_ylabel("mean excitation")
    axs[1].set_title("muscle excitations (batch mean)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot_stretch(path: Path, demo) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r, keys = demo
    reflexes = list(dict.fromkeys(k[0] for k in keys))
    fig, axs = plt.subplots(1, len(reflexes), figsize=(5.5 * len(reflexes), 4), squeeze=False)
    for b, (rn, c, v) in enumerate(keys):
        ax = axs[0, reflexes.index(rn)]
        m = r.on_ramp[b]
        ax.plot(r.angle_deg[b][m], r.resistance_torque_nm[b][m], lw=1, label=f"{c} {v:g}°/s")
        ax.set_title(f"stretch with voluntary drive: {rn}")
        ax.set_xlabel("elbow angle (deg)")
        ax.set_ylabel("resistance torque (N·m)")
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run(cfg: VoluntaryTrainConfig, out: str | Path) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    gen = seed_everything(cfg.seed)
    timer = Timer()
    write_json(out / "config.json", config_to_json(cfg))
    plant = ElbowPlant(gravity=cfg.gravity)
    policy = build_policy(cfg, plant)
    print(f"[train.voluntary] {cfg.iters} iterations x {cfg.batch} episodes, horizon {cfg.horizon_start_s} -> "
          f"{cfg.horizon_s} s, gravity {'on' if cfg.gravity else 'off'}", flush=True)
    with timer("training_s"):
        history = train_policy(policy, plant, cfg, gen)
    with timer("evaluation_s"):
        heldout, rec, tgts = evaluate_tracking(policy, plant, cfg.eval_targets_deg, cfg.eval_starts_deg,
                                               cfg.eval_horizon_s, cfg.settle_s)
        train_m, _, _ = evaluate_tracking(policy, plant, cfg.train_targets_deg, cfg.eval_starts_deg,
                                          cfg.eval_horizon_s, cfg.settle_s)
    metrics: dict[str, Any] = {"heldout_targets": heldout, "train_targets": {k: v for k, v in train_m.items() if k != "episodes"}}
    save_checkpoint(policy, out / "policy.pt", metadata={"train_config": config_to_json(cfg),
                                                          "heldout_hold_rms_deg": heldout["hold_rms_deg"]})
    if cfg.stretch_demo:
        with timer("stretch_demo_s"):
            metrics["stretch_demo"], demo = stretch_demo(policy)
        if cfg.figure:
            _plot_stretch(out / "stretch_active.png", demo)
    if cfg.figure:
        _plot_tracking(out / "tracking.png", rec, tgts)
    metrics["timing_s"] = timer.as_dict()
    metrics["final_train_loss"] = history[-1]["loss"] if history else None
    write_json(out / "metrics.json", metrics)
    write_json(out / "history.json", history)
    print(f"  held-out targets: hold-phase RMS angle error {heldout['hold_rms_deg']:.2f} deg (max per episode "
          f"{heldout['hold_rms_deg_max']:.2f}); train targets {train_m['hold_rms_deg']:.2f} deg", flush=True)
    print(f"[train.voluntary] wall times: {metrics['timing_s']}", flush=True)
    return metrics


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.voluntary", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--config", help="JSON file of VoluntaryTrainConfig fields (CLI options override it)")
    add_config_args(parser, VoluntaryTrainConfig)
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if k not in ("out", "config")}
    try:
        cfg = load_config(VoluntaryTrainConfig, args.config, overrides)
    except ConfigError as e:
        parser.error(str(e))
    run(cfg, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
