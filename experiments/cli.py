"""The `delan` command line.

Each command group lives in its own module exposing ``register(subparsers)``; ``main`` wires them.
Errors a user can cause (bad file, unknown system, bad argument, unwritable output, ...) derive from
:class:`sim.errors.DelanError` and are printed as one line on stderr
(``delan: error: <ErrorClass>: <problem>``) with the error's exit code -- 2 for bad input, 1 for a
run that failed its health check, 130 for an interrupt; ``--debug`` (before or after the command)
shows the traceback instead. Argument-parsing errors are one line too (exit 2). The shared checks of
the arguments live in :mod:`experiments.cli_checks`.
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


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line: ``<prog>: error: <message> (see <prog> --help)``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _add_debug_everywhere(parser: argparse.ArgumentParser) -> None:
    """``--debug`` on every sub-command too (``delan data generate ... --debug``)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in set(action.choices.values()):
                if not any("--debug" in a.option_strings for a in sp._actions):
                    sp.add_argument(
                        "--debug", action="store_true", default=argparse.SUPPRESS, help="show full tracebacks"
                    )
                _add_debug_everywhere(sp)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="delan", description="Physics-inspired robot dynamics models: data, training, HIL.")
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
    _add_debug_everywhere(parser)
    return parser


def quiet_warp() -> None:
    """Warp's start-up banner and per-module load lines off for this process (stdout is the command's
    output). Process-wide, so entry points call it (this CLI, worker processes, benchmarks), never a
    library module at import."""
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)


def configure_process() -> None:
    """The process-wide settings of every entry point (this CLI, its worker processes, benchmarks,
    the test suite): quiet Warp (:func:`quiet_warp`) and forward-only Newton modules
    (:func:`sim.newton_options.use_forward_only_newton`: sim never differentiates through Newton)."""
    from sim.newton_options import use_forward_only_newton

    quiet_warp()
    use_forward_only_newton()


def error_line(exc: BaseException) -> str:
    """The one line the CLI prints for ``exc``: class, message and notes (``add_note``), no newline."""
    text = "; ".join([str(exc), *getattr(exc, "__notes__", ())])
    return f"delan: error: {type(exc).__name__}: {' '.join(text.split())}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``delan`` with ``argv``; returns the exit code (never raises, except with ``--debug``)."""
    from sim.errors import DelanError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a one-line parse error (see _Parser)
        return exc.code if isinstance(exc.code, int) else 2
    configure_process()
    try:
        return int(args.func(args) or 0)
    except DelanError as exc:
        if args.debug:
            raise
        print(error_line(exc), file=sys.stderr)
        return int(exc.exit_code)
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("delan: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # an environment failure no check foresaw: still one line
        if args.debug:
            raise
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"delan: error: {type(exc).__name__}: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
