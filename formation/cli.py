"""The ``formation`` command line.

Each subcommand lives in a module that exposes ``register(subparsers)``: the core's own
(``check``, ``simulate``: :mod:`formation.commands`), then those the adapters declare as entry
points of group ``formation.commands`` in ``pyproject.toml`` (:mod:`formation.extensions`), so the
core never names an adapter. Heavy imports (zenoh, rerun, matplotlib) happen inside the handlers,
so ``formation check`` stays fast. A :class:`~formation.errors.FormationError` becomes one line on stderr
(``formation: error: ...``) and its exit code; Ctrl-C exits 130, a :class:`~formation.errors.Terminated`
(SIGTERM) 128 + the signal; anything else is a bug and shows a traceback.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence

# Every array here is small (at most a few thousand entries per operation) and a run is many
# processes on few cores: BLAS threads only add contention (measured up to 100x slower eigen-
# decompositions on a loaded 2-core machine). Must be set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from formation.errors import FormationError, Terminated, stderr_line


class _Parser(argparse.ArgumentParser):
    """argparse with exit code 2 and a one-line message (argparse's default is usage + message)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="formation",
        description="Distributed emulator for rigid-formation control with prescribed orientation.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    from formation import commands, dynamics_commands, law_commands
    from formation.extensions import command_registrars

    commands.register(sub)
    law_commands.register(sub)
    dynamics_commands.register(sub)
    for register in command_registrars():
        register(sub)
    commands.register_info(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``formation`` script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.handler(args)
        return code
    except FormationError as err:
        stderr_line(f"formation: error: {err}")
        return err.exit_code
    except Terminated as err:  # (a KeyboardInterrupt: before it)
        stderr_line(f"formation: interrupted by {signal.Signals(err.signum).name}")
        return 128 + err.signum
    except KeyboardInterrupt:
        stderr_line("formation: interrupted")
        return 128 + signal.SIGINT


if __name__ == "__main__":
    sys.exit(main())
