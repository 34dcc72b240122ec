"""The command-line options shared by ``stretch``, ``paper`` and ``fit``, built in one place.

Every protocol option defaults to ``None`` = "the library's value": ``--profile`` picks
:meth:`StretchProtocol.published() <torchelbow.experiment.protocol.StretchProtocol.published>` or
``.physiological()``, the defaults shown in ``--help`` are read from them, and only the options a
user gives are applied on top (:func:`protocol_from_args`). The
library validates; :func:`blame` puts the option's name in front of a library error, so the
user reads ``--reflex-delay-ms 500: reflex delay_s must lie in [0, 0.2] s``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import re
from collections.abc import Iterator
from dataclasses import fields, replace

__all__ = ["CLIError", "add_protocol_options", "add_output_options", "protocol_from_args", "describe_profile",
           "parse_velocities", "blame", "option_for_library_error", "resolve_dtype_device", "MAX_VELOCITIES",
           "PROFILES"]

MAX_VELOCITIES = 2000


class CLIError(ValueError):
    """Bad command-line input (exit status 2)."""


PROFILES = ("published", "physiological")


def _profile(name: str):
    from torchelbow.experiment.protocol import protocol_profile

    return protocol_profile(name)


def _ms(seconds) -> str:
    return "every step" if seconds is None else f"{1000.0 * float(seconds):g} ms"


#: library field name → the option that sets it (to name the option in a library error)
FIELD_OPTIONS: dict[str, str] = {
    "start_deg": "--start-angle", "end_deg": "--end-angle", "hold_before_s": "--hold-before-s",
    "hold_after_s": "--hold-after-s", "delay_s": "--reflex-delay-ms", "period_s": "--reflex-period-ms",
    "muscles": "--reflex-muscles", "torque_limit_nm": "--torque-limit-nm", "normalizers": "--normalizers", "normalisers": "--normalizers",
    "max_velocity_deg_s": "--velocities", "stretch velocity": "--velocities", "checkpoint_every": "--checkpoint-every",
    "profile": "--profile", "ramp": "--ramp", "accel_time_s": "--accel-time-s",
    "passive_compensation": "--passive-compensation",
}


def option_for_library_error(message: str) -> str | None:
    """The option(s) whose library fields a library error names, ``"--a/--b"`` in the order they appear
    (``None`` if the message names an option already, or no known field)."""
    if re.search(r"(^|\s)--[a-z]", message):
        return None
    found: dict[str, int] = {}
    for name, option in FIELD_OPTIONS.items():
        m = re.search(rf"(?<![A-Za-z_]){re.escape(name)}(?![A-Za-z_])", message)
        if m and (option not in found or m.start() < found[option]):
            found[option] = m.start()
    return "/".join(sorted(found, key=found.get)) or None


@contextlib.contextmanager
def blame(option: str, value: object = None) -> Iterator[None]:
    """Re-raise a library ``ValueError``/``TypeError`` raised while applying ``option`` as a
    :class:`CLIError` that starts with the option (and the value the user gave)."""
    try:
        yield
    except CLIError:
        raise
    except (ValueError, TypeError) as exc:
        shown = "" if value is None else f" {value}"
        raise CLIError(f"{option}{shown}: {exc}") from None


def parse_velocities(text: str, option: str = "--velocities") -> list[float]:
    """``"10:90:10"`` (start:stop:step, stop included), ``"10,30,90"`` or ``"90"`` → velocities (°/s).
    An empty string is refused (it does not mean "the default")."""
    text = str(text).strip()
    usage = f"{option} expects a list like 10,30,90 or a range start:stop:step like 10:90:10 (°/s), got {text!r}"
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise CLIError(usage)
            start, stop, step = parts
            if not all(math.isfinite(x) for x in parts):
                raise CLIError(f"{option}: start, stop and step must be finite numbers, got {text!r}")
            if step <= 0:
                raise CLIError(f"{option}: the step must be > 0 °/s, got {step:g}")
            if stop < start:
                raise CLIError(f"{option}: the range's stop ({stop:g}) must not be below its start ({start:g})")
            n = int(math.floor((stop - start) / step + 1e-9)) + 1
            if n > MAX_VELOCITIES:
                raise CLIError(f"{option}: {n} velocities requested, at most {MAX_VELOCITIES} allowed")
            values = [round(start + k * step, 10) for k in range(n)]
        else:
            items = text.split(",")
            if any(not p.strip() for p in items):
                raise CLIError(usage)
            values = [float(p) for p in items]
    except ValueError as exc:
        if isinstance(exc, CLIError):
            raise
        raise CLIError(usage) from None
    if len(set(values)) != len(values):
        raise CLIError(f"{option} contains duplicate velocities: {text!r}")
    return values


def add_protocol_options(p: argparse.ArgumentParser, *, velocities: str | None = None, backend: bool = True,
                         profile_default: str = "published") -> None:
    """The stretch protocol's options (profile, angles, holds, ramp, compensation, reflex timing and
    muscles, normalisers, robot limit) and the numerics (dtype, device, backend). Every protocol
    option defaults to the chosen ``--profile``'s value (shown in ``--help``).
    ``velocities``: the default shown for ``--velocities`` (``None`` = the command has none)."""
    pub, phy = _profile("published"), _profile("physiological")

    def both(get, fmt=str) -> str:
        a, b = fmt(get(pub)), fmt(get(phy))
        return f"default {a}" if a == b else f"default: published {a}, physiological {b}"

    g = p.add_argument_group("stretch protocol (defaults: the --profile, torchelbow.StretchProtocol.<profile>())")
    g.add_argument("--profile", choices=PROFILES, default=profile_default,
                   help="published: the settings that made the paper's figures (reflex every 20 ms, no delay, "
                        "recorded robot trajectories, passive feed-forward, the paper's normalisers, λ_f = 0); "
                        "physiological: the paper's text (30 ms delay, reflex every step, smooth ramp, no "
                        f"feed-forward) (default {profile_default})")
    if velocities is not None:
        g.add_argument("--velocities", default=None,
                       help=f"stretch velocities in °/s: start:stop:step (stop included) or a list 10,30,90 "
                            f"(default {velocities})")
    g.add_argument("--start-angle", type=float, default=None,
                   help=f"start elbow angle, deg (clinical, 180 = extended; {both(lambda q: q.start_deg, '{:g}'.format)})")
    g.add_argument("--end-angle", type=float, default=None,
                   help=f"end elbow angle, deg ({both(lambda q: q.end_deg, '{:g}'.format)})")
    g.add_argument("--hold-before-s", type=float, default=None,
                   help=f"hold before the ramp, s ({both(lambda q: q.hold_before_s, '{:g}'.format)})")
    g.add_argument("--hold-after-s", type=float, default=None,
                   help=f"hold after the ramp, s ({both(lambda q: q.hold_after_s, '{:g}'.format)})")
    g.add_argument("--ramp", choices=("recorded", "smooth", "step"), default=None,
                   help="robot trajectory: recorded (the real robot's recording of each velocity where one exists, "
                        "else the smooth ramp), smooth (constant velocity with finite-acceleration blends) or step "
                        f"(instantaneous velocity step) ({both(lambda q: q.ramp)})")
    g.add_argument("--accel-time-s", type=float, default=None,
                   help="the smooth ramp's acceleration time, s (default: close to the recordings, ≈0.1 s at "
                        "10 °/s … ≈0.35 s at 90 °/s)")
    g.add_argument("--passive-compensation", default=None, metavar="none|model|FILE.csv",
                   help="robot feed-forward of the relaxed arm's passive torque: none, model (calibrated by a slow "
                        "reflexes-off stretch of the model) or a CSV angle_deg,torque_nm "
                        f"({both(lambda q: q.passive_compensation, lambda v: 'none' if v is None else str(v))})")
    g.add_argument("--normalizers", choices=("derived", "paper"), default=None,
                   help="reflex normalisers l_0, l_r, v_max, f_max: derived from the model and the protocol, "
                        f"or the paper's published table ({both(lambda q: q.normalizers)})")
    g.add_argument("--reflex-delay-ms", type=float, default=None,
                   help=f"reflex feedback delay, ms, [0, {1000 * pub.reflex.max_delay_s:g}] "
                        f"({both(lambda q: q.reflex.delay_s, _ms)})")
    g.add_argument("--reflex-period-ms", type=float, default=None,
                   help="reflex update period in ms with zero-order hold, a multiple of the 2 ms time step "
                        f"({both(lambda q: q.reflex.period_s, _ms)})")
    g.add_argument("--reflex-muscles", default=None,
                   help=f"comma-separated reflex muscles (default {','.join(pub.reflex.muscles)})")
    g.add_argument("--torque-limit-nm", type=float, default=None,
                   help=f"robot torque limit, N·m ({both(lambda q: q.robot.torque_limit_nm, '{:g}'.format)})")
    n = p.add_argument_group("numerics")
    if backend:
        n.add_argument("--backend", choices=("torch", "mujoco"), default="torch",
                       help="torch (this package) or mujoco (reference path, float64 CPU) (default torch)")
        n.add_argument("--compile", choices=("off", "aot", "step", "scan"), default="off",
                       help="torch backend: 'aot' compiles this run's step ahead of time, once per configuration "
                            "on this machine (about a minute; later runs of the same configuration load it in "
                            "milliseconds and simulate ~10x faster than eagerly); 'step' / 'scan' run through "
                            "torch.compile (built once per machine and cached on disk, seconds to load in each "
                            "process / faster per step, built again in every process) (default off: eager)")
    n.add_argument("--dtype", choices=("float32", "float64"), default="float64", help="default float64")
    n.add_argument("--device", default="cpu", help="torch device: cpu or cuda[:N] (default cpu)")


def add_output_options(p: argparse.ArgumentParser, *, out_default: str) -> None:
    g = p.add_argument_group("output")
    g.add_argument("--out", default=out_default,
                   help=f"output folder (default {out_default}); must be new or empty, or a previous run with "
                        "--overwrite")
    g.add_argument("--overwrite", action="store_true", help="replace the previous run in --out")
    g.add_argument("--no-progress", action="store_true", help="no progress bars")


def protocol_from_args(args: argparse.Namespace):
    """``--profile``'s protocol with the options the user gave applied; every value is checked by the
    library's constructors, errors named by the option. The profile's name stays and
    ``profile_deviations()`` lists what the options changed."""
    proto = _profile(args.profile)
    changes: dict[str, object] = {}
    for option, attr, field in (("--start-angle", "start_angle", "start_deg"), ("--end-angle", "end_angle", "end_deg"),
                                ("--hold-before-s", "hold_before_s", "hold_before_s"),
                                ("--hold-after-s", "hold_after_s", "hold_after_s"),
                                ("--ramp", "ramp", "ramp"), ("--accel-time-s", "accel_time_s", "accel_time_s"),
                                ("--normalizers", "normalizers", "normalizers")):
        value = getattr(args, attr, None)
        if value is not None:
            changes[field] = value
    if args.passive_compensation is not None:
        pc = args.passive_compensation.strip()
        changes["passive_compensation"] = None if pc.lower() == "none" else pc
    reflex = proto.reflex
    if args.reflex_delay_ms is not None:
        with blame("--reflex-delay-ms", f"{args.reflex_delay_ms:g}"):
            reflex = replace(reflex, delay_s=args.reflex_delay_ms / 1000.0)
    if args.reflex_period_ms is not None:
        with blame("--reflex-period-ms", f"{args.reflex_period_ms:g}"):
            reflex = replace(reflex, period_s=args.reflex_period_ms / 1000.0)
    if args.reflex_muscles is not None:
        muscles = tuple(m.strip() for m in args.reflex_muscles.split(","))
        with blame("--reflex-muscles", args.reflex_muscles):
            reflex = replace(reflex, muscles=muscles)
    if reflex is not proto.reflex:
        changes["reflex"] = reflex
    if args.torque_limit_nm is not None:
        with blame("--torque-limit-nm", f"{args.torque_limit_nm:g}"):
            changes["robot"] = replace(proto.robot, torque_limit_nm=args.torque_limit_nm)
    known = {f.name for f in fields(proto)}
    assert set(changes) <= known, set(changes) - known
    try:
        return replace(proto, **changes)
    except (ValueError, TypeError) as exc:
        option = option_for_library_error(str(exc))
        raise CLIError(f"{option}: {exc}" if option else str(exc)) from None


def describe_profile(protocol) -> str:
    """``"published"`` or ``"published, changed: reflex.delay_s 0 -> 0.03"`` (what outputs record)."""
    dev = protocol.profile_deviations()
    if not dev:
        return protocol.profile
    return protocol.profile + ", changed: " + ", ".join(f"{k} {a!s} -> {b!s}" for k, (a, b) in dev.items())


def resolve_dtype_device(args: argparse.Namespace):
    """``(torch dtype, torch.device)`` of ``--dtype``/``--device``, checked by the library before any work."""
    import torch

    from torchelbow.conventions import resolve_device

    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    with blame("--device", args.device):
        device = resolve_device(args.device)
    if getattr(args, "backend", "torch") == "mujoco" and (dtype != torch.float64 or device.type != "cpu"):
        raise CLIError("--backend mujoco runs in float64 on the CPU: use --dtype float64 --device cpu")
    if getattr(args, "backend", "torch") == "mujoco" and getattr(args, "compile", "off") != "off":
        raise CLIError(f"--compile {args.compile} compiles the torch backend; --backend mujoco steps MuJoCo: drop "
                       "--compile (or use --backend torch)")
    return dtype, device
