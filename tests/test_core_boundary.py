"""The core (``formation/``) stands alone: it imports no adapter, no zenoh and no rerun, and
what the adapters add reaches it only through entry points (``formation/extensions.py``).

* statically: no module of ``formation/`` imports an adapter package (``transport``, ``agents``,
  ``coordinator``, ``recording``, ``experiments``, ``deploy``, ``ros2``), at any depth of the module;
* at run time: ``formation check`` and ``formation simulate --no-record`` through the CLI load
  neither zenoh nor rerun;
* the adapters' subcommands are there (``formation --help``) in their declared order;
* without rerun, ``formation simulate`` refuses to run without ``--no-record`` (one line, exit 2,
  nothing written) instead of silently writing no recording, and runs with it; so do
  ``formation run`` and ``formation recorder``, before any process or session. Agents and the
  coordinator write no recording and need no rerun (``tests/test_recording_bus.py`` checks that
  their processes never load it).
"""

from __future__ import annotations

import argparse
import ast
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.conftest import ROOT, SPECS

ADAPTERS = ("transport", "agents", "coordinator", "recording", "experiments", "deploy", "ros2")
RECT = SPECS / "rectangle_2d.toml"


def imported_packages(path: Path) -> set[str]:
    """Top-level package of every import statement in ``path`` (function bodies included)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


@pytest.mark.parametrize("path", sorted((ROOT / "formation").rglob("*.py")),
                         ids=lambda p: str(p.relative_to(ROOT / "formation")))
def test_no_core_module_imports_an_adapter(path: Path) -> None:
    bad = imported_packages(path) & {*ADAPTERS, "zenoh", "rerun"}
    assert not bad, f"{path.name} imports {sorted(bad)}"


def test_the_static_check_sees_imports_inside_functions(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from recording.reference import record_trajectory\n    import zenoh\n")
    assert imported_packages(probe) >= {"recording", "zenoh"}


def python(code: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


LOADED = (
    "import sys\n"
    "from formation.cli import main\n"
    "code = main(sys.argv[1:])\n"
    "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'rerun', 'rerun_bindings'))\n"
    "print('loaded:' + ','.join(bad))\n"
    "sys.exit(code)\n"
)


@pytest.mark.parametrize("command", [["check", str(RECT)], ["simulate", str(RECT), "--no-record", "--quiet"]],
                         ids=["check", "simulate"])
def test_the_core_commands_load_neither_zenoh_nor_rerun(command: list[str], tmp_path: Path) -> None:
    if command[0] == "simulate":
        command += ["--out", str(tmp_path / "out")]
    done = python(LOADED, *command)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == "loaded:"


def test_simulate_with_recording_does_load_rerun(tmp_path: Path) -> None:
    """The counter-test of the one above: the probe does see rerun when it is used."""
    done = python(LOADED, "simulate", str(RECT), "--quiet", "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    assert "rerun" in done.stdout.splitlines()[-1].removeprefix("loaded:").split(",")
    assert (tmp_path / "out" / "recording.rrd").is_file()


def test_adapter_subcommands_are_registered_in_order() -> None:
    from formation.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert list(sub.choices) == ["check", "simulate", "laws", "check-law", "dynamics", "run", "router", "coordinator",
                                 "agent", "agents", "recorder", "view", "plot", "sweep", "compose", "secrets", "bag",
                                 "ros2", "info", "native"]


WITHOUT_RERUN = (
    "import sys\n"
    "sys.modules['rerun'] = None  # as if rerun-sdk were not installed: importing it fails\n"
    "from formation.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


def test_simulate_without_rerun_refuses_to_drop_the_recording(tmp_path: Path) -> None:
    out = tmp_path / "out"
    done = python(WITHOUT_RERUN, "simulate", str(RECT), "--out", str(out), "--quiet")
    assert done.returncode == 2, done.stderr
    assert done.stderr == ("formation: error: recording.rrd: the recorder recording.reference:record_trajectory needs "
                           "the module 'rerun', which is not installed; pass --no-record to go without a recording\n")
    assert not out.exists()
    done = python(WITHOUT_RERUN, "simulate", str(RECT), "--out", str(out), "--quiet", "--no-record")
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["spec.toml", "summary.json", "trajectory.npz"]


@pytest.mark.parametrize(("command", "extra"), [("run", []), ("recorder", [])])
def test_distributed_pieces_without_rerun_refuse_before_any_process(
    command: str, extra: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    cli: Callable[..., tuple[int, str, str]], no_processes_or_sessions: None,
) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    out = tmp_path / "out"
    code, stdout, stderr = cli(command, str(RECT), *extra, "--out", str(out))
    assert (code, stdout) == (2, "")
    assert stderr == ("formation: error: recording: needs the module 'rerun', which is not installed; pass "
                      "--no-record to go without a recording\n")
    assert not out.exists()
