"""Command line: ``torchelbow stretch`` (one parameter set over velocities), ``torchelbow paper``
(the paper's Table I sweep with its figures) and ``torchelbow fit`` (reflex parameters fitted to
measured curves).

Each subcommand lives in its own module, which defines ``register(subparsers)``: it adds its parser
and sets ``func`` (``args -> exit status``) as the parser default. To add a command, write the
module and list it in :data:`COMMAND_MODULES`. The options the commands share are built once in
:mod:`torchelbow.app.options`; outputs are written atomically (:mod:`torchelbow.app.rundir`).

Exit status: 0 done; 2 bad input — ``torchelbow: error: <message>`` on one line, naming the option
and its allowed range, printed before any simulation (the library validates, this module maps its
``ValueError``/``TypeError``/``KeyError`` to the message); 130 interrupted (Ctrl-C), nothing
written; 1 a run that failed on its own (e.g. a diverged fit).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from torchelbow.app.options import CLIError, option_for_library_error, parse_velocities

__all__ = ["main", "build_parser", "parse_velocities", "CLIError", "COMMAND_MODULES"]

#: Modules that provide a subcommand, in the order shown by ``--help``.
COMMAND_MODULES: tuple[str, ...] = (
    "torchelbow.app.stretch_command",
    "torchelbow.app.paper_command",
    "torchelbow.app.fit_command",
    "torchelbow.app.cohort_command",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"torchelbow: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from torchelbow.app.run import version

    parser = _Parser(prog="torchelbow", description="Stretch a (spastic) MyoSuite elbow with a rehabilitation robot.")
    parser.add_argument("--version", action="version", version=f"torchelbow {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser, required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    msg = " ".join(str(msg).split())
    if not isinstance(exc, CLIError):
        option = option_for_library_error(msg)
        if option is not None:
            msg = f"{option}: {msg}"
    return msg or type(exc).__name__


def _show_library_notes() -> tuple[logging.Handler, int]:
    """The library's INFO notes (e.g. "building the compiled rollout ...", so a first compiled run
    or a fit sitting at 0 % says why) as ``torchelbow: ...`` lines on stderr, for this command only."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("torchelbow: %(message)s"))
    log = logging.getLogger("torchelbow")
    log.addHandler(handler)
    level = log.level
    if level == logging.NOTSET or level > logging.INFO:
        log.setLevel(logging.INFO)
    return handler, level


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``torchelbow`` console script; returns the exit status."""
    handler, level = _show_library_notes()
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help / --version (0) or a usage error (2, message already printed)
            return int(exc.code or 0)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("torchelbow: interrupted; nothing was written to the output folder", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `torchelbow paper | head`: stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except (ValueError, TypeError, KeyError) as exc:
        # CLIError, TrajectoryError, ReferenceCurveError, OutDirError and the library's checks
        print(f"torchelbow: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    finally:  # leave the process' logging as it was (the CLI runs in-process in tests and notebooks)
        logging.getLogger("torchelbow").removeHandler(handler)
        logging.getLogger("torchelbow").setLevel(level)


if __name__ == "__main__":
    sys.exit(main())
