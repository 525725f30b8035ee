"""``formation compose`` and the checked-in ``docker-compose.yml``, proved without a Docker engine.

The compose file is parsed with PyYAML (an independent YAML parser, not the generator's code).
The end-to-end test plays Docker Compose by hand: every service that ``docker compose up`` would
start becomes a plain process running the image's entrypoint with the service's ``command`` and
``environment`` (plus the Dockerfile's ``ENV``); each service host name maps to 127.0.0.1 and
each container port to a free loopback port of this test's range; bind-mounted container paths
are rewritten to their host directories (in a temporary project). The processes are stopped the
way ``docker compose up --abort-on-container-exit --exit-code-from coordinator`` stops them: the
first container that exits makes Compose SIGTERM the rest (SIGKILL after the stop grace period),
and the coordinator's exit code is the result. The run's ``summary.json`` must equal that of
``formation run`` on the same spec in lockstep (every field but wall-clock timings, pids and
file paths), and its trajectory must equal ``formation simulate``'s to 1e-9.

The secure profile (``formation compose --secure``, the checked-in ``docker-compose.secure.yml``)
is played the same way, with Compose's rules for it: the one-shot ``secrets`` service runs first
and must exit 0 before the services that depend on it (``service_completed_successfully``)
start, and only attached services (not ``attach: false``) end the stack when they exit. A TLS
endpoint's host maps to ``localhost`` (the name the test certificate is valid for). Processes on
one machine share a user, so what each container may read is checked on its mounts: the files
below a service's bind-mount sources are all it would see.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tests.recording_support import read_recording, verify
from tests.worker_ports import worker_ports
from transport.processes import free_port

ROOT = Path(__file__).resolve().parents[1]
FORMATION = Path(sys.executable).with_name("formation")
SPEC = ROOT / "specs" / "rectangle_2d.toml"
#: Loopback ports reserved for this file's tests (the secure profile's tests have their own).
PORTS = worker_ports(23400, 23499)
SECURE_PORTS = worker_ports(23500, 23599)
#: Docker's default stop grace period (s) before SIGKILL.
STOP_GRACE_S = 10.0
#: Summary fields that legitimately differ between two runs of the same lockstep spec.
RUN_SPECIFIC = {
    "wall_time_s", "ticks_per_s", "startup_s",  # wall-clock timing
    "cpu_steal_fraction",           # what the hypervisor took from this machine meanwhile
    "profile_us_per_tick",          # wall-clock timing
    "truth_resends",                # re-sends after a wall-clock timeout (0 on an idle machine)
    "processes",                    # pids and host names
    "recording",                    # the recording's path, the recorder's memory, batch counts (wall-clock batching)
}


def local_port(taken: set[int], ports: tuple[int, int] | None = None) -> int:
    """A port of ``ports`` (inclusive, default :data:`PORTS`) nobody listens on, nor handed out before (``taken``)."""
    ports = PORTS if ports is None else ports
    for _ in range(200):
        port = free_port(within=ports)
        if port not in taken:
            taken.add(port)
            return port
    raise AssertionError(f"no free port in {ports}")


def run_cli(*args: str, cwd: Path = ROOT, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(FORMATION), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def load_compose(text: str) -> dict[str, Any]:
    doc = yaml.safe_load(text)
    assert isinstance(doc, dict)
    assert set(doc) == {"services"}, doc.keys()
    services = doc["services"]
    assert isinstance(services, dict)
    return services


def short_spec(tmp: Path, duration: float) -> Path:
    """A copy of the default spec in ``tmp/specs/`` with a shorter ``run.duration``."""
    text = SPEC.read_text()
    new, count = re.subn(r"(?m)^duration = [0-9.]+$", f"duration = {duration}", text)
    assert count == 1
    assert tomllib.loads(new)["run"]["duration"] == duration
    (tmp / "specs").mkdir(parents=True, exist_ok=True)
    path = tmp / "specs" / SPEC.name
    path.write_text(new)
    return path


# --------------------------------------------------------------------------- the file itself


def test_checked_in_compose_file_is_what_formation_compose_prints() -> None:
    done = run_cli("compose", "specs/rectangle_2d.toml")
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    assert done.stdout == (ROOT / "docker-compose.yml").read_text(), (
        "docker-compose.yml is stale: regenerate with `formation compose specs/rectangle_2d.toml > docker-compose.yml`")


def test_compose_file_has_a_router_a_coordinator_and_one_container_per_agent() -> None:
    services = load_compose((ROOT / "docker-compose.yml").read_text())
    agent_ids = sorted(a["id"] for a in tomllib.loads(SPEC.read_text())["agents"])  # independent of the loader
    assert agent_ids == [1, 2, 3, 4]
    assert set(services) == {"router", "recorder", "coordinator", "viewer", *(f"agent-{i}" for i in agent_ids)}

    router = services["router"]
    assert router["command"] == ["router", "--listen", "tcp/0.0.0.0:7447"]
    assert "depends_on" not in router
    assert "ports" not in router  # nothing published on the host by default
    run_ids = set()
    for name, svc in services.items():
        assert svc["image"] == "formation-emulator:latest"
        assert svc["build"] == {"context": "."}
        assert svc["restart"] == "no"
        assert svc["init"] is True
        if name in ("router", "viewer"):
            continue
        cmd = svc["command"]
        assert cmd[1] == "/specs/rectangle_2d.toml"
        assert cmd[cmd.index("--connect") + 1] == "tcp/router:7447"
        run_id = cmd[cmd.index("--run-id") + 1]
        run_ids.add(run_id)
        spec_mount = "./specs/rectangle_2d.toml:/specs/rectangle_2d.toml:ro"
        if name in ("coordinator", "recorder"):  # the two writers of ./runs
            assert cmd[0] == name
            assert cmd[cmd.index("--out") + 1] == f"/runs/{run_id}"
            assert svc["volumes"] == [spec_mount, "./runs:/runs"]
            assert svc["depends_on"] == (["router", "recorder"] if name == "coordinator" else ["router"])
            assert ("--recorder" in cmd) == (name == "coordinator")  # the coordinator waits for the recorder
        else:
            assert cmd[0] == "agent"
            assert cmd[cmd.index("--id") + 1] == name.removeprefix("agent-")
            assert "--out" not in cmd
            assert svc["volumes"] == [spec_mount]  # an agent writes nothing
            assert svc["depends_on"] == ["router"]
    assert run_ids == {"compose-rectangle-2d"}  # one fixed run id for the whole stack
    viewer = services["viewer"]
    assert viewer["profiles"] == ["viewer"]  # not started by a plain `docker compose up`
    assert viewer["entrypoint"] == ["rerun"]
    assert all(p.startswith("127.0.0.1:") for p in viewer["ports"])


@pytest.mark.parametrize(("viewer", "secure"), [(False, False), (True, False), (False, True), (True, True)])
def test_every_service_command_is_accepted_by_the_real_cli(viewer: bool, secure: bool) -> None:
    from formation.cli import build_parser

    done = run_cli("compose", "specs/rectangle_2d.toml", *(["--viewer"] if viewer else []),
                   *(["--secure"] if secure else []))
    assert done.returncode == 0, done.stderr
    services = load_compose(done.stdout)
    assert ("secrets" in services) == secure
    parser = build_parser()
    for name, svc in services.items():
        if name == "viewer":
            continue
        args = parser.parse_args(svc["command"])  # argparse exits (SystemExit) on an unknown flag
        assert args.command == svc["command"][0]
        assert callable(args.handler)
        if name != "router":
            assert args.run_id == "compose-rectangle-2d"
        if name not in ("router", "secrets"):
            assert (getattr(args, "viewer", None) is not None) == (viewer and name == "recorder"), name
            assert (args.credentials is not None) == secure, name
        if name == "router":
            assert (args.security_config is not None) == secure


@pytest.mark.slow
def test_viewer_service_command_serves_the_web_viewer_and_the_grpc_proxy() -> None:
    viewer = load_compose((ROOT / "docker-compose.yml").read_text())["viewer"]
    taken: set[int] = set()
    mapping = {}
    for published in viewer["ports"]:
        _, host_port, container_port = published.split(":")
        assert host_port == container_port
        mapping[container_port] = str(local_port(taken))
    args = [mapping.get(a, "127.0.0.1" if a == "0.0.0.0" else a) for a in viewer["command"]]
    rerun = Path(sys.executable).with_name(viewer["entrypoint"][0])
    proc = subprocess.Popen([str(rerun), *args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        waiting = {int(p) for p in mapping.values()}
        while waiting:
            assert proc.poll() is None, f"rerun exited with {proc.returncode}"
            assert time.monotonic() < deadline, f"ports {waiting} never accepted a connection"
            for port in list(waiting):
                with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                    s.settimeout(0.2)
                    if s.connect_ex(("127.0.0.1", port)) == 0:
                        waiting.discard(port)
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def twelve_agent_spec(path: Path) -> None:
    """A rigid 12-agent 2-D spec: a ring with every edge to the next three agents (ids 10..21)."""
    rng = np.random.default_rng(3)
    target = np.c_[np.cos(np.arange(12) * np.pi / 6), np.sin(np.arange(12) * np.pi / 6)] * 5.0
    start = target + rng.normal(scale=0.3, size=target.shape)
    lines = ['name = "ring of 12"', "dimension = 2", ""]
    for k in range(12):
        lines += ["[[agents]]", f"id = {10 + k}", f"position = [{float(start[k, 0])!r}, {float(start[k, 1])!r}]", ""]
    for k in range(12):
        for step in (1, 2, 3):
            j = (k + step) % 12
            lines += ["[[edges]]", f"agents = [{10 + k}, {10 + j}]",
                      f"distance = {float(np.linalg.norm(target[k] - target[j]))!r}", ""]
    path.write_text("\n".join(lines))


def test_compose_prints_one_service_per_agent_for_any_spec(tmp_path: Path) -> None:
    twelve_agent_spec(tmp_path / "ring.toml")
    done = run_cli("compose", "ring.toml", "--mode", "realtime", "--image", "me/formation:1", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    services = load_compose(done.stdout)
    assert sorted(s for s in services if s.startswith("agent-")) == sorted(f"agent-{i}" for i in range(10, 22))
    for i in range(10, 22):
        cmd = services[f"agent-{i}"]["command"]
        assert cmd[:4] == ["agent", "/specs/ring.toml", "--id", str(i)]
        assert services[f"agent-{i}"]["volumes"][0] == "./ring.toml:/specs/ring.toml:ro"
    coordinator = services["coordinator"]["command"]
    assert coordinator[coordinator.index("--mode") + 1] == "realtime"
    assert coordinator[coordinator.index("--run-id") + 1] == "compose-ring-of-12"
    assert {s["image"] for s in services.values()} == {"me/formation:1"}
    # deterministic: the same input gives the same bytes
    assert run_cli("compose", "ring.toml", "--mode", "realtime", "--image", "me/formation:1",
                   cwd=tmp_path).stdout == done.stdout


def test_compose_out_file_paths_are_relative_to_the_file(tmp_path: Path) -> None:
    proj = tmp_path / "proj"
    spec = short_spec(proj, 1.0)
    (proj / "deploy").mkdir()
    done = run_cli("compose", str(spec), "--out", str(proj / "deploy" / "stack.yml"), "--build-context", str(proj),
                   cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""
    services = load_compose((proj / "deploy" / "stack.yml").read_text())
    assert services["agent-1"]["volumes"][0] == "../specs/rectangle_2d.toml:/specs/rectangle_2d.toml:ro"
    assert services["router"]["build"] == {"context": ".."}
    assert not [p.name for p in (proj / "deploy").iterdir() if p.name != "stack.yml"]  # no temporary left


@pytest.mark.parametrize(("args", "message"), [
    (["nope.toml"], r"^formation: error: nope\.toml: no such file$"),
    (["specs/rectangle_2d.toml", "--run-id", "a/b"],
     r"^formation: error: --run-id: expected 1-64 characters from \[A-Za-z0-9_-\] .*, got 'a/b'$"),
    (["specs/rectangle_2d.toml", "--out", "no/such/dir/x.yml"],
     r"^formation: error: --out: directory no/such/dir does not exist$"),
    (["specs/rectangle_2d.toml", "--out", "specs"],
     r"^formation: error: --out: specs is a directory, expected a file name$"),
    (["specs/rectangle_2d.toml", "--image", "a b"],
     r"^formation: error: --image: expected an image name without spaces, got 'a b'$"),
    (["specs/rectangle_2d.toml", "--mode", "fast"],
     r"^formation compose: error: argument --mode: invalid choice: 'fast'"),
    (["specs/rectangle_2d.toml", "--tls-dir", "specs"], r"^formation: error: --tls-dir: only with --secure$"),
    (["specs/rectangle_2d.toml", "--secure", "--tls-dir", "nope"],
     r"^formation: error: --tls-dir: nope is not a directory$"),
    (["specs/rectangle_2d.toml", "--secure", "--tls-dir", "specs"],
     r"^formation: error: --tls-dir: specs has no ca\.pem \(expected ca\.pem, router\.pem, router-key\.pem\)$"),
])
def test_compose_usage_errors_are_one_line(args: list[str], message: str) -> None:
    done = run_cli("compose", *args)
    assert done.returncode == 2
    assert done.stdout == ""
    assert len(done.stderr.splitlines()) == 1, done.stderr
    assert re.match(message, done.stderr.strip()), done.stderr


def test_compose_refuses_a_spec_path_docker_cannot_mount(tmp_path: Path) -> None:
    odd = tmp_path / "a:b.toml"
    shutil.copy(SPEC, odd)
    done = run_cli("compose", odd.name, cwd=tmp_path)
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr == "formation: error: SPEC: a path with ':' cannot be a Docker bind mount, got './a:b.toml'\n"


def test_compose_refuses_an_ill_posed_spec(tmp_path: Path) -> None:
    bad = tmp_path / "flexible.toml"
    bad.write_text('name = "square without diagonal"\ndimension = 2\n'
                   + "".join(f"[[agents]]\nid = {i + 1}\nposition = [{x}, {y}]\n"
                             for i, (x, y) in enumerate([(0, 0), (1, 0), (1, 1), (0, 1)]))
                   + "".join(f"[[edges]]\nagents = [{i}, {j}]\ndistance = 1.0\n"
                             for i, j in [(1, 2), (2, 3), (3, 4), (4, 1)]))
    out = tmp_path / "stack.yml"
    done = run_cli("compose", str(bad), "--out", str(out))
    assert done.returncode == 2
    assert done.stderr.startswith(f"formation: error: {bad}: "), done.stderr
    assert len(done.stderr.splitlines()) == 1, done.stderr
    assert not out.exists()


# --------------------------------------------------------------------------- compose, played by hand


@dataclass
class Container:
    """One service started as a plain process."""

    name: str
    proc: subprocess.Popen[bytes]
    log: Path
    stopped_by_compose: bool = False
    attached: bool = True  # Compose watches it (`attach: false` services do not end the stack)


def dockerfile_runtime() -> tuple[list[str], dict[str, str]]:
    """The image's ENTRYPOINT (exec form) and ENV, from the Dockerfile."""
    text = re.sub(r"\\\n", " ", (ROOT / "Dockerfile").read_text())
    entry = re.search(r"(?m)^ENTRYPOINT\s+(\[.*\])\s*$", text)
    assert entry is not None
    env: dict[str, str] = {}
    for m in re.finditer(r"(?m)^ENV\s+(.*)$", text):
        for item in m.group(1).split():
            key, _, value = item.partition("=")
            env[key] = value
    return list(json.loads(entry.group(1))), env


