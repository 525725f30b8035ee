"""Shared fixtures: the paper's specs as editable dicts, the CLI run in-process, the no-process
tripwire; and, under ``CI=true``, a skip that is not on :data:`ALLOWED_SKIPS` fails the test."""

from __future__ import annotations

import _posixsubprocess
import copy
import json
import multiprocessing.process
import os
import signal
import subprocess
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NoReturn

import pytest

from formation.cli import main
from formation.summary import check as check_summary
from tests.tomlwriter import dumps
from tests.worker_ports import worker_ports
from transport.processes import ROUTER_PORTS, ROUTER_PORTS_ENV

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "specs"

# A shell without job control starts a background command (`pytest &`, some CI runners) with
# SIGINT ignored, and children inherit that: Ctrl-C tests would then see processes that cannot be
# interrupted. A handler (unlike SIG_IGN) is reset to the default in every child at exec.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# The runs a worker starts without --port draw their routers' ports from the worker's own slice of
# the default range (children inherit the environment), as the tests' own ports do.
os.environ.setdefault(ROUTER_PORTS_ENV, "{}-{}".format(*worker_ports(*ROUTER_PORTS)))


@pytest.fixture(autouse=True)
def every_summary_validates(request: pytest.FixtureRequest) -> Iterator[None]:
    """After every test that used ``tmp_path``: each ``summary.json`` under it is valid against the
    typed record of :mod:`formation.summary` (its fields, their types, fractions in [0, 1])."""
    tmp: Path | None = request.getfixturevalue("tmp_path") if "tmp_path" in request.fixturenames else None
    yield
    if tmp is None:
        return
    for path in sorted(tmp.rglob("summary.json")):
        try:
            check_summary(json.loads(path.read_text()))
        except ValueError as err:  # msgspec.ValidationError and json.JSONDecodeError are ValueErrors
            pytest.fail(f"{path.relative_to(tmp)} does not match formation/summary.py: {err}", pytrace=False)
#: The only skips a CI run may have (``CI=true``), by the start of their reason, each with why it is
#: allowed there; docs/testing.md ("Skips you may see") lists the same. Any other skip under CI fails the
#: test with its reason: a missing browser or openssl (``./install.sh --browser`` installs both),
#: no network namespaces, a Python that is not the Dockerfile's.
ALLOWED_SKIPS = {
    "the hypervisor stole": "real-time convergence cannot be judged when a hypervisor steals over 10 % of the CPU; "
                            "test_realtime_under_load.py judges it with wide margins whatever the steal",
}


def ci() -> bool:
    """Whether this is a CI run (``CI`` set to true, as CI services do)."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def skip_reason(report: pytest.TestReport) -> str:
    """The reason of a skipped test's report (pytest keeps it as ``(file, line, "Skipped: reason")``)."""
    longrepr = report.longrepr
    text = longrepr[2] if isinstance(longrepr, tuple) else str(longrepr)
    return text.removeprefix("Skipped: ")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """Under CI, a skip not on :data:`ALLOWED_SKIPS` becomes a failure that names its reason."""
    outcome = yield
    report: pytest.TestReport = outcome.get_result()  # type: ignore[attr-defined]
    if not (ci() and report.skipped) or hasattr(report, "wasxfail"):
        return
    reason = skip_reason(report)
    if any(reason.startswith(allowed) for allowed in ALLOWED_SKIPS):
        return
    report.outcome = "failed"
    report.longrepr = (f"skipped under CI=true, where only the skips of tests/conftest.py ALLOWED_SKIPS "
                       f"(docs/testing.md, \"Skips you may see\") may happen: {reason}")


def spec_dict(name: str) -> dict[str, Any]:
    """A paper spec (``specs/<name>.toml``) as a fresh mutable dict."""
    return copy.deepcopy(tomllib.loads((SPECS / f"{name}.toml").read_text()))


@pytest.fixture
def write_spec(tmp_path: Path) -> Callable[[dict[str, Any], str], Path]:
    """Write a spec dict to ``tmp_path/<name>.toml`` and return the path."""

    def write(doc: dict[str, Any], name: str = "spec") -> Path:
        path = tmp_path / f"{name}.toml"
        path.write_text(dumps(doc))
        return path

    return write


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., tuple[int, str, str]]:
    """Run ``formation ARGS`` in-process: returns (exit code, stdout, stderr)."""

    def run(*args: str) -> tuple[int, str, str]:
        code = main(list(args))
        out, err = capsys.readouterr()
        return code, out, err

    return run


class TripwireError(AssertionError):
    """A process or a Zenoh session was started where none may be (:func:`no_processes_or_sessions`)."""


@pytest.fixture
def no_processes_or_sessions(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Fail on any attempt to start a process or open a Zenoh session; no child left afterwards.

    Every way this project starts a process ends in one of the patched calls: ``subprocess`` and
    multiprocessing's spawn and forkserver contexts (a ``ProcessPoolExecutor``, the sweep's pool)
    in ``_posixsubprocess.fork_exec``, the fork context in ``os.fork``; a multiprocessing
    ``Process.start`` trips before it gets there."""
    import zenoh

    def trip(what: str) -> Callable[..., NoReturn]:
        def tripped(*_args: Any, **_kwargs: Any) -> NoReturn:
            raise TripwireError(f"{what} called where no process or session may start")

        return tripped

    from tests.distributed_support import children

    before = set(children(os.getpid()))
    monkeypatch.setattr(subprocess, "Popen", trip("subprocess.Popen"))
    monkeypatch.setattr(os, "fork", trip("os.fork"))
    monkeypatch.setattr(os, "posix_spawn", trip("os.posix_spawn"))
    monkeypatch.setattr(_posixsubprocess, "fork_exec", trip("_posixsubprocess.fork_exec"))
    monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", trip("multiprocessing Process.start"))
    monkeypatch.setattr(zenoh, "open", trip("zenoh.open"))
    yield
    assert set(children(os.getpid())) <= before
