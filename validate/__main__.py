"""python -m validate COMMAND: cross-checks of torchelbow against MuJoCo.

Each subcommand lives in its own module of this package, which defines one function,
``register(subparsers)``: it adds its parser and sets ``func`` (``args -> exit code``) as the
parser default. To add a command, write the module and list it in :data:`COMMAND_MODULES`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: Modules that provide a subcommand, in the order shown by ``--help``.
COMMAND_MODULES: tuple[str, ...] = (".parity", ".bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m validate", description=__doc__.split("\n\n")[0])
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name, __package__).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv  # the command line, for outputs that record how they were made
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
