"""``formation view``: errors, and the web viewer served on loopback as a real child process."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import urllib.request
from collections.abc import Callable
from pathlib import Path

import pytest

from formation.cli import main
from formation.errors import RunError
from recording.verify import verify_recording
from recording.viewer import web_url
from tests.distributed_support import wait_gone
from tests.recording_support import (
    PORT_RANGE,
    ROOT,
    alive,
    children_of,
    formation,
    read_recording,
    served_url,
)
from transport.processes import free_port, free_ports


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("view") / "run"
    assert main(["simulate", str(ROOT / "specs" / "rectangle_2d.toml"), "--out", str(out), "--quiet",
                 "--ticks", "50"]) == 0
    return out


def test_view_errors_are_one_line(tmp_path: Path, run_dir: Path, cli: Callable[..., tuple[int, str, str]]) -> None:
    assert cli("view", str(tmp_path / "nope")) == (
        2, "", f"formation: error: {tmp_path / 'nope'}: no such directory (expected the --out DIR of formation "
               "run/simulate)\n")
    assert cli("view", str(tmp_path)) == (
        2, "", f"formation: error: {tmp_path}: no recording.rrd (was the run made with --no-record?)\n")
    assert cli("view", str(run_dir), "--web", "--web-port", "0") == (
        2, "", "formation: error: --web-port: expected a port in 1..65535, got 0\n")
    port = free_port(within=PORT_RANGE)
    assert cli("view", str(run_dir), "--web", "--web-port", str(port), "--grpc-port", str(port)) == (
        2, "", f"formation: error: --web-port and --grpc-port must differ, both are {port}\n")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", port))
        busy.listen()
        grpc = str(free_port(within=PORT_RANGE))
        assert cli("view", str(run_dir), "--web", "--web-port", str(port), "--grpc-port", grpc) == (
            4, "", f"formation: error: port {port} on 127.0.0.1 is already in use\n")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_view_web_serves_and_stops_cleanly(run_dir: Path, sig: signal.Signals) -> None:
    web, grpc = free_ports(2, within=PORT_RANGE)
    proc = subprocess.Popen(formation("view", str(run_dir), "--web", "--web-port", str(web), "--grpc-port", str(grpc)),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = served_url(proc)
        assert url == web_url(web, grpc)
        assert url == (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
                       "&renderer=webgl")
        with urllib.request.urlopen(url, timeout=10) as page:
            assert page.status == 200
            assert b"re_viewer" in page.read()
        kids = children_of(proc.pid)
        assert kids, "the viewer server runs as a child"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=20)
        assert proc.returncode == 128 + sig  # 130 for Ctrl-C, 143 for a SIGTERM (README, exit codes)
        assert err.splitlines()[-1] == ("formation: interrupted" if sig == signal.SIGINT
                                        else "formation: interrupted by SIGTERM")
        assert not wait_gone(list(kids), 5.0)
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", web)) != 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_view_web_killed_outright_takes_its_viewer_server_along(run_dir: Path) -> None:
    web, grpc = free_ports(2, within=PORT_RANGE)
    proc = subprocess.Popen(formation("view", str(run_dir), "--web", "--web-port", str(web), "--grpc-port", str(grpc)),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    kids: set[int] = set()
    try:
        assert served_url(proc) == web_url(web, grpc)  # serving
        kids = children_of(proc.pid)
        assert kids, "the viewer server runs as a child"
        proc.kill()  # no chance to clean up: the kernel's parent-death signal must do it
        proc.wait()
        assert not wait_gone(list(kids), 5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for k in kids:
            if alive(k):
                os.kill(k, signal.SIGKILL)


def test_native_viewer_without_a_display_fails_in_one_line(run_dir: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")}
    done = subprocess.run(formation("view", str(run_dir)), cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=60, check=False)
    assert done.returncode == 4
    assert done.stderr.startswith("formation: error: the native viewer exited with code ")
    assert done.stderr.endswith("(no display? use --web and open the URL in a browser)\n")
    assert done.stderr.count("\n") == 1


def view_web_once(run: Path) -> tuple[list[bytes], str]:
    """``formation view RUN --web`` until it serves, then Ctrl-C: the viewer server's command line
    (read while it runs) and the command's stderr."""
    web, grpc = free_ports(2, within=PORT_RANGE)
    proc = subprocess.Popen(formation("view", str(run), "--web", "--web-port", str(web), "--grpc-port", str(grpc)),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert served_url(proc) == web_url(web, grpc)
        (server,) = children_of(proc.pid)
        args = Path(f"/proc/{server}/cmdline").read_bytes().split(b"\0")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)  # (generous: the server stops in well under a second)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return args, err


def test_view_salvages_an_unfinished_recording_first(tmp_path: Path, run_dir: Path) -> None:
    """A recorder killed mid-run (a compose stack, pieces started by hand) leaves its file without
    Rerun's footer; ``formation view`` rewrites the readable prefix into a valid file before it
    serves it, and says so."""
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    rrd = run / "recording.rrd"
    rows = len(read_recording(rrd).rows("/world/positions", "Points2D:positions")[0])
    os.truncate(rrd, rrd.stat().st_size - 200)  # the footer and the end of the last message are gone
    with pytest.raises(RunError, match="Verification failed"):
        verify_recording(rrd)
    _, err = view_web_once(run)  # serving (after the salvage), then Ctrl-C
    # simulate's summary has no recorder status: the file itself was checked
    assert f"formation view: the recording was not finished; kept what was written: {rrd}\n" in err
    verify_recording(rrd)  # valid now
    salvaged = len(read_recording(rrd).rows("/world/positions", "Points2D:positions")[0])
    assert 0 < salvaged <= rows  # the readable prefix, nothing invented


def test_view_opens_every_segment_and_salvages_the_last(tmp_path: Path, run_dir: Path) -> None:
    """A long run's recording is in segments (``recording/segments.py``); the viewer gets them all,
    in order, and a recorder killed mid-run left only the last one unfinished."""
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    first, last = run / "recording.rrd", run / "recording.001.rrd"
    shutil.copyfile(first, last)  # (a valid segment: the same recording id)
    os.truncate(last, last.stat().st_size - 200)
    server_args, err = view_web_once(run)
    assert server_args[1:4] == [b"--serve-web", bytes(first), bytes(last)]
    assert f"formation view: the recording was not finished; kept what was written: {last}\n" in err
    verify_recording(first)
    verify_recording(last)