def depends_on(svc: dict[str, Any]) -> dict[str, str]:
    """``{service: condition}`` of a service's ``depends_on`` (the short form means ``service_started``)."""
    deps = svc.get("depends_on", [])
    if isinstance(deps, list):
        return {str(d): "service_started" for d in deps}
    return {str(name): str(dep.get("condition", "service_started")) for name, dep in deps.items()}


def start_order(services: dict[str, Any]) -> list[str]:
    """Services ``docker compose up`` starts (no ``profiles``), dependencies first."""
    active = [n for n, s in services.items() if not s.get("profiles")]
    order: list[str] = []
    while len(order) < len(active):
        ready = [n for n in active if n not in order and all(d in order for d in depends_on(services[n]))]
        assert ready, f"dependency cycle among {active}"
        order += ready
    return order


def bind_mounts(svc: dict[str, Any], project: Path) -> list[tuple[str, Path]]:
    """(container path, host path) of the service's bind mounts, longest container path first."""
    mounts: list[tuple[str, Path]] = []
    for volume in svc.get("volumes", []):
        host, container = volume.split(":")[:2]
        mounts.append((container, (project / host).resolve()))
    return sorted(mounts, key=lambda m: -len(m[0]))


ENDPOINT = re.compile(r"^(tcp|udp|tls)/([A-Za-z0-9_.-]+):(\d+)$")


