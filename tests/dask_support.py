"""Real Dask clusters for the sweep tests: ``dask scheduler`` and ``dask worker`` processes (ports
25400-25599), optionally inside a network namespace; no mocks.

A test waits for what the scheduler reports (its worker count, asked with a real client in a
short-lived process, in the scheduler's namespace when there is one), never for a fixed time.
:meth:`DaskProcesses.close` kills every process group it started and checks each is gone.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from tests.distributed_support import alive, children, wait_gone
from tests.worker_ports import worker_ports

PORT_RANGE = worker_ports(25400, 25599)
DASK = str(Path(sys.executable).with_name("dask"))
#: How long a cluster process may take to start or to register on a loaded 2-core machine (s):
#: about a second each when idle; the margin is for the other test processes.
START_TIMEOUT_S = 60.0

_WAIT_FOR_WORKERS = """
import sys
from distributed import Client
with Client(sys.argv[1], timeout=float(sys.argv[3])) as client:  # connecting waits for the scheduler
    if int(sys.argv[2]) > 0:
        client.wait_for_workers(int(sys.argv[2]), timeout=float(sys.argv[3]))
    print(len(client.scheduler_info()["workers"]))
"""


def in_netns(netns: str | None, cmd: list[str]) -> list[str]:
    return cmd if netns is None else ["ip", "netns", "exec", netns, *cmd]


@dataclass
class DaskProcess:
    role: str
    proc: subprocess.Popen[bytes]
    log: Path

    @property
    def pid(self) -> int:
        return self.proc.pid

    def worker_pid(self) -> int:
        """The worker process: this one (``--no-nanny``) or its nanny's child."""
        kids = children(self.proc.pid)
        return kids[0] if len(kids) == 1 else self.proc.pid

    def tail(self) -> str:
        return f"--- {self.role} rc={self.proc.poll()}\n{self.log.read_text(errors='replace')[-1500:]}"


class DaskProcesses:
    """``dask scheduler`` / ``dask worker`` processes, each in its own session (process group)."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: list[DaskProcess] = []

    def _start(self, role: str, cmd: list[str], netns: str | None) -> DaskProcess:
        log = self.logs / f"{role}.log"
        with log.open("wb") as f:
            proc = subprocess.Popen(in_netns(netns, cmd), stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        p = DaskProcess(role, proc, log)
        self.procs.append(p)
        return p

    def scheduler(self, host: str, port: int, netns: str | None = None) -> str:
        """Start a scheduler on ``host:port``; its address (it may not listen yet)."""
        self._start("scheduler", [DASK, "scheduler", "--host", host, "--port", str(port),
                                  "--dashboard-address", "127.0.0.1:0"], netns)
        return f"tcp://{host}:{port}"

    def worker(self, address: str, name: str, netns: str | None = None, *, nanny: bool = True,
               host: str | None = None) -> DaskProcess:
        """Start a single-threaded worker called ``name`` (with its nanny unless ``nanny`` is False)."""
        cmd = [DASK, "worker", address, "--nthreads", "1", "--name", name, "--no-dashboard",
               "--nanny" if nanny else "--no-nanny"]
        if host is not None:
            cmd += ["--host", host]
        return self._start(f"worker-{name}", cmd, netns)

    def tail(self) -> str:
        return "\n".join(p.tail() for p in self.procs)

    def close(self) -> None:
        """SIGKILL every process group started (a nanny's worker is in its group) and reap."""
        pids = []
        for p in self.procs:
            pids += [p.pid, *children(p.pid)]
            if p.proc.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        for p in self.procs:
            p.proc.wait(timeout=10)
        assert wait_gone(pids, timeout=10) == [], [pid for pid in pids if alive(pid)]


def wait_for_workers(address: str, n: int, netns: str | None = None, timeout: float = START_TIMEOUT_S) -> None:
    """Until the scheduler at ``address`` answers and reports at least ``n`` workers (asked from ``netns``)."""
    done = subprocess.run(in_netns(netns, [sys.executable, "-c", _WAIT_FOR_WORKERS, address, str(n), str(timeout)]),
                          capture_output=True, text=True, timeout=timeout + 40, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout.split()[-1]) >= n, done.stdout
