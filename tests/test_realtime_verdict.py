"""A real-time run says when real time was not held: ``timing.realtime_held``, the verdict sentence,
the ``real time not held:`` line of ``formation run`` and ``formation coordinator``, and
fractions that stay within 0-1 with their denominators.

The overloaded run is overloaded by construction, not by luck: at dt = 0.1 ms a command cannot
make the next integration instant, since a message's trip from one Python process to another
through a router alone takes longer than that (about 0.3 ms on loopback, docs/distributed.md),
and an agent needs its truth to arrive before it can answer it. So nearly every command is stale
on any machine; the test asserts only "more than 1 %".
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

from coordinator.launcher import PROCESS_TICK_CPU_S, overload_warning
from tests.distributed_support import formation, new_run_id, router, summary, write_spec
from tests.worker_ports import worker_ports

PORTS = worker_ports(20400, 20799)  # this file's loopback range
DT_OVERLOADED = 1e-4  # s
TICKS = 1000


def overloaded_spec(tmp: Path) -> Path:
    """The rectangle at dt = :data:`DT_OVERLOADED` for :data:`TICKS` ticks."""
    return write_spec(tmp, "rectangle_2d", ticks=TICKS, run={"dt": DT_OVERLOADED, "duration": TICKS * DT_OVERLOADED})


def check_timing(out: Path, ticks: int) -> dict[str, Any]:
    s = summary(out)
    t: dict[str, Any] = s["timing"]
    assert s["completed"] is True
    assert t["realtime_held"] is False
    assert t["integrations"] == 4 * ticks  # each of the 4 agents integrated once per tick
    assert 0 < t["stale_commands"] <= t["integrations"]
    assert t["stale_command_fraction"] == t["stale_commands"] / t["integrations"]
    assert t["stale_command_fraction"] > 0.01
    assert 0 <= t["lost_readings"] <= t["readings"]
    assert t["lost_reading_fraction"] == t["lost_readings"] / t["readings"]
    for agent in s["agents"].values():
        assert agent["integrations"] == ticks
        assert agent["stale_command_fraction"] == agent["stale_commands"] / agent["integrations"]
        assert 0 <= agent["stale_command_fraction"] <= 1
        assert 0 <= agent["lost_reading_fraction"] <= 1
    verdict = t["realtime_verdict"]
    assert isinstance(verdict, str)
    assert verdict.startswith("real time not held: ")
    stale_pct = f"{100 * t['stale_command_fraction']:.1f} % of the commands were stale"
    lost_pct = f"{100 * t['lost_reading_fraction']:.1f} % of the readings lost"
    assert stale_pct in verdict
    assert lost_pct in verdict
    assert f"{t['stale_commands']} of {t['integrations']} integrations" in verdict
    assert f"{t['processes']} processes of the run on this host's {t['cores']} cores" in verdict
    return t


def test_an_overloaded_run_says_real_time_was_not_held(tmp_path: Path) -> None:
    spec = overloaded_spec(tmp_path)
    out = tmp_path / "out"
    done = subprocess.run(formation("run", str(spec), "--out", str(out), "--mode", "realtime", "--no-record",
                                    "--quiet"), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    t = check_timing(out, TICKS)
    assert t["processes"] == 5  # the coordinator and 4 agents on this host (no recorder)
    lines = done.stderr.strip().splitlines()
    assert lines[-1] == t["realtime_verdict"]  # the run's last line, once
    assert sum(line.startswith("real time not held:") for line in lines) == 1
    # warned once before it started: 6 processes (router included) x 0.5 ms > 2 cores x 0.1 ms
    assert lines[0].startswith("formation run: warning: real time cannot hold here: 6 processes need about 3 ms")
    assert sum("real time cannot hold here" in line for line in lines) == 1


def test_the_overload_warning_compares_the_cpu_per_tick_with_the_cores() -> None:
    per = PROCESS_TICK_CPU_S
    assert overload_warning(40, 40 * per / 2, 2) is None  # exactly what 2 cores have in a period: not plainly over
    warning = overload_warning(41, 40 * per / 2, 2)
    assert warning is not None
    assert "41 processes" in warning
    assert "2 cores" in warning
    assert overload_warning(22, 0.01, 2) is None  # 20 agents at dt = 0.01 s: 11 of the 20 ms
    assert overload_warning(42, 0.01, 2) is not None  # 40 agents: 21 ms


def test_the_coordinator_piece_ends_with_the_line_and_lockstep_has_none(tmp_path: Path) -> None:
    spec = overloaded_spec(tmp_path)
    with router(PORTS) as endpoint:
        for mode in ("realtime", "lockstep"):
            run_id = new_run_id("verdict")
            out = tmp_path / mode
            agents = subprocess.Popen(formation("agents", str(spec), "--connect", endpoint, "--run-id", run_id,
                                                "--no-record"), stderr=subprocess.PIPE, text=True)
            done = subprocess.run(formation("coordinator", str(spec), "--out", str(out), "--connect", endpoint,
                                            "--run-id", run_id, "--mode", mode, "--quiet"),
                                  capture_output=True, text=True, timeout=300)
            agents.communicate(timeout=60)
            assert done.returncode == 0, done.stderr
            if mode == "realtime":
                t = check_timing(out, TICKS)
                assert done.stderr.strip().splitlines()[-1] == t["realtime_verdict"]
            else:
                assert "real time" not in done.stderr
                assert "timing" not in summary(out)