def container_args(name: str, svc: dict[str, Any], project: Path, ports: dict[tuple[str, int], int],
                   hosts: set[str]) -> list[str]:
    """The service's command with host names, ports and bind-mounted paths mapped to this machine."""
    mounts = bind_mounts(svc, project)
    for _container, host_path in mounts:
        if not host_path.exists():  # Docker creates a missing bind-mount source as a directory
            host_path.mkdir(parents=True)

    def endpoint(m: re.Match[str]) -> str:
        proto, host, port = m.group(1), m.group(2), int(m.group(3))
        owner = name if host == "0.0.0.0" else host
        assert owner in hosts, f"{name}: endpoint host {host!r} is not a service"
        mapped = "localhost" if proto == "tls" else "127.0.0.1"  # the name the test certificate is valid for
        return f"{proto}/{mapped}:{ports[(owner, port)]}"

    args = []
    for arg in svc["command"]:
        arg = ENDPOINT.sub(endpoint, arg)
        for container, host_path in mounts:
            if arg == container or arg.startswith(container + "/"):
                arg = str(host_path) + arg[len(container):]
                break
        args.append(arg)
    return args


@pytest.fixture
def containers() -> Iterator[list[Container]]:
    """The started services; whatever happens, every one is stopped and reaped at the end."""
    started: list[Container] = []
    try:
        yield started
    finally:
        for c in started:
            if c.proc.poll() is None:
                os.killpg(c.proc.pid, signal.SIGKILL)
        for c in started:
            c.proc.wait(timeout=10)
            with pytest.raises(ProcessLookupError):
                os.killpg(c.proc.pid, 0)  # nothing left in the container's process group


