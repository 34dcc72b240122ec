"""``torchelbow cohort``: a virtual-patient dataset — patients sampled from a cohort file, each
stretched at every velocity, written as sharded Parquet (resumable; local or Ray).

Exit status: 0 done (or nothing left to do); 2 bad input (one line naming the option or the
cohort-file field, before any simulation); 130 interrupted (the shards finished so far are kept:
rerun the same command to complete the dataset).
"""

from __future__ import annotations

import argparse
import re
import sys

__all__ = ["register", "run", "parse_shard"]


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/K"`` → ``(i, K)``: shard ``i`` (0-based) of ``K``."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text or "")
    if not m:
        raise ValueError(f"--shard must be i/K (shard i of K, 0-based, e.g. 0/4), got {text!r}")
    i, k = int(m.group(1)), int(m.group(2))
    if not (k >= 1 and 0 <= i < k):
        raise ValueError(f"--shard {text}: need K ≥ 1 and 0 ≤ i < K")
    return i, k


def register(subparsers) -> None:
    p = subparsers.add_parser("cohort", help="a virtual-patient dataset (sharded Parquet; resumable; local or Ray)",
                              description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    p.add_argument("--config", default=None, metavar="FILE",
                   help="cohort file, .toml or .json (default: the shipped assets/cohorts/default.toml)")
    p.add_argument("--n", type=int, required=True, help="number of patients, ≥ 1")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder (new, empty, or this dataset's)")
    p.add_argument("--shards", type=int, default=None,
                   help="number of shards, 1…n (default ceil(n / 32)); part of the dataset's identity")
    p.add_argument("--shard", default=None, metavar="i/K",
                   help="write only shard i (0-based) of K, e.g. one task of an array job ($SLURM_ARRAY_TASK_ID/K)")
    p.add_argument("--timeseries", action="store_true",
                   help="also write downsampled angle / torque / excitation series (timeseries/)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="simulate on the CPU or a CUDA GPU (with --backend ray: one GPU per task); default cpu")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: shards one after another in this process; ray: a Ray task per shard "
                        "(pip install 'torchelbow[ray]')")
    p.add_argument("--address", default=None,
                   help="Ray cluster to use with --backend ray: 'auto' (this machine's cluster), "
                        "'ray://HOST:10001' (Ray Client); default a new local Ray instance")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (patients done, on stderr)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from torchelbow.cohort import generate, load_config

    shards, shard = args.shards, None
    if args.shard is not None:
        shard, k = parse_shard(args.shard)
        if shards is not None and shards != k:
            raise ValueError(f"--shard {args.shard} names {k} shards but --shards is {shards}")
        shards = k
    config = load_config(args.config)
    done_before = []
    from torchelbow.app.progress import StepBar

    # patients done of this run, the per-shard lines printed above the bar
    # (opened by generate's first progress call, after its checks: a refused run shows no bar)
    bar = StepBar("cohort", enabled=not args.no_progress, unit="patient")
    try:
        try:
            report = generate(config, args.n, args.out, shards=shards, shard=shard, timeseries=args.timeseries,
                              backend=args.backend, address=args.address, device=args.device,
                              log=lambda line: bar.write(f"torchelbow cohort: {line}"), progress=bar)
        finally:
            bar.close()
    except KeyboardInterrupt:
        from torchelbow.cohort.reader import read_manifest

        try:
            done_before = [s for s in read_manifest(args.out)["shards"] if s["status"] == "done"]
        except ValueError:
            pass
        print(f"torchelbow cohort: interrupted; {len(done_before)} complete shard(s) kept in {args.out}; rerun the "
              "same command to finish", file=sys.stderr)
        return 130
    total = len(report.wanted)
    print(f"{report.root}: {len(report.written)} shard(s) written, {len(report.skipped)} already complete "
          f"(of {total}) in {report.seconds:.1f} s; config {config.hash[:12]}", flush=True)
    return 0
