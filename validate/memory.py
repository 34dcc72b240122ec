"""Peak memory of one forward + backward of a fit batch, with and without gradient checkpointing.

``python -m validate.memory`` measures, for each configuration in a *fresh subprocess*, the peak
resident memory of one loss + gradient evaluation of :class:`torchelbow.experiment.fitting.StretchLoss` for
``restarts`` parameter sets × the reference velocities (default 64 × 9 = 576 trials of the full
default protocol, hybrid model) — the batch a 64-restart fit at the nine paper velocities runs at
every evaluation.

Measurement (Linux): the child builds everything (plant, loss with precomputed passive terms,
and, compiled (the default), runs one full evaluation first to compile the step for this batch
size and trajectory, reported as ``compile``, i.e. compilation + one evaluation), then
returns the freed heap to the OS (glibc ``malloc_trim``; otherwise the warm-up's freed memory stays
resident and hides the evaluation's need), records its resident set ``VmRSS`` and resets the
kernel's high-water mark (``/proc/self/clear_refs`` ← ``5``), runs the forward and the backward,
and reads the high-water mark ``VmHWM`` (the process
peak since the reset; ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` is reported as well, it is the
same peak when the reset is honoured). Reported: ``peak − RSS before`` = the memory the evaluation
needed, and the wall time of forward and backward. A background thread also samples ``VmRSS``
every 10 ms as a cross-check of the peak.

``--short`` measures on a shorter protocol and extrapolates linearly in the number of steps T
(saved activations are ∝ B × T; checkpointing keeps ∝ B × T / K states plus one chunk).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

__all__ = ["main", "measure", "status_kb", "reset_peak_rss"]

_VELOCITIES = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)


def status_kb(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark of this process (Linux ≥ 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _trim() -> None:
    """glibc ``malloc_trim(0)``: return free heap pages to the OS (no-op elsewhere)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _protocol(short: bool):
    from torchelbow.experiment.protocol import StretchProtocol

    if short:
        return StretchProtocol(start_deg=80.0, end_deg=120.0, hold_before_s=0.2, hold_after_s=0.2)
    return StretchProtocol()


def _curves(velocities, protocol):
    import numpy as np

    from torchelbow.experiment.fitting import ReferenceCurve

    angles = np.linspace(protocol.start_deg + 4.0, protocol.end_deg - 2.0, 20)
    return [ReferenceCurve(float(v), angles, np.linspace(0.0, 5.0, angles.size)) for v in velocities]


def _child(spec: dict) -> dict:
    """Runs in the fresh subprocess: one forward + backward, peak memory."""
    import torch

    from torchelbow.experiment.fitting import StretchLoss, default_fit_parameters
    from torchelbow.control.reflex import spasticity_preset

    torch.set_num_threads(spec["threads"]) if spec["threads"] else None
    protocol = _protocol(spec["short"])
    with open(spec["passive"], "rb") as fh:
        passive = pickle.load(fh)
    params = default_fit_parameters("hybrid")
    loss = StretchLoss(_curves(spec["velocities"], protocol), params, spasticity_preset("hybrid", 0.0), protocol,
                       compile=spec["compile"], checkpoint_every=spec["checkpoint_every"] or None, passive=passive)
    S = spec["restarts"]
    gen = torch.Generator().manual_seed(0)
    values = torch.stack([0.5 + 2.0 * torch.rand(S, generator=gen, dtype=torch.float64),
                          0.1 + 0.3 * torch.rand(S, generator=gen, dtype=torch.float64)], dim=1)
    t_compile = 0.0
    warm_extra_kb = 0
    if spec["compile"]:
        # compile outside the measurement: one full evaluation first (compiled steps guard on the
        # trajectory's values, so a shorter warm-up rollout would not be reused); its own peak
        # (compilation + first evaluation) is reported too
        rss_w = status_kb("VmRSS")
        reset_peak_rss()
        t0 = time.perf_counter()
        x = values.clone().requires_grad_(True)
        loss(x).pow(2).sum().backward()
        t_compile = time.perf_counter() - t0
        warm_extra_kb = status_kb("VmHWM") - rss_w
        del x
    import gc

    gc.collect()
    _trim()  # give the freed heap back to the OS, so that VmRSS before the measurement is the live set
    samples = [0]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            samples[0] = max(samples[0], status_kb("VmRSS"))
            time.sleep(0.01)

    rss0 = status_kb("VmRSS")
    reset = reset_peak_rss()
    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    t0 = time.perf_counter()
    x = values.clone().requires_grad_(True)
    per_set = loss(x)
    t_fwd = time.perf_counter() - t0
    per_set.pow(2).sum().backward()
    t_total = time.perf_counter() - t0
    stop.set()
    thread.join()
    hwm = status_kb("VmHWM")
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB on Linux
    from torchelbow.control.trajectory import RampAndHold
    from torchelbow.conventions import n_steps

    traj = RampAndHold(protocol.start_deg, protocol.end_deg, tuple(spec["velocities"]), protocol.hold_before_s,
                       protocol.hold_after_s)
    T = int(n_steps(traj.duration_s(loss.plant.dtype, loss.plant.device).max(), loss.plant.timestep))
    return dict(checkpoint_every=spec["checkpoint_every"], compile=spec["compile"], trials=S * len(spec["velocities"]),
                steps=T, rss_before_mb=rss0 / 1024, peak_mb=hwm / 1024, ru_maxrss_mb=maxrss / 1024,
                sampled_peak_mb=samples[0] / 1024, hwm_reset=reset, extra_mb=(hwm - rss0) / 1024,
                extra_ru_maxrss_mb=(maxrss - rss0) / 1024 if reset else float("nan"),
                forward_s=t_fwd, forward_backward_s=t_total, compile_s=t_compile,
                warmup_extra_mb=warm_extra_kb / 1024,
                grad_finite=bool(torch.isfinite(x.grad).all()))