@dataclass
class Stack:
    """A compose project played by hand: its services, where they run, what was started."""

    services: dict[str, Any]
    project: Path
    containers: list[Container]
    ports: dict[tuple[str, int], int]

    @classmethod
    def plan(cls, services: dict[str, Any], project: Path, containers: list[Container], taken: set[int],
             ports: tuple[int, int] | None = None) -> Stack:
        """Every (service, container port) of an endpoint gets a free loopback port of ``ports``."""
        mapping: dict[tuple[str, int], int] = {}
        for name, svc in services.items():
            for arg in svc.get("command", []):
                m = ENDPOINT.match(str(arg))
                if m:
                    owner = name if m.group(2) == "0.0.0.0" else m.group(2)
                    mapping.setdefault((owner, int(m.group(3))), local_port(taken, ports))
        return cls(services, project, containers, mapping)

    def container(self, name: str) -> Container:
        return next(c for c in self.containers if c.name == name)

    def start(self, name: str) -> Container:
        """Start one service's container: the image's entrypoint with its command, env and mounts."""
        entrypoint, image_env = dockerfile_runtime()
        assert entrypoint == ["formation"]
        svc = self.services[name]
        assert "entrypoint" not in svc
        env = {**os.environ, **image_env, **{str(k): str(v) for k, v in svc.get("environment", {}).items()}}
        log = self.project / f"{name}.log"
        with log.open("wb") as f:
            proc = subprocess.Popen([str(FORMATION), *container_args(name, svc, self.project, self.ports,
                                                                     set(self.services))],
                                    cwd=self.project, env=env, stdin=subprocess.DEVNULL, stdout=f,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        container = Container(name, proc, log, attached=svc.get("attach", True) is not False)
        self.containers.append(container)
        return container

    def run_to_completion(self, name: str, timeout_s: float = 60) -> None:
        """Start a one-shot service and wait for it to exit 0 (``service_completed_successfully``)."""
        c = self.start(name)
        c.proc.wait(timeout_s)
        assert c.proc.returncode == 0, (name, c.proc.returncode, c.log.read_text(errors="replace")[-2000:])

    def up(self) -> None:
        """Start every service in dependency order, the way ``docker compose up`` does.

        Compose creates every container before it starts the first, and Docker makes a missing
        bind-mount source an empty directory; here they are all made first, the harder case for
        the ``secrets`` service (its output directory then exists, holding empty directories).
        """
        for name in start_order(self.services):
            for _container, host_path in bind_mounts(self.services[name], self.project):
                if not host_path.exists():
                    host_path.mkdir(parents=True)
        for name in start_order(self.services):
            for dep, condition in depends_on(self.services[name]).items():
                if condition == "service_completed_successfully":
                    one_shot = self.container(dep)
                    one_shot.proc.wait(60)
                    assert one_shot.proc.returncode == 0, one_shot.log.read_text(errors="replace")[-2000:]
                    # an attached container's exit ends a stack run with --abort-on-container-exit
                    assert not one_shot.attached, f"the exit of {dep} would end the stack: it must not be attached"
            self.start(name)

    def wait(self, timeout_s: float) -> int:
        """Until the first attached container exits; then Compose stops the others (SIGTERM, SIGKILL
        after the grace period). Returns the coordinator's exit code."""
        deadline = time.monotonic() + timeout_s
        while all(c.proc.poll() is None for c in self.containers if c.attached):
            assert time.monotonic() < deadline, "the stack did not finish in time"
            time.sleep(0.05)
        for c in self.containers:
            if c.proc.poll() is None:
                c.stopped_by_compose = True
                c.proc.send_signal(signal.SIGTERM)
        stop_deadline = time.monotonic() + STOP_GRACE_S
        for c in self.containers:
            try:
                c.proc.wait(max(0.0, stop_deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()
        coordinator = self.container("coordinator")
        assert coordinator.proc.returncode is not None
        return coordinator.proc.returncode


def compose_up(services: dict[str, Any], project: Path, containers: list[Container], taken: set[int],
               timeout_s: float, ports: tuple[int, int] | None = None,
               while_running: Callable[[Stack], None] | None = None) -> int:
    """``docker compose up --abort-on-container-exit --exit-code-from coordinator``, by hand;
    ``while_running`` is called once every service has started."""
    stack = Stack.plan(services, project, containers, taken, ports)
    stack.up()
    if while_running is not None:
        while_running(stack)
    return stack.wait(timeout_s)


def comparable(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in RUN_SPECIFIC}


def assert_stack_ended_with_the_run(containers: list[Container], code: int) -> None:
    """The coordinator exited 0 and the stack ended because the run ended, cleanly."""
    logs = {c.name: c.log.read_text(errors="replace")[-2000:] for c in containers}
    exits = ", ".join(f"{c.name} {c.proc.returncode}{' (stopped)' if c.stopped_by_compose else ''}" for c in containers)
    coordinator = next(c for c in containers if c.name == "coordinator")
    assert not (coordinator.stopped_by_compose and code == -signal.SIGTERM), (
        f"Compose's SIGTERM (sent when the first container left) killed the coordinator after the run: it must "
        f"ignore stop signals once its outputs are written (under Docker this exits 143); exits: {exits}")
    assert code == 0, (exits, logs)
    by_name = {c.name: c for c in containers}
    # the stack ended because the run ended: whoever left first (the coordinator, or an agent that saw
    # the end of the run) left on its own with 0; the router never leaves by itself
    first = [c for c in containers if c.attached and not c.stopped_by_compose]
    assert first, logs
    assert all(c.proc.returncode == 0 for c in first), logs
    assert all(c.name != "router" for c in first), logs
    assert by_name["router"].stopped_by_compose
    assert by_name["router"].proc.returncode == 0, logs["router"]
    for name, c in by_name.items():
        if name.startswith("agent-") and c.stopped_by_compose:  # stopped by Compose after its run ended
            assert c.proc.returncode in (0, 128 + signal.SIGTERM, -signal.SIGTERM), logs[name]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_compose_stack_as_processes_equals_formation_run(tmp_path: Path, containers: list[Container]) -> None:
    project = tmp_path / "project"
    spec = short_spec(project, 2.0)  # 200 ticks
    done = run_cli("compose", "specs/rectangle_2d.toml", "--out", "docker-compose.yml", cwd=project)
    assert done.returncode == 0, done.stderr
    services = load_compose((project / "docker-compose.yml").read_text())
    run_id = services["coordinator"]["command"][services["coordinator"]["command"].index("--run-id") + 1]
    taken: set[int] = set()

    code = compose_up(services, project, containers, taken, timeout_s=150)
    assert_stack_ended_with_the_run(containers, code)

    out = project / "runs" / run_id
    stack = json.loads((out / "summary.json").read_text())
    assert stack["completed"] is True
    assert stack["status"] == "completed"
    assert stack["ticks"] == 200
    assert stack["mode"] == "lockstep"
    assert stack["backend"] == "zenoh"
    assert stack["run_id"] == run_id

    ref_out = tmp_path / "formation-run"
    ref = subprocess.run([str(FORMATION), "run", str(spec), "--out", str(ref_out), "--mode", "lockstep",
                          "--run-id", run_id, "--port", str(local_port(taken)), "--quiet"],
                         capture_output=True, text=True, timeout=150, stdin=subprocess.DEVNULL)
    assert ref.returncode == 0, ref.stderr
    reference = json.loads((ref_out / "summary.json").read_text())
    assert comparable(stack) == comparable(reference)
    assert set(stack) == set(reference)

    a = np.load(out / "trajectory.npz")
    b = np.load(ref_out / "trajectory.npz")
    assert np.array_equal(a["t"], b["t"])
    assert np.array_equal(a["p"], b["p"])  # bit for bit
    assert np.array_equal(a["ids"], b["ids"])

    sim_out = tmp_path / "simulate"
    sim = run_cli("simulate", str(spec), "--out", str(sim_out), "--no-record", "--quiet")
    assert sim.returncode == 0, sim.stderr
    c = np.load(sim_out / "trajectory.npz")
    assert a["p"].shape == c["p"].shape == (201, 4, 2)
    assert float(np.max(np.abs(a["p"] - c["p"]))) <= 1e-9

    # the recorder service wrote one complete recording with every agent's view; nothing to merge
    assert stack["recording"]["status"] == "complete"
    assert not (out / "parts").exists()
    rec = read_recording(out / "recording.rrd")
    assert len(rec.recording_ids) == 1
    assert rec.blueprints == 1
    for i in (1, 2, 3, 4):
        ticks, _ = rec.rows(f"/world/agents/{i}/view", "Points2D:positions")
        np.testing.assert_array_equal(ticks, np.arange(200))  # every tick the agent computed
    verify(out / "recording.rrd")
    shutil.rmtree(project / "runs")


# --------------------------------------------------------------------------- the secure profile

SECURE_FILE = ROOT / "docker-compose.secure.yml"
RUN_ID = "compose-rectangle-2d"
PROCESSES = ("router", "recorder", "coordinator", "agent-1", "agent-2", "agent-3", "agent-4")


def test_checked_in_secure_compose_file_is_what_formation_compose_secure_prints() -> None:
    done = run_cli("compose", "specs/rectangle_2d.toml", "--secure")
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    assert done.stdout == SECURE_FILE.read_text(), (
        "docker-compose.secure.yml is stale: regenerate with "
        "`formation compose specs/rectangle_2d.toml --secure > docker-compose.secure.yml`")
    assert done.stdout.startswith("# Generated by `formation compose specs/rectangle_2d.toml --secure`")
    assert ("#   docker compose -f docker-compose.secure.yml up --build --abort-on-container-exit "
            "--exit-code-from coordinator\n") in done.stdout


def secret_mounts(svc: dict[str, Any]) -> list[str]:
    return [v for v in svc.get("volumes", []) if v.startswith("./secrets")]


def test_secure_compose_file_mounts_only_each_services_own_secrets() -> None:
    services = load_compose(SECURE_FILE.read_text())
    assert set(services) == {"secrets", "viewer", *PROCESSES}
    keygen = services["secrets"]
    assert keygen["command"] == ["secrets", "/specs/rectangle_2d.toml", "--run-id", RUN_ID,
                                 "--out", f"/secrets/{RUN_ID}"]
    assert keygen["volumes"] == ["./specs/rectangle_2d.toml:/specs/rectangle_2d.toml:ro", "./secrets:/secrets"]
    assert keygen["attach"] is False  # its exit must not end `up --abort-on-container-exit`
    assert keygen["network_mode"] == "none"
    assert keygen["restart"] == "no"
    assert "depends_on" not in keygen
    assert start_order(services)[0] == "secrets"
    for name in PROCESSES:
        svc = services[name]
        own = f"/secrets/{RUN_ID}/{name}"
        assert secret_mounts(svc) == [f"./secrets/{RUN_ID}/{name}:{own}:ro"], name  # its own part, read-only
        assert depends_on(svc)["secrets"] == "service_completed_successfully"
        assert all(not v.startswith("./secrets") for v in svc["volumes"] if v not in secret_mounts(svc))
        cmd = svc["command"]
        if name == "router":
            assert depends_on(svc) == {"secrets": "service_completed_successfully"}
            assert cmd == ["router", "--listen", "tcp/0.0.0.0:7447", "--security-config", f"{own}/security.json"]
        else:
            after = {"secrets": "service_completed_successfully", "router": "service_started"}
            if name == "coordinator":
                after["recorder"] = "service_started"
            assert depends_on(svc) == after
            assert cmd[cmd.index("--credentials") + 1] == f"{own}/credentials.json"
            assert cmd[cmd.index("--connect") + 1] == "tcp/router:7447"
            assert "--tls-ca" not in cmd
            # the outputs: only their writers mount them, and no secret lives there
            assert ("./runs:/runs" in svc["volumes"]) == (name in ("coordinator", "recorder"))


def pem_dir(path: Path) -> Path:
    """A directory with the three file names ``--tls-dir`` expects (contents irrelevant here)."""
    path.mkdir(parents=True)
    for name in ("ca.pem", "router.pem", "router-key.pem"):
        (path / name).write_text("-----BEGIN CERTIFICATE-----\n")
    return path


def test_secure_compose_with_tls_dir_mounts_the_pem_files_into_the_secrets_service_only(tmp_path: Path) -> None:
    pem_dir(tmp_path / "certs")
    shutil.copytree(ROOT / "specs", tmp_path / "specs")
    done = run_cli("compose", "specs/rectangle_2d.toml", "--secure", "--tls-dir", "certs", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "TLS links (tls/)" in done.stdout
    services = load_compose(done.stdout)
    keygen = services["secrets"]
    assert keygen["volumes"][-1] == "./certs:/tls:ro"
    assert keygen["command"][-6:] == ["--tls-ca", "/tls/ca.pem", "--tls-certificate", "/tls/router.pem",
                                      "--tls-key", "/tls/router-key.pem"]
    for name in PROCESSES:
        svc = services[name]
        assert all(":/tls" not in v for v in svc.get("volumes", [])), name  # not even the router: it gets copies
        cmd = svc["command"]
        if name == "router":
            assert cmd[cmd.index("--listen") + 1] == "tls/0.0.0.0:7447"
        else:
            assert cmd[cmd.index("--connect") + 1] == "tls/router:7447"
            assert cmd[cmd.index("--tls-ca") + 1] == f"/secrets/{RUN_ID}/{name}/ca.pem"


def visible_secrets(svc: dict[str, Any], project: Path) -> set[Path]:
    """The files of ``project/secrets`` that a container of ``svc`` would see through its bind mounts."""
    root = (project / "secrets").resolve()
    seen: set[Path] = set()
    for _container, host in bind_mounts(svc, project):
        files = [host] if host.is_file() else [f for f in host.rglob("*") if f.is_file()]
        seen |= {f for f in files if f.is_relative_to(root)}
    return seen


def assert_private_tree(directory: Path) -> None:
    """Every directory of ``directory`` (itself included) is 0700, every file 0600."""
    for path in [directory, *directory.rglob("*")]:
        mode = stat.S_IMODE(path.lstat().st_mode)
        assert not path.is_symlink(), path
        assert mode == (0o700 if path.is_dir() else 0o600), (path, oct(mode))


def own_credentials(services: dict[str, Any], project: Path, name: str) -> dict[str, str]:
    """The credentials of service ``name``, read where its container would read them."""
    creds: dict[str, str] = json.loads((dict(bind_mounts(services[name], project))[f"/secrets/{RUN_ID}/{name}"]
                                        / "credentials.json").read_text())
    return creds


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_secure_stack_as_processes_completes_and_refuses_a_rogue(tmp_path: Path, containers: list[Container]) -> None:
    from tests.security_support import attack
    from transport.keys import KeySpace

    project = tmp_path / "project"
    spec = short_spec(project, 2.0)  # 200 ticks
    done = run_cli("compose", "specs/rectangle_2d.toml", "--secure", "--out", "docker-compose.secure.yml", cwd=project)
    assert done.returncode == 0, done.stderr
    services = load_compose((project / "docker-compose.secure.yml").read_text())
    secrets_dir = project / "secrets" / RUN_ID
    attacks = []

    def rogue(stack: Stack) -> None:
        """A stranger, and a thief with agent 2's credentials (from its mounted directory)."""
        endpoint = f"tcp/127.0.0.1:{stack.ports[('router', 7447)]}"
        coordinator = stack.container("coordinator")
        deadline = time.monotonic() + 120
        attacks.append(attack(endpoint, KeySpace(RUN_ID), own_credentials(services, project, "agent-2"),
                              lambda: coordinator.proc.poll() is None and time.monotonic() < deadline,
                              ids=(1, 2, 3, 4), ticks=200, command_for=3, forge=3))

    code = compose_up(services, project, containers, set(), timeout_s=150, ports=SECURE_PORTS, while_running=rogue)
    assert_stack_ended_with_the_run(containers, code)
    assert [c.proc.returncode for c in containers if c.name == "secrets"] == [0]

    # nothing the rogue tried got through, and the run is the undisturbed one
    [result] = attacks
    assert result.attempts > 2 * (2 * len(range(0, 200, 3)) + 1), result.attempts  # two rounds, at least
    assert result.received == []  # no truth, no command reached it
    assert result.asked == []  # nobody asked its forged position of agent 3
    out = project / "runs" / RUN_ID
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is True
    assert summary["rejected_messages"] == {"coordinator": 0, "agent-1": 0, "agent-2": 0, "agent-3": 0, "agent-4": 0}
    sim_out = tmp_path / "simulate"
    sim = run_cli("simulate", str(spec), "--out", str(sim_out), "--no-record", "--quiet")
    assert sim.returncode == 0, sim.stderr
    a, c = np.load(out / "trajectory.npz"), np.load(sim_out / "trajectory.npz")
    assert a["p"].shape == c["p"].shape == (201, 4, 2)
    assert float(np.max(np.abs(a["p"] - c["p"]))) <= 1e-9

    # every container sees only its own secrets; they are private files and never in the outputs
    assert_private_tree(secrets_dir)
    for name in PROCESSES:
        own = (secrets_dir / name).resolve()
        seen = visible_secrets(services[name], project)
        assert all(f.is_relative_to(own) for f in seen), (name, sorted(seen))
        expected = {"users.txt", "security.json"} if name == "router" else {"credentials.json"}
        assert {f.name for f in seen} == expected, name
    users = dict(line.split(":") for line in (secrets_dir / "router" / "users.txt").read_text().splitlines())
    assert users["agent-2"] == own_credentials(services, project, "agent-2")["password"]
    assert not [f for f in (project / "runs").rglob("*") if f.name in ("credentials.json", "users.txt")]
    shutil.rmtree(project / "runs")


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_regenerated_secrets_lock_out_the_previous_passwords(tmp_path: Path, containers: list[Container]) -> None:
    """The secrets service of the next `up` (here over TLS) makes every previous password useless."""
    from tests.security_support import assert_refused, login_when_up
    from tests.test_security_acl import make_certificates

    project = tmp_path / "project"
    short_spec(project, 1.0)
    tls = make_certificates(tmp_path)
    (project / "tls").mkdir()
    for source, name in ((tls.ca_certificate, "ca.pem"), (tls.router_certificate, "router.pem"),
                         (tls.router_private_key, "router-key.pem")):
        shutil.copy(str(source), project / "tls" / name)
    done = run_cli("compose", "specs/rectangle_2d.toml", "--secure", "--tls-dir", "tls", "--out", "stack.yml",
                   cwd=project)
    assert done.returncode == 0, done.stderr
    services = load_compose((project / "stack.yml").read_text())
    stack = Stack.plan(services, project, containers, set(), SECURE_PORTS)

    stack.run_to_completion("secrets")
    old = {name: own_credentials(services, project, name) for name in PROCESSES if name != "router"}
    stack.run_to_completion("secrets")  # the next `docker compose up`
    new = {name: own_credentials(services, project, name) for name in old}
    assert all(new[name]["user"] == old[name]["user"] == name for name in old)
    assert all(new[name]["password"] != old[name]["password"] for name in old)
    secrets_dir = project / "secrets" / RUN_ID
    assert_private_tree(secrets_dir)
    assert sorted(p.name for p in secrets_dir.parent.iterdir()) == [RUN_ID]  # nothing half-written left beside it
    assert sorted(p.name for p in (secrets_dir / "router").iterdir()) == [
        "ca.pem", "router-key.pem", "router.pem", "security.json", "users.txt"]
    assert sorted(p.name for p in (secrets_dir / "agent-2").iterdir()) == ["ca.pem", "credentials.json"]

    stack.start("router")
    endpoint = f"tls/localhost:{stack.ports[('router', 7447)]}"
    ca = secrets_dir / "agent-2" / "ca.pem"
    login_when_up(endpoint, new["agent-2"], tls_ca=ca).close()
    for name in old:
        assert_refused(endpoint, old[name], tls_ca=ca)
    assert_refused(endpoint, new["agent-2"])  # the right password, but the router's certificate is not trusted


@pytest.mark.parametrize(("args", "message"), [
    (["nope.toml", "--run-id", "r", "--out", "s/r"], r"^formation: error: nope\.toml: no such file$"),
    (["specs/rectangle_2d.toml", "--run-id", "a/b", "--out", "s/r"],
     r"^formation: error: --run-id: expected 1-64 characters from A-Z a-z 0-9 _ \. - starting with a letter or "
     r"digit, got 'a/b'$"),
    (["specs/rectangle_2d.toml", "--run-id", "r", "--out", "s/r", "--tls-ca", "no.pem", "--tls-certificate",
      "no.pem", "--tls-key", "no.pem"], r"^formation: error: --tls-ca: expected a PEM file, got /.*/no\.pem$"),
    (["specs/rectangle_2d.toml", "--run-id", "r", "--out", "s/r", "--tls-ca", "specs/rectangle_2d.toml"],
     r"^formation: error: --tls-certificate: expected a PEM file, got nothing \(TLS needs all three files\)$"),
    (["specs/rectangle_2d.toml", "--run-id", "r", "--out", "no/such/r"],
     r"^formation: error: --out: directory no/such does not exist$"),
    (["specs/rectangle_2d.toml", "--run-id", "r", "--out", "specs"],
     r"^formation: error: --out: specs holds files that formation secrets did not write; refusing to replace it$"),
    (["specs/rectangle_2d.toml", "--run-id", "r", "--out", "specs/rectangle_2d.toml"],
     r"^formation: error: --out: specs/rectangle_2d\.toml exists and is not a directory$"),
    (["specs/rectangle_2d.toml", "--out", "s/r"],
     r"^formation secrets: error: the following arguments are required: --run-id$"),
])
def test_secrets_usage_errors_are_one_line_and_write_nothing(tmp_path: Path, args: list[str], message: str) -> None:
    short_spec(tmp_path, 1.0)
    (tmp_path / "s").mkdir()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    done = run_cli("secrets", *args, cwd=tmp_path)
    assert done.returncode == 2
    assert done.stdout == ""
    assert len(done.stderr.splitlines()) == 1, done.stderr
    assert re.match(message, done.stderr.strip()), done.stderr
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
