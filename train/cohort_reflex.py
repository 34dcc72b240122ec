"""Estimate a patient's reflex parameters from a robot assessment, trained on a virtual cohort.

    python -m train.cohort_reflex --data DIR --out OUT [--epochs 200] [--seed 0]

The inverse problem of robotic spasticity assessment: from what the robot measures in one stretch
(velocity, peak reflex torque, catch / onset angle, reflex stiffness, the angle of the peak, the
torque at the end of the ramp) predict the patient's reflex gain G and threshold λ. A cohort
dataset (``torchelbow cohort``) supplies the examples through
:class:`~torchelbow.cohort.reader.CohortDataset` (trial rows joined with their patient's
generating parameters). Patients — not rows — are split into training and held-out sets, so no
held-out patient is seen at any velocity. Rows whose metrics are empty (no reflex, saturated, left
the joint range) are dropped by the reader.

Writes ``OUT/metrics.json`` (per target: held-out RMSE and R², and the RMSE of predicting the
training mean, the baseline any useful estimator must beat) and ``OUT/estimator.pt``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from torchelbow.cohort.reader import CohortDataset

__all__ = ["EstimatorConfig", "INPUTS", "TARGETS", "split_patients", "train_estimator", "main"]

INPUTS = ("velocity_deg_s", "peak_reflex_torque_nm", "onset_angle_deg", "reflex_stiffness_nm_per_deg",
          "angle_at_peak_deg", "end_reflex_torque_nm")
TARGETS = ("gain_velocity_BIClong", "threshold_velocity_BIClong")


@dataclass(frozen=True)
class EstimatorConfig:
    inputs: tuple[str, ...] = INPUTS
    targets: tuple[str, ...] = TARGETS
    hidden: int = 64
    epochs: int = 200
    lr: float = 3e-3
    batch_size: int = 256
    heldout_fraction: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.heldout_fraction < 1:
            raise ValueError(f"heldout_fraction must lie in (0, 1), got {self.heldout_fraction}")
        for name in ("hidden", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


def split_patients(patient_id: torch.Tensor, heldout_fraction: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Boolean row masks (train, held-out) with every patient's rows on one side."""
    ids = torch.unique(patient_id)
    if ids.numel() < 2:
        raise ValueError(f"need rows of ≥ 2 patients to hold some out, got {ids.numel()}")
    g = torch.Generator().manual_seed(seed)
    perm = ids[torch.randperm(ids.numel(), generator=g)]
    n_held = min(max(1, round(heldout_fraction * ids.numel())), ids.numel() - 1)
    held = torch.isin(patient_id, perm[:n_held])
    return ~held, held


def train_estimator(data: CohortDataset, cfg: EstimatorConfig) -> tuple[nn.Module, dict]:
    """Fit an MLP ``inputs → targets`` on the training patients; metrics on the held-out ones."""
    torch.manual_seed(cfg.seed)
    x, y = data.x.double(), data.y.double()
    train, held = split_patients(data.patient_id, cfg.heldout_fraction, cfg.seed)
    x_mu, x_sd = x[train].mean(0), x[train].std(0).clamp(min=1e-9)
    y_mu, y_sd = y[train].mean(0), y[train].std(0).clamp(min=1e-9)
    net = nn.Sequential(nn.Linear(x.shape[1], cfg.hidden), nn.SiLU(), nn.Linear(cfg.hidden, cfg.hidden), nn.SiLU(),
                        nn.Linear(cfg.hidden, y.shape[1])).double()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    xt, yt = (x[train] - x_mu) / x_sd, (y[train] - y_mu) / y_sd
    g = torch.Generator().manual_seed(cfg.seed)
    for _ in range(cfg.epochs):
        for idx in torch.randperm(xt.shape[0], generator=g).split(cfg.batch_size):
            loss = ((net(xt[idx]) - yt[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        pred = net((x[held] - x_mu) / x_sd) * y_sd + y_mu
    truth = y[held]
    metrics = {"n_rows_train": int(train.sum()), "n_rows_heldout": int(held.sum()), "n_rows_dropped": data.n_dropped,
               "n_patients_heldout": int(torch.unique(data.patient_id[held]).numel()), "targets": {}}
    for k, name in enumerate(cfg.targets):
        err = pred[:, k] - truth[:, k]
        rmse = float(err.pow(2).mean().sqrt())
        base = float((y_mu[k] - truth[:, k]).pow(2).mean().sqrt())
        var = float(truth[:, k].var(unbiased=False))
        metrics["targets"][name] = {"heldout_rmse": rmse, "mean_predictor_rmse": base,
                                    "heldout_r2": 1 - rmse**2 / var if var > 0 else float("nan")}
    model = _Estimator(net, x_mu, x_sd, y_mu, y_sd, cfg.inputs, cfg.targets)
    return model, metrics


class _Estimator(nn.Module):
    """The trained MLP with its input/output standardisation: ``forward(x (B, inputs)) -> (B, targets)``."""

    def __init__(self, net, x_mu, x_sd, y_mu, y_sd, inputs, targets):
        super().__init__()
        self.net = net
        for name, v in dict(x_mu=x_mu, x_sd=x_sd, y_mu=y_mu, y_sd=y_sd).items():
            self.register_buffer(name, v)
        self.inputs, self.targets = tuple(inputs), tuple(targets)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.x_mu) / self.x_sd) * self.y_sd + self.y_mu


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.cohort_reflex", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a cohort dataset folder (torchelbow cohort --out)")
    p.add_argument("--out", required=True, help="output folder")
    for f, default in asdict(EstimatorConfig()).items():
        if isinstance(default, tuple):
            p.add_argument(f"--{f}", default=",".join(default), help=f"comma-separated columns (default {','.join(default)})")
        else:
            p.add_argument(f"--{f.replace('_', '-')}", type=type(default), default=default, dest=f)
    args = p.parse_args(argv)
    cfg = EstimatorConfig(**{f: tuple(getattr(args, f).split(",")) if isinstance(d, tuple) else getattr(args, f)
                             for f, d in asdict(EstimatorConfig()).items()})
    data = CohortDataset(args.data, cfg.inputs, cfg.targets, dtype=torch.float64)
    model, metrics = train_estimator(data, cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    metrics["config"] = asdict(cfg)
    metrics["data"] = {"root": str(Path(args.data).resolve()), "config_hash": data.manifest["config_hash"]}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    torch.save({"state_dict": model.state_dict(), "inputs": cfg.inputs, "targets": cfg.targets}, out / "estimator.pt")
    for name, m in metrics["targets"].items():
        print(f"{name}: held-out RMSE {m['heldout_rmse']:.4g} (mean predictor {m['mean_predictor_rmse']:.4g}), "
              f"R² {m['heldout_r2']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
