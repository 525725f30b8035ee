"""Starting Rerun viewers on a recording: the native viewer, or the web viewer served on loopback.

Both run the ``rerun`` CLI that ships with rerun-sdk as a child process; the child is always
stopped (SIGTERM, then SIGKILL) when the caller leaves the ``with`` block, however it leaves,
and gets SIGTERM from the kernel if the caller is killed outright
(:func:`transport.processes.die_with_parent`). The live viewer of ``--spawn`` is the exception:
it is the user's window and stays open.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import tempfile
import time
import urllib.parse
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.errors import RunError
from recording.stream import rerun_executable
from transport.processes import die_with_parent

#: Rerun's default ports: web viewer (HTTP) and gRPC data server.
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876
LOOPBACK = "127.0.0.1"


def web_url(web_port: int, grpc_port: int, host: str = LOOPBACK) -> str:
    """The URL that opens the recording served on ``grpc_port`` in the web viewer on ``web_port``.

    ``renderer=webgl`` makes the viewer use WebGL (works with software rendering, no GPU needed).
    """
    data = urllib.parse.quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
    return f"http://{host}:{web_port}/?url={data}&renderer=webgl"


def stop(proc: subprocess.Popen[Any], timeout: float = 5.0) -> None:
    """Terminate ``proc`` (SIGTERM, then SIGKILL after ``timeout`` s) and reap it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _port_open(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def _last_line(data: bytes | None) -> str:
    lines = [ln.strip() for ln in (data or b"").decode(errors="replace").splitlines() if ln.strip()]
    return lines[-1] if lines else ""


@dataclass(frozen=True)
class WebViewer:
    """A running ``rerun --serve-web``: ``url`` opens the recording in a browser."""

    proc: subprocess.Popen[bytes]
    url: str
    web_port: int
    grpc_port: int


@contextmanager
def serve_web(rrds: Sequence[Path], web_port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT,
              ready_timeout: float = 30.0) -> Iterator[WebViewer]:
    """Serve the files ``rrds`` (a recording's segments: one recording) with the web viewer on
    loopback; yields once the HTTP port accepts connections."""
    if web_port == grpc_port:
        raise RunError(f"--web-port and --grpc-port must differ, both are {web_port}")
    for port in (web_port, grpc_port):
        if _port_open(LOOPBACK, port):
            raise RunError(f"port {port} on {LOOPBACK} is already in use")
    cmd = [str(rerun_executable()), "--serve-web", *map(str, rrds), "--web-viewer-port", str(web_port),
           "--port", str(grpc_port), "--bind", LOOPBACK]
    with tempfile.TemporaryFile() as log:  # not a pipe: nobody drains it while the viewer runs
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
                                preexec_fn=die_with_parent)
        try:
            deadline = time.monotonic() + ready_timeout
            while not (_port_open(LOOPBACK, web_port) and _port_open(LOOPBACK, grpc_port)):
                if proc.poll() is not None:
                    log.seek(0)
                    raise RunError(f"rerun --serve-web exited with code {proc.returncode}: {_last_line(log.read())}")
                if time.monotonic() > deadline:
                    raise RunError(f"rerun --serve-web did not open port {web_port} within {ready_timeout:.0f} s")
                time.sleep(0.05)
            yield WebViewer(proc, web_url(web_port, grpc_port), web_port, grpc_port)
        finally:
            stop(proc)


def run_native(rrds: Sequence[Path], extra: Sequence[str] = ()) -> int:
    """Open the files ``rrds`` (a recording's segments: one recording) in the native viewer and
    wait until it is closed; returns its exit code."""
    cmd = [str(rerun_executable()), *map(str, rrds), *extra]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=die_with_parent)
    try:
        _, err = proc.communicate()
    finally:
        stop(proc)
    if proc.returncode != 0:
        raise RunError(f"the native viewer exited with code {proc.returncode}: {_last_line(err)} "
                       "(no display? use --web and open the URL in a browser)")
    return 0


def spawn_live_viewer(grpc_port: int = DEFAULT_GRPC_PORT,
                      ready_timeout: float = 30.0) -> tuple[subprocess.Popen[bytes], str]:
    """Start a native viewer listening for live data on ``grpc_port``; returns ``(process, gRPC URL)``.

    For ``formation run --spawn``: pass the URL as ``live_url`` to the recorders. The viewer is
    the user's window: the caller leaves it running when the run ends.
    """
    cmd = [str(rerun_executable()), "--port", str(grpc_port), "--bind", LOOPBACK, "--expect-data-soon"]
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
                                start_new_session=True)
        deadline = time.monotonic() + ready_timeout
        while not _port_open(LOOPBACK, grpc_port):
            if proc.poll() is not None:
                log.seek(0)
                raise RunError(f"the viewer exited with code {proc.returncode}: {_last_line(log.read())}")
            if time.monotonic() > deadline:
                stop(proc)
                raise RunError(f"the viewer did not open port {grpc_port} within {ready_timeout:.0f} s")
            time.sleep(0.05)
    return proc, f"rerun+http://{LOOPBACK}:{grpc_port}/proxy"