def measure(restarts: int = 64, velocities=_VELOCITIES, checkpoints=(0, 100), *, compile: bool = True,
            short: bool = False, threads: int = 0, timeout_s: float = 3600.0, log=print) -> list[dict]:
    """Each ``checkpoint_every`` in ``checkpoints`` (0 = off) in a fresh subprocess; returns the rows."""
    import torch

    from torchelbow.experiment.fitting import StretchLoss, default_fit_parameters
    from torchelbow.control.reflex import spasticity_preset

    protocol = _protocol(short)
    log(f"passive terms (reflexes-off runs at {len(velocities)} velocities) ...")
    passive = StretchLoss(_curves(velocities, protocol), default_fit_parameters("hybrid"),
                          spasticity_preset("hybrid", 0.0), protocol).passive
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "passive.pkl"
        with open(path, "wb") as fh:
            pickle.dump(passive, fh)
        for k in checkpoints:
            spec = dict(restarts=restarts, velocities=list(velocities), checkpoint_every=int(k), compile=compile,
                        short=short, passive=str(path), threads=threads)
            log(f"checkpoint_every={k or 'off'}: {restarts} × {len(velocities)} trials, "
                f"{'compiled' if compile else 'eager'}, fresh subprocess ...")
            out = subprocess.run([sys.executable, "-m", f"{__package__}.memory", "--child", json.dumps(spec)],
                                 capture_output=True, text=True, timeout=timeout_s,
                                 env={**os.environ, "PYTHONWARNINGS": "ignore"})
            if out.returncode != 0:
                raise RuntimeError(f"child failed ({out.returncode}):\n{out.stderr[-4000:]}")
            row = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(row)
            log(_fmt(row))
    del torch
    return rows


def _fmt(r: dict) -> str:
    return (f"  checkpoint_every={r['checkpoint_every'] or 'off':>4}: {r['trials']} trials × {r['steps']} steps: "
            f"+{r['extra_mb']:.0f} MB over {r['rss_before_mb']:.0f} MB (peak {r['peak_mb']:.0f} MB, sampled "
            f"{r['sampled_peak_mb']:.0f} MB, ru_maxrss +{r['extra_ru_maxrss_mb']:.0f} MB); forward {r['forward_s']:.1f} s, "
            f"forward+backward {r['forward_backward_s']:.1f} s" + (f"; warm-up (compilation + first evaluation) "
            f"{r['compile_s']:.0f} s, +{r['warmup_extra_mb']:.0f} MB" if r["compile"] else ""))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m validate.memory", description=__doc__.split("\n\n")[0])
    p.add_argument("--restarts", type=int, default=64)
    p.add_argument("--velocities", default=",".join(f"{v:g}" for v in _VELOCITIES))
    p.add_argument("--checkpoints", default="0,100", help="checkpoint_every values, 0 = off (default 0,100)")
    p.add_argument("--eager", action="store_true", help="no torch.compile")
    p.add_argument("--short", action="store_true", help="80→120°, 0.2 s holds; extrapolate linearly in T")
    p.add_argument("--threads", type=int, default=0, help="torch threads in the child (default: torch's)")
    p.add_argument("--json", default=None, help="write the rows to this file")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(_child(json.loads(args.child))))
        return 0
    rows = measure(args.restarts, [float(v) for v in args.velocities.split(",")],
                   [int(k) for k in args.checkpoints.split(",")], compile=not args.eager, short=args.short,
                   threads=args.threads)
    if args.short:
        from torchelbow.sim.load import load_model

        full_protocol = _protocol(False)
        ramp_s = (full_protocol.end_deg - full_protocol.start_deg) / min(float(v) for v in args.velocities.split(","))
        duration_s = full_protocol.hold_before_s + ramp_s + full_protocol.hold_after_s
        full = 1 + round(duration_s / load_model().timestep)
        for r in rows:
            print(f"  extrapolated to the full protocol ({full} steps): checkpoint_every={r['checkpoint_every'] or 'off'}"
                  f" ≈ {r['extra_mb'] * full / r['steps']:.0f} MB")
    if args.json:
        from .report import write_json

        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
