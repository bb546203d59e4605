"""The `delan` command line.

Each command group lives in its own module exposing ``register(subparsers)``; ``main`` wires them.
Errors a user can cause (bad file, unknown system, ...) derive from :class:`sim.errors.DelanError`
and are printed as one line on stderr with exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Command-group modules, in help order. A module that is absent (a later issue) is skipped.
_COMMAND_MODULES = (
    "experiments.cmd_data",
    "experiments.cmd_train",
    "experiments.cmd_reproduce",
    "experiments.cmd_hil",
    "experiments.cmd_sweep",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="delan", description="Physics-inspired robot dynamics models: data, training, HIL."
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from sim.errors import DelanError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DelanError as exc:
        if args.debug:
            raise
        print(f"delan: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
