"""``formation run --viewer URL`` streams every process of the run to a running Rerun server."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rerun as rr

from recording.stream import rerun_executable
from tests.conftest import ROOT, spec_dict
from tests.distributed_support import wait_port
from tests.recording_support import PORT_RANGE
from tests.tomlwriter import dumps
from transport.processes import free_port

pytestmark = [
    pytest.mark.slow,
    # the server's --save file has no footer (a legacy layout the reader scans whole: fine here)
    pytest.mark.filterwarnings("ignore:RRD file has no footer"),
]


def test_run_streams_to_a_running_viewer(tmp_path: Path) -> None:
    rerun = str(rerun_executable())  # the binary itself: the bin/rerun wrapper would run it as a grandchild
    doc = spec_dict("rectangle_2d")
    doc["run"] = {"dt": 0.01, "duration": 2.0, "seed": 0}
    spec = tmp_path / "short.toml"
    spec.write_text(dumps(doc))
    port = free_port(within=PORT_RANGE)
    live = tmp_path / "live.rrd"
    server = subprocess.Popen([rerun, "--serve-grpc", "--port", str(port), "--save", str(live)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_port(port, server, timeout=30)
        run = subprocess.run(
            [sys.executable, "-m", "formation", "run", str(spec), "--out", str(tmp_path / "out"), "--quiet",
             "--viewer", f"rerun+http://127.0.0.1:{port}/proxy"],
            cwd=ROOT, capture_output=True, text=True, timeout=180,
        )
        assert run.returncode == 0, run.stderr
        # every process flushed and closed its gRPC sink when it exited; the server gives no sign
        # of having taken in the last of it before it writes its file, so it gets a second (ample)
        time.sleep(1.0)
    finally:
        server.send_signal(signal.SIGINT)  # the server finishes its file on SIGINT
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    assert live.exists()
    streamed = rr.chunk.RrdReader(str(live)).recordings()
    saved = rr.chunk.RrdReader(str(tmp_path / "out" / "recording.rrd")).recordings()
    assert [r.recording_id for r in streamed] == [saved[0].recording_id]
    paths = {str(ch.entity_path) for ch in rr.chunk.RrdReader(str(live)).stream(store=streamed[0])}
    assert "/world/positions" in paths
    for agent_id in (1, 2, 3, 4):  # each agent process streamed its own view
        assert any(p.startswith(f"/world/agents/{agent_id}/view") for p in paths), sorted(paths)
