"""The project's small exception hierarchy.

Every error a user can cause is a :class:`FormationError`; the CLI turns it into one line on
stderr and the error's ``exit_code``. Nothing else is caught there, so a bug still shows a
traceback.
"""

from __future__ import annotations

import sys


class FormationError(Exception):
    """Base class of every expected, user-facing failure."""

    exit_code: int = 2


class SpecError(FormationError):
    """A spec file that cannot be read, parsed or validated (exit code 2).

    ``field`` is a dotted path into the spec (``edges[2].distance``), ``source`` the file.
    """

    exit_code = 2

    def __init__(self, field: str, message: str, source: str | None = None) -> None:
        self.field = field
        self.message = message
        self.source = source
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = f"{self.source}: " if self.source else ""
        what = f"{self.field}: " if self.field else ""
        return f"{where}{what}{self.message}"

    def with_source(self, source: str) -> SpecError:
        """The same error, attributed to ``source`` (the spec file's path)."""
        return SpecError(self.field, self.message, source)


class IllPosedError(SpecError):
    """A spec that parses but describes a formation the controller cannot stabilise."""


class UsageError(FormationError):
    """Bad command-line usage that argparse cannot catch by itself (exit code 2)."""

    exit_code = 2


class AgentLostError(FormationError):
    """An agent process disappeared during a run with ``on_agent_loss = "abort"`` (exit code 3)."""

    exit_code = 3


class RunError(FormationError):
    """A distributed run that could not start or complete (router unreachable, timeouts; exit 4)."""

    exit_code = 4


class Terminated(KeyboardInterrupt):
    """A stop signal other than Ctrl-C (SIGTERM: a service manager, ``docker stop``) handled like
    Ctrl-C; the CLI exits ``128 + signum`` (143 for SIGTERM) instead of 130 and names the signal."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signum)


def raise_terminated(signum: int, _frame: object) -> None:
    """A signal handler that raises :class:`Terminated` (install it for SIGTERM in the main thread)."""
    raise Terminated(signum)


def stderr_line(text: str) -> None:
    """Write ``text`` and its newline to stderr in one write, and flush.

    The processes of a run share one stderr (the agents forked by ``formation agents``, the pieces
    of ``formation run``), and where stderr is unbuffered (``PYTHONUNBUFFERED``, ``-u``) ``print``
    writes the text and the newline separately: two processes' lines could then run together.
    """
    sys.stderr.write(text + "\n")
    sys.stderr.flush()
