"""The benchmark scripts refuse bad arguments with one line naming the flag, exit 2, before they run.

Each case is the real script in its own process; none of them gets as far as starting a run
(no router, no agent), so each takes the time of its imports.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import ROOT

CASES = [
    ("lockstep.py", ["--agents", "4,x"], "--agents: expected comma-separated integers >= 3, got '4,x'"),
    ("lockstep.py", ["--agents", "2"], "--agents: expected comma-separated integers >= 3, got '2'"),
    ("lockstep.py", ["--repeat", "0"], "--repeat: expected a number > 0, got 0"),
    ("lockstep.py", ["--scale", "-1"], "--scale: expected a number > 0, got -1"),
    ("realtime.py", ["--seconds", "0"], "--seconds: expected a number > 1, got 0"),
    ("realtime.py", ["--hogs", "0,-2"], "--hogs: expected comma-separated integers >= 0, got '0,-2'"),
    ("realtime.py", ["--agents", ""], "--agents: expected comma-separated integers >= 4, got ''"),
    ("realtime.py", ["--agents", "20,4,3"], "--agents: expected comma-separated integers >= 4, got '20,4,3'"),
    ("realtime.py", ["--agents", "4,5", "--pairs", "0"], "--pairs: expected an integer >= 1, got 0"),
    ("realtime_pattern.py", ["--graph", "g.json", "--ticks", "10"], "--ticks: expected more than --warmup (50)"),
    ("tick_work.py", ["--agents", "2"], "--agents"),
    ("ros2_bridge.py", ["--ticks", "0"], "--ticks: expected an integer >= 1, got 0"),
    ("ros2_bridge.py", ["--reps", "-1"], "--reps: expected an integer >= 1, got -1"),
    ("crash_rows.py", ["--after", "0"], "--after: expected a number > 0, got 0"),
    ("crash_rows.py", ["--repeat", "0"], "--repeat: expected an integer >= 1, got 0"),
    ("batched_sweep.py", ["--rounds", "0"], "--rounds: expected an integer >= 1, got 0"),
]


@pytest.mark.parametrize(("script", "args", "message"), CASES, ids=[f"{s}{' '.join(a)}" for s, a, _ in CASES])
def test_a_bad_argument_is_one_line_and_exit_2(script: str, args: list[str], message: str) -> None:
    done = subprocess.run([sys.executable, str(ROOT / "bench" / script), *args], capture_output=True, text=True,
                          timeout=120, check=False)  # (imports only: seconds; generous for a loaded machine)
    assert done.returncode == 2, done.stderr
    assert done.stdout == ""
    last = done.stderr.strip().splitlines()[-1]  # (argparse prints the usage line first)
    assert last.startswith(f"{script}: error: "), done.stderr
    assert message in last, done.stderr
    assert "Traceback" not in done.stderr
