"""The command-line options shared by ``stretch``, ``paper`` and ``fit``, built in one place.

Every protocol option defaults to ``None`` = "the library's value": the defaults shown in
``--help`` are read from the dataclasses (:class:`~torchelbow.experiment.protocol.StretchProtocol`,
:class:`~torchelbow.control.reflex.ReflexConfig`, :class:`~torchelbow.control.robot.RobotGains`),
and only the options a user gives are applied on top of them (:func:`protocol_from_args`). The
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

__all__ = ["CLIError", "add_protocol_options", "add_output_options", "protocol_from_args", "parse_velocities",
           "blame", "option_for_library_error", "resolve_dtype_device", "MAX_VELOCITIES"]

MAX_VELOCITIES = 2000


class CLIError(ValueError):
    """Bad command-line input (exit status 2)."""


def _defaults():
    from torchelbow.control.reflex import ReflexConfig
    from torchelbow.control.robot import RobotGains
    from torchelbow.experiment.protocol import StretchProtocol

    p = StretchProtocol()
    return p, ReflexConfig(), RobotGains()


#: library field name → the option that sets it (to name the option in a library error)
FIELD_OPTIONS: dict[str, str] = {
    "start_deg": "--start-angle", "end_deg": "--end-angle", "hold_before_s": "--hold-before-s",
    "hold_after_s": "--hold-after-s", "delay_s": "--reflex-delay-ms", "period_s": "--reflex-period-ms",
    "muscles": "--reflex-muscles", "torque_limit_nm": "--torque-limit-nm", "normalizers": "--normalizers", "normalisers": "--normalizers",
    "max_velocity_deg_s": "--velocities", "stretch velocity": "--velocities", "checkpoint_every": "--checkpoint-every",
    "profile": "--profile",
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
                         normalizers_default: str | None = None) -> None:
    """The stretch protocol's options (angles, holds, reflex timing and muscles, normalisers, robot
    limit) and the numerics (dtype, device, backend). ``velocities``: the default shown for
    ``--velocities`` (``None`` = the command has no ``--velocities``)."""
    proto, reflex, robot = _defaults()
    norm = normalizers_default or proto.normalizers
    g = p.add_argument_group("stretch protocol (defaults: torchelbow.StretchProtocol)")
    if velocities is not None:
        g.add_argument("--velocities", default=None,
                       help=f"stretch velocities in °/s: start:stop:step (stop included) or a list 10,30,90 "
                            f"(default {velocities})")
    g.add_argument("--start-angle", type=float, default=None,
                   help=f"start elbow angle, deg (clinical, 180 = extended; default {proto.start_deg:g})")
    g.add_argument("--end-angle", type=float, default=None, help=f"end elbow angle, deg (default {proto.end_deg:g})")
    g.add_argument("--hold-before-s", type=float, default=None,
                   help=f"hold before the ramp, s (default {proto.hold_before_s:g})")
    g.add_argument("--hold-after-s", type=float, default=None,
                   help=f"hold after the ramp, s (default {proto.hold_after_s:g})")
    g.add_argument("--normalizers", choices=("derived", "paper"), default=None,
                   help="reflex normalisers l_0, l_r, v_max, f_max: derived from the model and the protocol, "
                        f"or the paper's published table (default {norm})")
    g.add_argument("--reflex-delay-ms", type=float, default=None,
                   help=f"reflex feedback delay, ms, [0, {1000 * reflex.max_delay_s:g}] "
                        f"(default {1000 * float(reflex.delay_s):g})")
    g.add_argument("--reflex-period-ms", type=float, default=None,
                   help="reflex update period in ms with zero-order hold, a multiple of the 2 ms time step "
                        "(default: every step; the published MyoSuite code used 20 ms and no delay)")
    g.add_argument("--reflex-muscles", default=None,
                   help=f"comma-separated reflex muscles (default {','.join(reflex.muscles)})")
    g.add_argument("--torque-limit-nm", type=float, default=None,
                   help=f"robot torque limit, N·m (default {robot.torque_limit_nm:g})")
    n = p.add_argument_group("numerics")
    if backend:
        n.add_argument("--backend", choices=("torch", "mujoco"), default="torch",
                       help="torch (this package) or mujoco (reference path, float64 CPU) (default torch)")
    n.add_argument("--dtype", choices=("float32", "float64"), default="float64", help="default float64")
    n.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    p.set_defaults(_normalizers_default=norm)


def add_output_options(p: argparse.ArgumentParser, *, out_default: str) -> None:
    g = p.add_argument_group("output")
    g.add_argument("--out", default=out_default,
                   help=f"output folder (default {out_default}); must be new or empty, or a previous run with "
                        "--overwrite")
    g.add_argument("--overwrite", action="store_true", help="replace the previous run in --out")
    g.add_argument("--no-progress", action="store_true", help="no progress bars")


def protocol_from_args(args: argparse.Namespace, base=None):
    """``base`` (default ``StretchProtocol()``) with the options the user gave applied; every value is
    checked by the library's constructors, errors named by the option."""
    from torchelbow.experiment.protocol import StretchProtocol

    proto = base if base is not None else StretchProtocol()
    changes: dict[str, object] = {}
    for option, attr, field in (("--start-angle", "start_angle", "start_deg"), ("--end-angle", "end_angle", "end_deg"),
                                ("--hold-before-s", "hold_before_s", "hold_before_s"),
                                ("--hold-after-s", "hold_after_s", "hold_after_s")):
        value = getattr(args, attr, None)
        if value is not None:
            changes[field] = value
    norm = args.normalizers if args.normalizers is not None else getattr(args, "_normalizers_default", None)
    if norm is not None:
        changes["normalizers"] = norm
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


def resolve_dtype_device(args: argparse.Namespace):
    """``(torch dtype, torch.device)`` of ``--dtype``/``--device``, checked before any work."""
    import torch

    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    with blame("--device", args.device):
        device = _check_device(args.device)
    if getattr(args, "backend", "torch") == "mujoco" and (dtype != torch.float64 or device.type != "cpu"):
        raise CLIError("--backend mujoco runs in float64 on the CPU: use --dtype float64 --device cpu")
    return dtype, device


def _check_device(name: str):
    """The library's device check where it has one (protocol helper); see status_app.md."""
    from torchelbow import conventions

    check = getattr(conventions, "check_device", None)
    if check is not None:
        return check(name)
    return _fallback_check_device(name)


def _fallback_check_device(name: str):
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ValueError(f"{name!r} is not a torch device; use cpu or cuda[:N]") from None
    if device.type == "cpu":
        return device
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("CUDA is not available in this torch build or on this machine; use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"there are {torch.cuda.device_count()} CUDA device(s); index {device.index} "
                             "does not exist")
        return device
    raise ValueError(f"device type {device.type!r} is not supported; use cpu or cuda[:N]")
