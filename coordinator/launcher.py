"""``formation run``: start a router, the coordinator and one process per agent, and clean up.

The children are exactly the public commands (``formation router``, ``formation coordinator
SPEC ...``, ``formation agents SPEC ...``) started with :mod:`subprocess` (never a fork of a
process holding a Zenoh session), so what runs here is what runs in containers. ``formation
agents`` imports and checks the spec once and forks one process per agent, each with its own
session, before opening any (:class:`transport.processes.ForkedChildren`): 100 interpreters
importing the same modules on 2 cores took 17-21 s to reach tick 0. With ``--secure`` each agent
has its own credentials and is its own ``formation agent SPEC --id N``.

Process handling:

* every child gets its own process group, so a terminal's Ctrl-C reaches only the launcher,
  which then shuts the run down in order: the signal it got (SIGINT or SIGTERM) to the
  coordinator (it stops at the current tick, tells the agents, writes the outputs so far, says
  which signal stopped it and exits 128 + its number), then the agents, the router last. A second
  signal kills everything at once;
* every child is also asked (``PR_SET_PDEATHSIG``) to receive SIGTERM if the launcher dies, so
  not even a SIGKILLed launcher leaves processes behind;
* whatever happens, each child is waited for, then terminated, then killed, and reaped.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.errors import RunError, UsageError, stderr_line
from formation.extensions import load_recorder
from transport.processes import die_with_parent, free_port, router_port
from transport.security import RECORDER_USER

#: After the coordinator exits, how long agents get to leave on their own (s; they linger <= 3 s).
AGENT_EXIT_S = 4.0
#: After SIGTERM, how long before SIGKILL (s).
TERM_GRACE_S = 3.0
#: How long ``formation run --ros2`` waits for the bridge to listen before it starts the run (s).
ROS2_READY_S = 60.0
#: After an interrupt is forwarded, how long the coordinator gets to write its outputs (s).
INTERRUPT_GRACE_S = 15.0


def formation_command(*args: str) -> list[str]:
    """``formation ARGS`` run with this interpreter (the same installation as the launcher)."""
    return [sys.executable, "-m", "formation", *args]


@dataclass
class Child:
    """A started child process and its role (``router``, ``coordinator``, ``agent-3``)."""

    role: str
    proc: subprocess.Popen[bytes]

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stopped(self) -> bool:
        """Whether the child is stopped (SIGSTOP): it cannot leave on its own."""
        try:
            stat = Path(f"/proc/{self.pid}/stat").read_text()
        except OSError:
            return False
        return stat[stat.rfind(")") + 2:].startswith(("T", "t"))

    def signal(self, signum: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signum)


@dataclass
class Launcher:
    """Starts and supervises the processes of one ``formation run``."""

    spec_path: str
    out_dir: Path
    run_id: str
    mode: str
    connect: str | None = None
    port: int | None = None
    record: bool = True
    recording_id: str | None = None
    quiet: bool = False
    wait_agents_s: float = 60.0
    lease_ms: int = 1000
    live_url: str | None = None
    agent_ids: tuple[int, ...] = ()
    children: list[Child] = field(default_factory=list)
    interrupts: int = 0
    router: Child | None = None
    failed: bool = False
    last_signal: int = signal.SIGINT
    secure: bool = False
    ros2_domain: int | None = None  # start `formation ros2` (the ROS 2 bridge) on this domain
    neighbours: dict[int, tuple[int, ...]] = field(default_factory=dict)
    tls: Any = None  # transport.security.TlsFiles with --secure and TLS
    secrets: Any = None  # transport.security.RunSecurity of a --secure run
    secrets_root: Path | None = None
    started_wall: float = 0.0  # time.time() at the start (parts older than this are not this run's)
    router_in_coordinator: bool = False  # no router process: the coordinator serves (formation coordinator --serve)

    def _start(self, role: str, args: list[str], stderr: int | None = None, stdout: int | None = None) -> Child:
        proc = subprocess.Popen(formation_command(*args), stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr,
                                process_group=0,
                                preexec_fn=die_with_parent)
        child = Child(role, proc)
        self.children.append(child)
        return child

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.interrupts += 1
        self.last_signal = signum

    # ------------------------------------------------------------------ starting

    def _start_router(self) -> str:
        """Start ``formation router`` on loopback; returns the endpoint the others connect to.

        The others are started right away (in parallel with the router's start-up): they keep
        trying to connect until it listens.
        """
        port = self.port if self.port is not None else router_port()
        endpoint = f"tls/localhost:{port}" if self.tls is not None else f"tcp/127.0.0.1:{port}"
        extra = ["--security-config", str(self.secrets.router_config)] if self.secrets is not None else []
        self.router = self._start("router", ["router", "--listen", endpoint, "--lease-ms", str(self.lease_ms),
                                             "--quiet", *extra], stderr=subprocess.PIPE)
        return endpoint

    def _start_ros2(self, common: list[str]) -> None:
        """Start ``formation ros2`` and wait for its line on stdout: it then listens to the run."""
        import select

        child = self._start("ros2", ["ros2", self.spec_path, *common, "--domain", str(self.ros2_domain)],
                            stdout=subprocess.PIPE)
        assert child.proc.stdout is not None
        deadline = time.monotonic() + ROS2_READY_S
        while time.monotonic() < deadline and not self.interrupts:
            ready, _, _ = select.select([child.proc.stdout], [], [], 0.1)
            if ready:
                if child.proc.stdout.readline():
                    return
                raise RunError(f"the ROS 2 bridge (formation ros2) exited with code {child.proc.wait()} before "
                               "it was ready (its message above)")
        if self.interrupts:
            raise KeyboardInterrupt  # (run() returns 128 + the signal and stops what was started)
        raise RunError(f"the ROS 2 bridge (formation ros2) was not ready within {ROS2_READY_S:g} s")

    def _write_secrets(self) -> None:
        """``--secure``: fresh credentials and the access-control policy in a private temp dir."""
        from transport.keys import KeySpace
        from transport.security import write_run_security

        self.secrets_root = Path(tempfile.mkdtemp(prefix="formation-secure-"))  # mode 0700
        self.secrets = write_run_security(self.secrets_root / "run", KeySpace(self.run_id), self.neighbours,
                                          self.tls)

    def _login_args(self, user: str) -> list[str]:
        if self.secrets is None:
            return []
        args = ["--credentials", str(self.secrets.credentials_of(user))]
        ca = self.secrets.tls_ca_of(user)
        return args + (["--tls-ca", str(ca)] if ca is not None else [])

    def _piece_args(self, endpoint: str) -> list[str]:
        return ["--connect", endpoint, "--run-id", self.run_id, "--lease-ms", str(self.lease_ms)]

    # ------------------------------------------------------------------ running

    def run(self) -> int:
        """Run the whole thing; returns the coordinator's exit code (130 after an interrupt)."""
        self.started_wall = time.time()
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            if self.secure:
                self._write_secrets()
            if self.router_in_coordinator:
                endpoint = f"tcp/127.0.0.1:{self.port if self.port is not None else router_port()}"
            else:
                endpoint = self.connect if self.connect else self._start_router()
            common = self._piece_args(endpoint)
            if self.ros2_domain is not None:  # (first, and awaited: it hears every tick from tick 0)
                self._start_ros2(common)
            if self.record:
                live = ["--viewer", self.live_url] if self.live_url else []
                rid = ["--recording-id", self.recording_id] if self.recording_id else []
                self._start("recorder", ["recorder", self.spec_path, "--out", str(self.out_dir), *common, *rid, *live,
                                         *self._login_args(RECORDER_USER)])
            session = (["--serve", endpoint, "--run-id", self.run_id, "--lease-ms", str(self.lease_ms)]
                       if self.router_in_coordinator else common)
            coordinator_args = ["coordinator", self.spec_path, "--out", str(self.out_dir), "--mode", self.mode,
                                "--wait-agents", f"{self.wait_agents_s:g}", *session, *self._login_args("coordinator"),
                                "--recorder" if self.record else "--no-record", "--no-verdict-line"]
            if self.quiet:
                coordinator_args.append("--quiet")
            coordinator = self._start("coordinator", coordinator_args)
            no_telemetry = [] if self.record else ["--no-record"]
            if self.secrets is None:  # one pre-imported parent forks them all (`formation agents`)
                self._start("agents", ["agents", self.spec_path, *common, *no_telemetry])
            else:  # each with its own credentials
                for agent_id in self.agent_ids:
                    self._start(f"agent-{agent_id}", ["agent", self.spec_path, "--id", str(agent_id), *common,
                                                      *no_telemetry, *self._login_args(f"agent-{agent_id}")])
            return self._supervise(coordinator)
        except KeyboardInterrupt:
            return 128 + self.last_signal
        except BaseException:
            self.failed = True
            raise
        finally:
            self._cleanup()
            if self.secrets_root is not None:  # the run's secrets do not outlive it
                shutil.rmtree(self.secrets_root, ignore_errors=True)
            for s, h in previous.items():
                signal.signal(s, h)

    def _supervise(self, coordinator: Child) -> int:
        forwarded_at: float | None = None
        while coordinator.alive():
            if self.router is not None and not self.router.alive():
                self.failed = True
                raise RunError(f"the local router exited: {_last_line(self.router.proc)}")
            if self.interrupts >= 2:
                _kill_all(self.children)
                break
            if self.interrupts == 1 and forwarded_at is None:
                coordinator.signal(self.last_signal)  # the signal that arrived: it says which one
                forwarded_at = time.monotonic()
            if forwarded_at is not None and time.monotonic() - forwarded_at > INTERRUPT_GRACE_S:
                break
            with contextlib.suppress(subprocess.TimeoutExpired):
                coordinator.proc.wait(0.05)
        if self.interrupts:
            return 128 + self.last_signal
        code = coordinator.proc.returncode
        if code is not None and code < 0:  # killed: it could not say anything itself
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            stderr_line(f"formation: error: the coordinator (pid {coordinator.pid}) was killed by {name}; the "
                        f"outputs so far (the last checkpoint) are in {self.out_dir}")
        return code if code is not None and code >= 0 else 128 - (code or 0)

    def _cleanup(self) -> None:
        agents = [c for c in self.children if c.role.startswith("agent") or c.role in ("recorder", "ros2")]
        coordinator = [c for c in self.children if c.role == "coordinator"]
        routers = [c for c in self.children if c.role == "router"]
        if self.failed:  # something broke: no orderly shutdown, SIGTERM everyone now
            _stop(self.children, grace=0.0)
            return
        _stop(coordinator, grace=0.0 if self.interrupts >= 2 else 2.0, first=signal.SIGINT)
        _stop(agents, grace=0.0 if self.interrupts >= 2 else AGENT_EXIT_S)
        _stop(routers, grace=0.0)


def _last_line(proc: subprocess.Popen[bytes]) -> str:
    """The last line a finished child wrote on its (piped) stderr, without the CLI prefix."""
    data = proc.stderr.read() if proc.stderr is not None else b""
    lines = [ln.strip() for ln in data.decode(errors="replace").splitlines() if ln.strip()]
    line = lines[-1] if lines else f"exit code {proc.returncode}"
    return line.removeprefix("formation: error: ")


def _stop(children: list[Child], grace: float = 0.0, first: int = signal.SIGTERM) -> None:
    """Wait up to ``grace`` s for ``children`` to exit, then signal ``first``, SIGTERM, SIGKILL; reap."""
    for c in children:
        if c.alive() and c.stopped():  # frozen: no point waiting for it
            c.signal(signal.SIGTERM)
            c.signal(signal.SIGCONT)
    deadline = time.monotonic() + grace
    for c in children:
        with contextlib.suppress(subprocess.TimeoutExpired):
            c.proc.wait(max(0.0, deadline - time.monotonic()))
    for signum in dict.fromkeys((first, signal.SIGTERM)):
        for c in children:
            c.signal(signum)
            if signum == signal.SIGTERM:
                c.signal(signal.SIGCONT)  # a stopped (SIGSTOP) child handles SIGTERM only once resumed
        deadline = time.monotonic() + TERM_GRACE_S
        for c in children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(max(0.0, deadline - time.monotonic()))
    _kill_all(children)


def _kill_all(children: list[Child]) -> None:
    for c in children:
        c.signal(signal.SIGKILL)
    for c in children:
        c.proc.wait()
        if c.proc.stderr is not None:
            c.proc.stderr.close()


#: CPU one process of a real-time run takes per tick (s), whatever the period: its messages and
#: wake-ups. Measured with bench/realtime.py's watcher on the 2-core development VM: 12.5 ms for
#: the 22 processes of a 20-agent run, 5.5 ms for the 13 of a 10-agent run (0.42-0.57 ms each).
PROCESS_TICK_CPU_S = 0.5e-3


def overload_warning(processes: int, dt: float, n_cores: int) -> str | None:
    """The warning line for a real-time run of ``processes`` on this host's ``n_cores`` at period
    ``dt`` (s) when they plainly cannot keep it: ``processes`` x :data:`PROCESS_TICK_CPU_S` is
    more CPU per tick than the cores have in one period; None otherwise."""
    need = processes * PROCESS_TICK_CPU_S
    have = n_cores * dt
    if need <= have:
        return None
    return (f"formation run: warning: real time cannot hold here: {processes} processes need about "
            f"{1e3 * need:.3g} ms of CPU per tick ({1e3 * PROCESS_TICK_CPU_S:g} ms each, measured), more than "
            f"the {1e3 * have:.3g} ms that {n_cores} cores have in a period of {1e3 * dt:g} ms; expect stale "
            "commands (fewer agents per host, more hosts, or a longer dt)")


def new_run_id() -> str:
    """A fresh random run id (12 hex digits)."""
    return uuid.uuid4().hex[:12]


def spawn_live_viewer() -> str:
    """Start a native Rerun viewer for live data (left open after the run); its gRPC URL."""
    _proc, url = load_recorder("viewer", "--spawn")(free_port())
    return str(url)


def check_port(port: int | None) -> None:
    if port is not None and not 1 <= port <= 65535:
        raise UsageError(f"--port: expected a TCP port in [1, 65535], got {port}")


def run_distributed(spec: str | Path, out: str | Path, *, mode: str | None = None, record: bool = False,
                    quiet: bool = True, port: int | None = None, connect: str | None = None,
                    extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run the spec file ``spec`` distributed, as ``formation run SPEC --out OUT`` does (a router
    unless ``connect`` names one, the coordinator, one process per agent), and return its
    ``summary.json``. ``extra`` are further ``formation run`` flags (e.g. ``("--secure",)``).

    The public entry point for scripts and notebooks (the core's :func:`formation.simulate` is
    the reference). A non-zero exit raises: :class:`~formation.errors.AgentLostError` (an agent
    was lost), :class:`~formation.errors.RunError` (could not start or finish), or the spec's
    :class:`~formation.errors.SpecError`; outputs written so far stay in ``out``.
    """
    from formation.cli import build_parser
    from formation.errors import AgentLostError

    argv = ["run", str(spec), "--out", str(out)]
    argv += ["--mode", mode] if mode else []
    argv += [] if record else ["--no-record"]
    argv += ["--quiet"] if quiet else []
    argv += ["--port", str(port)] if port is not None else []
    argv += ["--connect", connect] if connect else []
    args = build_parser().parse_args([*argv, *extra])
    code = int(args.handler(args))
    if code == AgentLostError.exit_code:
        raise AgentLostError(f"{spec}: an agent was lost (see {Path(out) / 'summary.json'})")
    if code != 0:
        raise RunError(f"{spec}: formation run exited with code {code}")
    from formation.outputs import read_summary

    return read_summary(Path(out))
