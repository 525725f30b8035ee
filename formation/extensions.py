"""What the adapters add to the core, found through package metadata (entry points).

The core names no adapter package: each one declares what it adds in ``pyproject.toml``, and
the core looks it up here by entry-point group:

* ``formation.commands``: ``register(subparsers)`` functions adding subcommands to the
  ``formation`` command line (``formation run``, ``formation view``, ...), called in the order
  of their entry-point names (``10-distributed``, ``20-agent``, ...: the ``--help`` order);
* ``formation.recorders``: what the recording adds to a run. ``reference`` writes
  ``recording.rrd`` of a trajectory, called as ``record(spec, analysis, trajectory, out_dir)`` by
  ``formation simulate``; ``viewer`` starts a live viewer, ``viewer(grpc_port) -> (process, url)``
  (``formation run --spawn``); ``salvage`` finishes an unfinished ``recording.rrd``,
  ``salvage(out_dir, who)`` (after ``formation run``).

An extension that is declared but cannot be imported (a missing dependency such as rerun-sdk)
is an error that names the missing module, never a silently skipped feature.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from formation.errors import UsageError

COMMANDS = "formation.commands"
RECORDERS = "formation.recorders"


def _group(group: str) -> list[EntryPoint]:
    """The entry points of ``group`` sorted by name, one per name (the first distribution that
    declares a name wins)."""
    seen: dict[str, EntryPoint] = {}
    for ep in entry_points(group=group):
        seen.setdefault(ep.name, ep)
    return [seen[name] for name in sorted(seen)]


def command_registrars() -> list[Callable[[Any], None]]:
    """The ``register(subparsers)`` functions of every installed command extension."""
    return [ep.load() for ep in _group(COMMANDS)]


def load_recorder(name: str, needed_by: str) -> Callable[..., Any]:
    """The recorder ``name`` of group ``formation.recorders``.

    :class:`~formation.errors.UsageError` (exit 2) naming ``needed_by`` (the flag or file that
    asks for a recording) when no such recorder is installed or it cannot be imported, so a
    command finds out before it writes anything.
    """
    matches = [ep for ep in _group(RECORDERS) if ep.name == name]
    if not matches:
        raise UsageError(f"{needed_by}: no recorder {name!r} is installed (entry point group {RECORDERS!r}); "
                         "pass --no-record to go without a recording")
    try:
        recorder: Callable[..., Any] = matches[0].load()
    except ModuleNotFoundError as err:
        raise UsageError(f"{needed_by}: the recorder {matches[0].value} needs the module {err.name!r}, which is not "
                         "installed; pass --no-record to go without a recording") from None
    return recorder
