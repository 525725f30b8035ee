"""Every command that takes a SPEC refuses a bad one exactly as ``formation check`` does.

The corpus is the malformed specs of ``tests/test_spec_errors.py`` (structural errors, and the
ill-posed ones: a non-rigid graph, unrealisable distances, a degenerate target, inconsistent
orientation vectors, parallel and too few orientation vectors in 3-D) plus files that are not
specs at all. Each subcommand with a SPEC argument, found in the parser itself (so a new command
is covered, or this test fails until it is listed in :data:`ARGS`), is run in-process on each
case and must

* exit 2 with one line on stderr, the very line ``formation check`` prints for that file (the
  field, the value and what was expected), and nothing on stdout;
* write nothing (the temporary directory holds the spec file and nothing else afterwards);
* start no process and open no Zenoh session: ``subprocess.Popen``, ``os.fork`` and
  ``zenoh.open`` are tripwires that fail the test if called, and the test process has no new
  child afterwards.

``formation agent`` and ``formation coordinator`` are also run as real processes on the
ill-posed cases, against an endpoint where no router listens: they must fail at once with exit 2,
not wait for a router.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from formation.cli import build_parser
from tests.conftest import ROOT
from tests.test_spec_errors import CASES, Doc
from tests.worker_ports import worker_ports
from transport.processes import free_port

#: Loopback ports of this file (nothing listens there: the commands must not even try).
PORTS = worker_ports(24400, 24999)

#: The arguments besides SPEC each command needs to get as far as the spec; ``{out}`` is a path in
#: the test's temporary directory that must still not exist afterwards.
ARGS: dict[str, list[str]] = {
    "check": [],
    "simulate": ["--out", "{out}"],
    "run": ["--out", "{out}"],
    "coordinator": ["--out", "{out}"],
    "agent": ["--id", "1"],  # (an agent writes nothing)
    "agents": [],  # (nor do they; the spec is refused before any fork)
    "recorder": ["--out", "{out}"],
    "sweep": ["--out", "{out}", "--noise", "0,0.01", "--seeds", "2"],
    "compose": ["--out", "{out}"],
    "secrets": ["--run-id", "bad-input", "--out", "{out}"],
    "ros2": [],  # (it writes nothing)
}

#: Specs that are not specs at all: (case id, writer of the file at the given path, expected message).
FILES: list[tuple[str, Callable[[Path], object], str]] = [
    ("missing-file", lambda path: None, r"no such file"),
    ("directory", lambda path: path.mkdir(), r"is a directory, expected a \.toml spec file"),
    ("not-utf8", lambda path: path.write_bytes(b"\xff\xfe\x00name"), r"not UTF-8 text; expected a TOML spec file"),
    ("bad-toml", lambda path: path.write_text("name = 'x'\ndimension = 2\n[[agents]\nid = 1\n"),
     r"invalid TOML: .*\(at line 3"),
]

#: The ill-posed cases of the issue (the structural parse accepts them; only the analysis refuses).
ILL_POSED = ("non-rigid", "unrealisable", "3d-collinear-orientation", "3d-one-orientation-edge")


def spec_commands() -> list[str]:
    """Every subcommand whose parser has a positional SPEC argument."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    found = []
    for name, p in sub.choices.items():
        if any(a.dest == "spec" and not a.option_strings for a in p._actions):
            found.append(name)
    return found


def test_every_spec_command_is_covered() -> None:
    assert sorted(spec_commands()) == sorted(ARGS)


def refuse(cli: Callable[..., tuple[int, str, str]], command: str, spec: Path, tmp: Path) -> str:
    """Run ``formation COMMAND SPEC ...``: exit 2, one line, nothing written; returns the line."""
    out = tmp / "out"
    before = sorted(tmp.rglob("*"))
    args = [a.format(out=out) for a in ARGS[command]]
    code, stdout, stderr = cli(command, str(spec), *args)
    assert (code, stdout) == (2, ""), (command, code, stdout, stderr)
    assert stderr.count("\n") == 1, stderr
    assert stderr.endswith("\n"), stderr
    assert sorted(tmp.rglob("*")) == before, f"formation {command} wrote something"
    return stderr


