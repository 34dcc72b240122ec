"""Reflexes learned from resistance-torque curves alone (issue 15, part 2).

A lab measures torque–angle curves, not excitations. Here a *virtual patient* (an equation
reflex of each spasticity model) is stretched at a few velocities (``torque_velocities``, e.g. 30,
60, 90 °/s); its reflex torque ``T_s`` curves are all a learner sees. Two families of learners:

* **neural** — a :class:`~torchelbow.control.neural.NeuralReflex` (MLP and GRU) on the delayed
  length, velocity and force of the reflex muscles, unconditioned (one patient), trained by Adam
  *through the differentiable plant*: every iteration is one closed-loop rollout of every
  (patient, architecture) network at the patient's velocities, the loss its ``T_s`` error at the
  curves' angles. No excitation and no equation parameter is used.
* **equations** — each spasticity model's gain and threshold fitted by
  :func:`torchelbow.experiment.fitting.fit_reflex` on the same curves (:class:`JointStretchLoss`
  runs all (patient, model) fits in one batched rollout: with Adam, which is elementwise, the
  fits are independent; see its docstring).

Both then predict the patient's ``T_s`` at held-out velocities (``torque_eval_velocities``, e.g.
10, 45, 75 °/s). ``T_s`` is the fitting loss' definition (``StretchLoss``: ``T_total - T_i - T_v -
T_e(θ)`` with the reflexes-off terms of :class:`~torchelbow.experiment.fitting.PassiveTerms`, the
analysis' formula), sampled on ``N_ANGLES`` angles over the stretch. Errors: RMSE over those angles
divided by the patient's peak ``T_s`` at that velocity (absolute below 0.5 N·m); trials where the
robot saturated or the joint left its range (patient or prediction) are counted apart.

A last learner pair is trained on the McPherson et al. 2019 curve (90 °/s only); with no ground
truth at other velocities, its predictions are reported (peaks, figure) beside the equation fits'.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchelbow.control.neural import ConcatLaw, NeuralReflex, NeuralReflexConfig
from torchelbow.control.reflex import ReflexConfig, ReflexNormalizers, ReflexParams, derive_normalizers, spasticity_preset
from torchelbow.experiment.analysis import load_mcpherson_reference, reflex_torque
from torchelbow.experiment.fitting import (
    FitConfig,
    PassiveTerms,
    ReferenceCurve,
    StretchLoss,
    default_fit_parameters,
    fit_reflex,
    interpolate_on_ramp,
    safe_sqrt,
)
from torchelbow.experiment.protocol import StretchProtocol, StretchResult, Trial, run_stretch
from torchelbow.sim.plant import ElbowPlant
from torchelbow.sim.rollout import LimitWarning

from .evaluate import SMALL_REFLEX_NM

__all__ = ["PATIENTS", "FAMILIES", "FIT_START_THRESHOLD", "N_ANGLES", "torque_protocol", "patient_curves",
           "JointStretchLoss", "NeuralTorqueLoss", "net_seed", "train_from_torque", "curve_errors", "run_from_torque"]

#: the virtual patients, one per spasticity model: (G, λ). Chosen to have a clear reflex (peak
#: ≥ 0.5 N·m at most velocities) without the robot saturating; the hybrid is the paper's Fig. 5 case.
#: The force patient's λ = 0.05: at λ = 0.1 its tension never crosses the threshold on these
#: stretches (peak T_s ≤ 0.001 N·m at 10–90 °/s, G = 2 or 3); at 0.05, 1.0–1.2 N·m (G = 2).
PATIENTS: dict[str, tuple[float, float]] = {"length": (2.0, 0.1), "velocity": (1.5, 0.1), "force": (2.0, 0.05),
                                            "hybrid": (2.0, 0.35)}
FAMILIES: tuple[str, ...] = ("length", "velocity", "force", "hybrid")
N_ANGLES = 60  # angles of a curve, evenly spaced over the stretch (1° inside each end)
MCPHERSON = "mcpherson_2019"
MCPHERSON_VELOCITY = 90.0


#: where each family's fit starts (G = 1, this λ). The force family starts low: on these stretches the
#: relaxed flexors' normalised tension peaks at 0.10 (BIClong; 0.01 BICshort, 0.001 BRA), so at λ = 0.2
#: its reflex never fires, the fit's gradient is exactly zero and it stays at its start (measured: every
#: force fit ended at G = 1, λ = 0.2).
FIT_START_THRESHOLD: dict[str, float] = {"length": 0.2, "velocity": 0.2, "force": 0.02, "hybrid": 0.2}


def torque_protocol(cfg, norms: ReflexNormalizers) -> StretchProtocol:
    """The physiological protocol of the training run (30 ms delay, reflex every step), ending at
    ``torque_end_deg`` (150° covers the McPherson curve's 81–148°), short holds."""
    return StretchProtocol(end_deg=cfg.torque_end_deg, hold_before_s=cfg.hold_before_s, hold_after_s=0.02,
                           reflex=ReflexConfig(delay_s=cfg.delay_s), normalizers=norms)


def angle_grid(protocol: StretchProtocol) -> np.ndarray:
    return np.linspace(protocol.start_deg + 1.0, protocol.end_deg - 1.0, N_ANGLES)


def ts_at(passive: PassiveTerms, result: StretchResult, angles: np.ndarray) -> torch.Tensor:
    """(B, J) ``T_s`` of every trial at ``angles`` (J,), differentiable in the rollout."""
    dt, dev = result.record.q.dtype, result.record.q.device
    a = torch.as_tensor(angles, dtype=dt, device=dev).expand(len(result.trials), -1).contiguous()
    return interpolate_on_ramp(result, a, reflex_torque(result, passive.terms))


def _flags(result: StretchResult) -> list[bool]:
    """Per trial: the robot saturated or the joint left its range."""
    return [bool(s) or bool(l) for s, l in zip(result.saturated.tolist(), result.record.left_joint_range.tolist())]


def patient_curves(plant: ElbowPlant, protocol: StretchProtocol, passive: PassiveTerms | None,
                   velocities: Sequence[float], patients: dict[str, tuple[float, float]] = PATIENTS
                   ) -> tuple[dict[str, dict[float, ReferenceCurve]], dict[str, dict[float, bool]], PassiveTerms]:
    """The patients' ``T_s`` curves at ``velocities`` (one batch) and which runs saturated / left
    the range; computes the passive terms at ``velocities`` (and 10 °/s) when ``passive`` is None."""
    trials = [Trial(spasticity_preset(m, g, lam), float(v), f"patient {m}") for m, (g, lam) in patients.items()
              for v in velocities]
    grid = angle_grid(protocol)
    if passive is None:  # the fitting loss' reflexes-off terms (the analysis' T_e, b_v, I_eff)
        dummy = [ReferenceCurve(float(v), grid, np.zeros_like(grid)) for v in velocities]
        passive = StretchLoss(dummy, default_fit_parameters("length"), spasticity_preset("length", 1.0), protocol,
                              plant=plant, baseline_velocity_deg_s=min(velocities)).passive
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", LimitWarning)
        res = run_stretch(trials, protocol, plant=plant)
        ts = ts_at(passive, res, grid).cpu().numpy()
    flags = _flags(res)
    curves: dict[str, dict[float, ReferenceCurve]] = {}
    bad: dict[str, dict[float, bool]] = {}
    for b, t in enumerate(trials):
        m = t.label.split()[-1]
        curves.setdefault(m, {})[t.velocity_deg_s] = ReferenceCurve(t.velocity_deg_s, grid, ts[b], f"patient {m}")
        bad.setdefault(m, {})[t.velocity_deg_s] = flags[b]
    return curves, bad, passive


# ------------------------------------------------------------------------------------ equation fits
class JointStretchLoss:
    """Several independent :class:`~torchelbow.experiment.fitting.StretchLoss` fits as one loss for
    :func:`~torchelbow.experiment.fitting.fit_reflex`, simulated in one batched rollout.

    ``values`` (S, P) holds every loss' parameters side by side (names ``"<key>/<name>"``); the
    result is ``sqrt(Σ_k RMSE_k²)`` (S,), so the optimised objective ``Σ_k RMSE_k²`` has, for each
    loss' parameters, exactly that loss' own gradient. With Adam (elementwise) the fits are
    therefore the independent fits; the stopping rule and the kept best iterate are those of the
    sum (noted in the report). :meth:`per_loss_rmse` gives each fit's RMSE (N·m).
    """

    def __init__(self, losses: dict[str, StretchLoss], compile: bool = False):
        self.compile = compile
        if not losses:
            raise ValueError("JointStretchLoss needs at least one loss")
        self.losses = dict(losses)
        first = next(iter(self.losses.values()))
        self.plant, self.protocol = first.plant, first.protocol
        self.parameters, self.slices = [], {}
        for key, loss in self.losses.items():
            if loss.protocol != self.protocol:
                raise ValueError(f"loss {key!r} has another protocol; a joint loss runs one protocol")
            start = len(self.parameters)
            self.parameters += [replace(p, name=f"{key}/{p.name}") for p in loss.parameters]
            self.slices[key] = slice(start, len(self.parameters))
        self.n_used = sum(l.n_used for l in self.losses.values())
        self.n_excluded = sum(l.n_excluded for l in self.losses.values())

    def reflex_params(self, values: torch.Tensor) -> tuple[None, None]:
        """Per-loss parameters: see :meth:`params_of` (fit_reflex stores this pair only)."""
        return None, None

    def params_of(self, values: torch.Tensor) -> dict[str, ReflexParams]:
        """(1, P) values → each loss' ReflexParams ((1, R) tensors)."""
        return {k: l.reflex_params(values[:, self.slices[k]])[0] for k, l in self.losses.items()}

    def per_loss_rmse(self, values: torch.Tensor) -> torch.Tensor:
        """(S, K) RMSE (N·m) of every loss at every parameter set, one rollout."""
        S = values.shape[0]
        trials, spans = [], []
        for s in range(S):
            for key, loss in self.losses.items():
                p, delay = loss.reflex_params(values[s:s + 1, self.slices[key]])
                if delay is not None:
                    raise ValueError("JointStretchLoss does not fit the delay")
                start = len(trials)
                for c in loss.curves:
                    trials.append(Trial(ReflexParams(**{f: getattr(p, f)[0] for f in ReflexParams.GAINS
                                                        + ReflexParams.THRESHOLDS}, model=loss.base.model),
                                        c.velocity_deg_s))
                spans.append((start, len(trials)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LimitWarning)
            res = run_stretch(trials, self.protocol, plant=self.plant, record=("q", "qdot", "qacc", "motor_torque"),
                              compile=self.compile and torch.is_grad_enabled())
        series = []
        k = 0
        for s in range(S):
            row = []
            for key, loss in self.losses.items():
                a, b = spans[k]
                k += 1
                sub = _rows(res, a, b)
                pred = interpolate_on_ramp(sub, loss.ref_angle, loss.reflex_torque(sub))
                err = (pred - loss.ref_reflex) * loss.weights
                row.append(safe_sqrt(err.pow(2).sum() / loss.n_used))
            series.append(torch.stack(row))
        return torch.stack(series)

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        return safe_sqrt(self.per_loss_rmse(values).pow(2).sum(dim=1))


def _rows(result: StretchResult, a: int, b: int) -> StretchResult:
    from .evaluate import slice_result

    return slice_result(result, a, b)


# ------------------------------------------------------------------------------------ neural
class NeuralTorqueLoss:
    """Per-network ``T_s`` error on the curves it is trained on, all networks in one rollout.

    ``targets``: ``{key: [ReferenceCurve, ...]}`` and ``nets``: ``{key: NeuralReflex}``. The loss of
    network ``key`` is the mean over its curves of each curve's mean squared ``T_s`` error divided
    by that curve's squared peak (at least ``SMALL_REFLEX_NM``), the metric's normalisation: with one
    peak per network the 1.1 N·m reflex at 30 °/s weighed 1/125 of the 12.3 N·m one at 90 °/s and was
    learned worst (velocity patient's GRU, held out 0.10 at 45 °/s). The sum over networks is
    returned with the per-network values (networks share no weight: each gets its own gradient)."""

    def __init__(self, targets: dict[str, list[ReferenceCurve]], protocol: StretchProtocol, plant: ElbowPlant,
                 passive: PassiveTerms, compile: bool = False):
        self.targets, self.protocol, self.plant, self.passive = targets, protocol, plant, passive
        self.compile = compile
        self.trials, self.spans = [], {}
        for key, curves in targets.items():
            start = len(self.trials)
            self.trials += [Trial(spasticity_preset("none"), c.velocity_deg_s, key) for c in curves]
            self.spans[key] = (start, len(self.trials))
        dt = plant.dtype
        flat = [c for cs in targets.values() for c in cs]
        J = max(c.angle_deg.size for c in flat)  # curves padded to J points (last angle, weight 0)
        self.angles = np.stack([np.pad(c.angle_deg, (0, J - c.angle_deg.size), mode="edge") for c in flat])
        self.ref = torch.as_tensor(np.stack([np.pad(c.torque_nm, (0, J - c.torque_nm.size), mode="edge")
                                             for c in flat]), dtype=dt)
        self.weights = torch.as_tensor(np.stack([np.arange(J) < c.angle_deg.size for c in flat]), dtype=dt)
        # (B,) each curve's scale: its peak |T_s|, at least SMALL_REFLEX_NM
        self.scale = torch.as_tensor([max(float(np.abs(c.torque_nm).max()), SMALL_REFLEX_NM) for c in flat], dtype=dt)

    def law(self, nets: dict[str, NeuralReflex]) -> ConcatLaw:
        laws = [nets[k].bind(self.trials[a:b]) for k, (a, b) in self.spans.items()]
        return ConcatLaw(laws, [b - a for a, b in self.spans.values()])

    def simulate(self, nets: dict[str, NeuralReflex], trials: Sequence[Trial] | None = None) -> StretchResult:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LimitWarning)
            return run_stretch(self.trials if trials is None else list(trials), self.protocol, plant=self.plant,
                               law=self.law(nets), record=("q", "qdot", "qacc", "motor_torque"),
                               compile=self.compile and torch.is_grad_enabled())

    def __call__(self, nets: dict[str, NeuralReflex]) -> tuple[torch.Tensor, dict[str, float]]:
        res = self.simulate(nets)
        dt, dev = res.record.q.dtype, res.record.q.device
        a = torch.as_tensor(self.angles, dtype=dt, device=dev)
        pred = interpolate_on_ramp(res, a, reflex_torque(res, self.passive.terms))
        w = self.weights.to(dev)
        # (B,) each curve's mean squared error over its angles, over its squared scale
        curve_mse = ((pred - self.ref.to(dev)) ** 2 * w).sum(dim=1) / w.sum(dim=1) / self.scale.to(dev) ** 2
        total, per = 0.0, {}
        for k, (lo, hi) in self.spans.items():
            lk = curve_mse[lo:hi].mean()
            per[k] = float(lk.detach())
            total = total + lk
        return total, per


#: the excitation a from-torque network starts with (its head's bias; weights scaled by 0.1).
INITIAL_EXCITATION = 0.02


def ctrl_floor(plant: ElbowPlant, muscles: Sequence[str]) -> float:
    """The highest ctrlrange low of ``muscles`` (this model: 0.001), from the plant's MJCF."""
    low = plant.ctrl_low.detach().reshape(-1).cpu().tolist()
    return max(float(low[plant.actuator_names.index(m)]) for m in muscles)


def make_torque_net(arch: str, norms: ReflexNormalizers, dtype=torch.float64, seed: int = 0,
                    floor: float = 0.0) -> NeuralReflex:
    """A small unconditioned network: the condition is a patient's, all zeros, so FiLM's gate is
    the constant ``1 + b`` (``"gain"`` conditioning would multiply the output by the zero gains). It
    starts at about :data:`INITIAL_EXCITATION`. Its output is clipped at ``floor`` (give the
    muscles' ctrlrange low, :func:`ctrl_floor`), with the clip's 0.1 leak: the plant clamps the excitation to [0.001, 1], which passes no
    gradient below 0.001, so a network clipped at 0 whose outputs all fell below 0.001 stopped
    learning for good (measured: the GRUs of the length and hybrid patients, started at 0, had a
    gradient of exactly 0 for all 60 iterations; started at 0.05 the force networks and the hybrid
    GRU fell below it within 5 iterations and stayed there)."""
    torch.manual_seed(seed)
    net = NeuralReflex(NeuralReflexConfig(arch=arch, hidden=32, layers=2, gru_hidden=16, leak=0.1, floor=floor,
                                          conditioning="film"), norms, dtype=dtype)
    with torch.no_grad():
        net.head.weight.mul_(0.1)
        net.head.bias.fill_(INITIAL_EXCITATION)
    return net


def net_seed(seed: int, key: str, arch: str, archs: Sequence[str]) -> int:
    """The seed of the (target, architecture) network: ``seed`` + its place among every target
    (:data:`PATIENTS`, then McPherson) × ``archs``, so a run of some patients starts each network where
    the full run does."""
    keys = [*PATIENTS, MCPHERSON]
    return seed + keys.index(key) * len(archs) + list(archs).index(arch)


def train_from_torque(nets: dict[str, NeuralReflex], loss: NeuralTorqueLoss, *, iters: int, lr: float = 1e-2,
                      grad_clip: float = 1.0, progress: bool = False, log=None) -> dict[str, list[float]]:
    """Adam through the plant, its step decayed from ``lr`` to 0 on a cosine over ``iters`` (at a
    constant 2e-2 the force patient's MLP loss oscillated between 2e-3 and 7e-2 for its last 80 of 150
    iterations); every network keeps its own best iterate. Returns each loss history."""
    from tqdm.auto import tqdm

    opts = {k: torch.optim.Adam(n.parameters(), lr=lr) for k, n in nets.items()}
    scheds = {k: torch.optim.lr_scheduler.CosineAnnealingLR(o, T_max=max(iters, 1)) for k, o in opts.items()}
    history: dict[str, list[float]] = {k: [] for k in nets}
    best = {k: (math.inf, None) for k in nets}
    for it in tqdm(range(iters + 1), desc="from torque", disable=not progress, leave=False):
        last = it == iters
        with torch.set_grad_enabled(not last):
            total, per = loss(nets)
        if log is not None and (it % 5 == 0 or last):
            log(f"    from torque, iteration {it}: " + ", ".join(f"{k} {v:.3g}" for k, v in per.items()), flush=True)
        for k, v in per.items():
            history[k].append(v)
            if math.isfinite(v) and v < best[k][0]:
                best[k] = (v, copy.deepcopy(nets[k].state_dict()))
        if last or not math.isfinite(float(total.detach())):
            break
        for o in opts.values():
            o.zero_grad(set_to_none=True)
        total.backward()
        for k, n in nets.items():
            torch.nn.utils.clip_grad_norm_(n.parameters(), grad_clip)
            opts[k].step()
            scheds[k].step()
    for k, (_, state) in best.items():
        if state is not None:
            nets[k].load_state_dict(state)
    return history


# ------------------------------------------------------------------------------------ evaluation
def curve_errors(pred: np.ndarray, truth: np.ndarray, bad: bool) -> dict[str, Any]:
    """One curve: RMSE (N·m), the truth's peak, the relative error (None below 0.5 N·m or when bad)."""
    rmse = float(np.sqrt(np.mean((pred - truth) ** 2)))
    peak = float(truth.max())
    small = not peak >= SMALL_REFLEX_NM
    return {"rmse_nm": rmse, "peak_nm": peak, "peak_pred_nm": float(pred.max()),
            "rel_err": None if small or bad else rmse / peak, "small_reflex": small, "saturated_or_out_of_range": bad}


def summarise_curves(per_v: dict[float, dict[str, Any]]) -> dict[str, Any]:
    rel = [r["rel_err"] for r in per_v.values() if r["rel_err"] is not None]
    small = [r["rmse_nm"] for r in per_v.values() if r["small_reflex"] and not r["saturated_or_out_of_range"]]
    return {"reflex_rel_err": max(rel) if rel else None, "reflex_rel_err_mean": sum(rel) / len(rel) if rel else None,
            "n_trials": len(per_v), "n_saturated": sum(int(r["saturated_or_out_of_range"]) for r in per_v.values()),
            "n_small_reflex": len(small), "small_reflex_abs_err_nm": max(small) if small else None,
            "per_velocity": {f"{v:g}": r for v, r in per_v.items()}}


def _predict_equations(fits: dict[str, ReflexParams], velocities, protocol, plant, passive, grid):
    """``{key: {v: (T_s (J,), bad)}}`` for fitted parameter sets, one rollout."""
    trials = [Trial(ReflexParams(**{f: getattr(p, f)[0] for f in ReflexParams.GAINS + ReflexParams.THRESHOLDS},
                                 model="fit"), float(v), key) for key, p in fits.items() for v in velocities]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", LimitWarning)
        res = run_stretch(trials, protocol, plant=plant)
        ts = ts_at(passive, res, grid).cpu().numpy()
    flags = _flags(res)
    out: dict[str, dict[float, tuple[np.ndarray, bool]]] = {}
    for b, t in enumerate(trials):
        out.setdefault(t.label, {})[t.velocity_deg_s] = (ts[b], flags[b])
    return out


def _predict_nets(nets, velocities, protocol, plant, passive, grid):
    targets = {k: [ReferenceCurve(float(v), grid, np.zeros_like(grid)) for v in velocities] for k in nets}
    loss = NeuralTorqueLoss(targets, protocol, plant, passive)
    with torch.no_grad():
        res = loss.simulate(nets)
        ts = ts_at(passive, res, grid).cpu().numpy()
    flags = _flags(res)
    out: dict[str, dict[float, tuple[np.ndarray, bool]]] = {}
    for b, t in enumerate(loss.trials):
        out.setdefault(t.label, {})[t.velocity_deg_s] = (ts[b], flags[b])
    return out


def run_from_torque(cfg, plant: ElbowPlant, out: Path, log=print) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The whole experiment (see the module docstring). Returns ``(metrics, rows)``: metrics
    ``{patient: {arch: {"heldout_velocity": {...}, "train_velocity": {...}, "equation_fit_rel_err":
    {family: worst held-out rel err}}, "equation_fits": {...}}}`` plus the McPherson entry."""
    from .common import Timer

    timer = Timer()
    norms = derive_normalizers(plant)  # the default stretch's (80 -> 160 deg) for every stretch length
    protocol = torque_protocol(cfg, norms)
    grid = angle_grid(protocol)
    v_train, v_eval = tuple(cfg.torque_velocities), tuple(cfg.torque_eval_velocities)
    models = [m for m in cfg.models if m in PATIENTS]
    patients = {m: PATIENTS[m] for m in models}
    all_v = sorted({*v_train, *v_eval})
    with timer("patients_s"):
        curves, bad, passive = patient_curves(plant, protocol, None, all_v, patients)
    targets: dict[str, list[ReferenceCurve]] = {m: [curves[m][v] for v in v_train] for m in models}
    if cfg.torque_mcpherson:
        a, t = load_mcpherson_reference()
        targets[MCPHERSON] = [ReferenceCurve(MCPHERSON_VELOCITY, a, t, "McPherson et al. 2019")]
    log(f"[train.reflex] from torque: {len(models)} virtual patients at {v_train} deg/s"
        f"{' + McPherson (90 deg/s)' if cfg.torque_mcpherson else ''}; held out {v_eval} deg/s", flush=True)

    # 1. equation fits, every (target, family) in one joint loss
    losses = {f"{key}|{fam}": StretchLoss(cs, default_fit_parameters(fam, initial_threshold=FIT_START_THRESHOLD[fam]),
                                          spasticity_preset(fam, 1.0, FIT_START_THRESHOLD[fam]), protocol,
                                          plant=plant, passive=passive)
              for key, cs in targets.items() for fam in FAMILIES}
    joint = JointStretchLoss(losses, compile=cfg.compile)
    with timer("equation_fits_s"):
        fit = fit_reflex(joint, FitConfig(optimizer="adam", iterations=cfg.torque_fit_iters, learning_rate=0.1,
                                          restarts=1, patience=10, tolerance=1e-4, progress=cfg.progress))
        best = torch.tensor([[fit.params[p.name] for p in joint.parameters]], dtype=plant.dtype)
        fitted = joint.params_of(best)
        with torch.no_grad():
            fit_rmse = dict(zip(losses, joint.per_loss_rmse(best)[0].tolist()))
    log(f"  equation fits: {len(losses)} fits, {fit.iterations} Adam iterations, "
        f"{timer.sections['equation_fits_s']:.0f} s", flush=True)

    # 2. neural reflexes through the plant
    floor = ctrl_floor(plant, protocol.reflex.muscles)
    nets = {f"{key}|{arch}": make_torque_net(arch, norms, plant.dtype, net_seed(cfg.seed, key, arch, cfg.archs), floor)
            for key in targets for arch in cfg.archs}
    nloss = NeuralTorqueLoss({k: targets[k.split("|")[0]] for k in nets}, protocol, plant, passive,
                             compile=cfg.compile)
    with timer("neural_s"):
        hist = train_from_torque(nets, nloss, iters=cfg.torque_iters, lr=cfg.torque_lr,
                                 progress=cfg.progress, log=log)
    log(f"  neural from torque: {len(nets)} networks, {cfg.torque_iters} iterations, "
        f"{timer.sections['neural_s']:.0f} s", flush=True)

    # 3. predictions at every velocity
    with timer("predictions_s"):
        eq_pred = _predict_equations(fitted, all_v, protocol, plant, passive, grid)
        nn_pred = _predict_nets(nets, all_v, protocol, plant, passive, grid)
    metrics: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []

    def score(pred, key_truth):
        per_h = {v: curve_errors(pred[v][0], curves[key_truth][v].torque_nm, pred[v][1] or bad[key_truth][v])
                 for v in v_eval}
        per_t = {v: curve_errors(pred[v][0], curves[key_truth][v].torque_nm, pred[v][1] or bad[key_truth][v])
                 for v in v_train}
        return summarise_curves(per_h), summarise_curves(per_t)

    for m in models:
        eq_entry = {}
        for fam in FAMILIES:
            k = f"{m}|{fam}"
            h, t = score(eq_pred[k], m)
            eq_entry[fam] = {"params": {n.split("/", 1)[1]: v for n, v in fit.params.items() if n.startswith(k + "/")},
                             "train_rmse_nm": fit_rmse[k], "heldout_velocity": h, "train_velocity": t}
        eq_rel = {fam: e["heldout_velocity"]["reflex_rel_err"] for fam, e in eq_entry.items()}
        metrics[m] = {"patient": {"model": m, "gain": patients[m][0], "threshold": patients[m][1]},
                      "equation_fits": eq_entry}
        for arch in cfg.archs:
            h, t = score(nn_pred[f"{m}|{arch}"], m)
            metrics[m][arch] = {"heldout_velocity": h, "train_velocity": t, "equation_fit_rel_err": eq_rel,
                                "final_loss": hist[f"{m}|{arch}"][-1], "best_loss": min(hist[f"{m}|{arch}"])}
        cands = {f"neural {a}": metrics[m][a]["heldout_velocity"]["reflex_rel_err"] for a in cfg.archs}
        cands.update({f"equation {f}": r for f, r in eq_rel.items()})
        finite = {k: v for k, v in cands.items() if v is not None}
        metrics[m]["best_on_heldout"] = min(finite, key=finite.get) if finite else None
        for src, pred in [(f"neural {a}", nn_pred[f"{m}|{a}"]) for a in cfg.archs] + \
                         [(f"equation {f}", eq_pred[f"{m}|{f}"]) for f in FAMILIES]:
            for v in all_v:
                e = curve_errors(pred[v][0], curves[m][v].torque_nm, pred[v][1] or bad[m][v])
                rows.append({"experiment": "from_torque", "patient": m, "learner": src, "velocity_deg_s": v,
                             "heldout": v in v_eval, **e})
    if cfg.torque_mcpherson:
        a, t = targets[MCPHERSON][0].angle_deg, targets[MCPHERSON][0].torque_nm
        mc: dict[str, Any] = {"equation_fits": {}}

        def peaks(pred):
            return {f"{v:g}": {"peak_nm": float(pred[v][0].max()), "saturated_or_out_of_range": pred[v][1]}
                    for v in all_v}

        def fit90(pred):
            return float(np.sqrt(np.mean((np.interp(a, grid, pred[MCPHERSON_VELOCITY][0]) - t) ** 2))) \
                if MCPHERSON_VELOCITY in pred else None

        for fam in FAMILIES:
            k = f"{MCPHERSON}|{fam}"
            mc["equation_fits"][fam] = {"params": {n.split("/", 1)[1]: v for n, v in fit.params.items()
                                                   if n.startswith(k + "/")},
                                        "train_rmse_nm": fit_rmse[k], "predicted": peaks(eq_pred[k])}
        for arch in cfg.archs:
            k = f"{MCPHERSON}|{arch}"
            mc[arch] = {"train_rmse_nm": fit90(nn_pred[k]), "predicted": peaks(nn_pred[k]),
                        "best_loss": min(hist[k])}
        metrics[MCPHERSON] = mc
    metrics["timing_s"] = timer.as_dict()
    if cfg.figure:
        plot_from_torque(out / "from_torque_heldout.png", models, curves, eq_pred, nn_pred, v_train, v_eval, cfg.archs)
        if cfg.torque_mcpherson:
            plot_mcpherson(out / "from_torque_mcpherson.png", targets[MCPHERSON][0], eq_pred, nn_pred, all_v,
                           cfg.archs, grid)
    return metrics, rows


def plot_from_torque(path: Path, models, curves, eq_pred, nn_pred, v_train, v_eval, archs) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vels = list(v_eval) + list(v_train)
    fig, axs = plt.subplots(len(models), len(vels), figsize=(3.0 * len(vels), 2.6 * len(models)), squeeze=False)
    styles = {"mlp": ("tab:red", "--"), "gru": ("tab:purple", "--")}
    fam_color = {"length": "tab:blue", "velocity": "tab:orange", "force": "tab:green", "hybrid": "tab:brown"}
    for i, m in enumerate(models):
        for j, v in enumerate(vels):
            ax = axs[i, j]
            c = curves[m][v]
            ax.plot(c.angle_deg, c.torque_nm, "k-", lw=2.0, label="patient")
            for a in archs:
                col, ls = styles[a]
                ax.plot(c.angle_deg, nn_pred[f"{m}|{a}"][v][0], ls, color=col, lw=1.2, label=f"neural {a}")
            for f in FAMILIES:
                ax.plot(c.angle_deg, eq_pred[f"{m}|{f}"][v][0], ":", color=fam_color[f], lw=1.0, label=f"fit {f}")
            ax.set_title(f"{m} patient, {v:g}°/s ({'held out' if v in v_eval else 'trained'})", fontsize=8)
            ax.tick_params(labelsize=6)
            ax.set_xlabel("elbow angle (deg)", fontsize=7)
            ax.set_ylabel("T_s (N·m)", fontsize=7)
    axs[0, 0].legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_mcpherson(path: Path, ref: ReferenceCurve, eq_pred, nn_pred, vels, archs, grid) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learners = [f"neural {a}" for a in archs] + [f"fit {f}" for f in FAMILIES]
    fig, axs = plt.subplots(1, len(learners), figsize=(3.0 * len(learners), 2.8), squeeze=False)
    for j, name in enumerate(learners):
        ax = axs[0, j]
        kind, what = name.split()
        pred = nn_pred[f"{MCPHERSON}|{what}"] if kind == "neural" else eq_pred[f"{MCPHERSON}|{what}"]
        for v in vels:
            ax.plot(grid, pred[v][0], lw=1.0, label=f"{v:g}°/s")
        ax.plot(ref.angle_deg, ref.torque_nm, "ko", ms=2, label="McPherson 90°/s")
        ax.set_title(f"{name} (trained on 90°/s)", fontsize=8)
        ax.tick_params(labelsize=6)
        ax.set_xlabel("elbow angle (deg)", fontsize=7)
    axs[0, 0].set_ylabel("T_s (N·m)", fontsize=7)
    axs[0, 0].legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