#: What ``formation check`` said about each case, with the spec's path as ``{spec}`` (the
#: ill-posed cases take up to a second to analyse: once per case is enough).
CHECK_SAYS: dict[str, str] = {}


@pytest.mark.parametrize("command", list(ARGS))
@pytest.mark.parametrize(("case", "factory", "field", "message"), CASES, ids=[c[0] for c in CASES])
def test_malformed_spec_is_refused_like_check(
    command: str, case: str, factory: Callable[[], Doc], field: str, message: str, tmp_path: Path,
    write_spec: Callable[[Doc], Path], cli: Callable[..., tuple[int, str, str]], no_processes_or_sessions: None,
) -> None:
    spec = write_spec(factory())
    line = refuse(cli, command, spec, tmp_path)
    assert re.match(rf"^formation: error: {re.escape(str(spec))}: {re.escape(field)}: {message}", line), line
    if case not in CHECK_SAYS:
        CHECK_SAYS[case] = refuse(cli, "check", spec, tmp_path).replace(str(spec), "{spec}")
    assert line == CHECK_SAYS[case].replace("{spec}", str(spec))


@pytest.mark.parametrize("command", list(ARGS))
@pytest.mark.parametrize(("make", "message"), [c[1:] for c in FILES], ids=[c[0] for c in FILES])
def test_a_file_that_is_no_spec_is_refused(
    command: str, make: Callable[[Path], object], message: str, tmp_path: Path,
    cli: Callable[..., tuple[int, str, str]], no_processes_or_sessions: None,
) -> None:
    spec = tmp_path / "spec.toml"
    make(spec)
    line = refuse(cli, command, spec, tmp_path)
    assert re.match(rf"^formation: error: {re.escape(str(spec))}: {message}", line), line


@pytest.mark.parametrize(("command", "case"), [*(("agent", c) for c in ILL_POSED), ("coordinator", ILL_POSED[0])])
def test_pieces_refuse_an_ill_posed_spec_before_looking_for_a_router(
    command: str, case: str, tmp_path: Path, write_spec: Callable[[Doc], Path],
) -> None:
    """The real process, as a container runs it: no router anywhere, and still exit 2 at once."""
    factory, field = next((c[1], c[2]) for c in CASES if c[0] == case)
    spec = write_spec(factory())
    out = tmp_path / "out"
    extra = ["--id", "1"] if command == "agent" else []
    # one that looked for the router first would wait an hour (--connect-timeout) and hit the
    # timeout of 60 s; start-up and the analysis take about a second, more on a loaded machine
    extra += ["--out", str(out)] if command != "agent" else []  # (an agent writes nothing)
    proc = subprocess.run([sys.executable, "-m", "formation", command, str(spec), *extra,
                           "--connect", f"tcp/127.0.0.1:{free_port(within=PORTS)}", "--connect-timeout", "3600"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert re.fullmatch(rf"formation: error: {re.escape(str(spec))}: {re.escape(field)}: [^\n]+\n", proc.stderr)
    assert not out.exists()


@pytest.mark.parametrize("value", ["1:2", "1:2:x", "1:2:3:4", "a"])
def test_a_malformed_sample_drop_list_is_a_usage_error(
    value: str, cli: Callable[..., tuple[int, str, str]], monkeypatch: pytest.MonkeyPatch,
    no_processes_or_sessions: None,
) -> None:
    """``FORMATION_DROP_SAMPLES`` (the agents' fault injection) is read before any session opens."""
    from agents.process import DROP_SAMPLES_ENV

    monkeypatch.setenv(DROP_SAMPLES_ENV, f"2:1:5, {value}")
    assert cli("agent", str(ROOT / "specs" / "rectangle_2d.toml"), "--id", "1") == (
        2, "", f"formation: error: {DROP_SAMPLES_ENV}: expected AGENT:NEIGHBOUR:TICK entries (integers) separated "
               f"by commas, got {value!r}\n")
