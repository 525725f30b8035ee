"""The per-run access-control policy and authentication, checked on real Zenoh sessions.

A router opened with :func:`transport.security.router_entries` and clients logging in with the
run's credentials, all on loopback in this process. Expected behaviour comes from the issue's
rules (each agent publishes only on its own keys and queries only its neighbours; only the
coordinator publishes the truth feed and receives commands), not from the policy's code.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import random
import re
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from formation.errors import UsageError
from tests.worker_ports import worker_ports
from transport import security
from transport.keys import KeySpace
from transport.processes import free_port

PORTS = worker_ports(22400, 22999)
#: The rectangle's neighbour sets (edges 1-2, 1-3, 1-4, 2-3, 3-4).
NEIGHBOURS = {1: (2, 3, 4), 2: (1, 3), 3: (1, 2, 4), 4: (1, 3)}
#: How long to wait for a declaration or a message that must arrive. It takes milliseconds through
#: a router in this process; the bound only ends a test whose event never comes, and is generous
#: for a loaded machine. No test waits for something *not* to arrive: a later message on the same
#: path (a sentinel, see :func:`barrier`) is the proof that an earlier one was dropped.
WAIT_S = 20.0


def config(mode: str, entries: dict[str, Any]) -> Any:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    for key, value in entries.items():
        c.insert_json5(key, json.dumps(value))
    return c


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[tuple[KeySpace, str, security.RunSecurity]]:
    """A router enforcing the run's policy; yields (keys, endpoint, the run's secret files)."""
    keys = KeySpace(f"acl-{os.getpid()}-{random.randint(0, 10**6)}")
    files = security.write_run_security(tmp_path / "secrets", keys, NEIGHBOURS)
    endpoint = f"tcp/127.0.0.1:{free_port(within=PORTS)}"
    entries = security.load_entries(files.router_config)
    with zenoh.open(config("router", {"listen/endpoints": [endpoint], **entries})):
        yield keys, endpoint, files


def login(endpoint: str, files: security.RunSecurity, user: str) -> Any:
    name, password = security.load_credentials(files.credentials_of(user))
    assert name == user
    return zenoh.open(config("client", {"connect/endpoints": [endpoint], **security.client_entries(name, password)}))


class Inbox:
    """Collects the payloads of a callback subscriber (thread-safe)."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self.lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        with self.lock:
            self.items.append(sample.payload.to_bytes())


def wait_for(condition: Any, what: str) -> None:
    """Until ``condition()`` is true (an event: a declaration matched, a message arrived)."""
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, f"no {what} within {WAIT_S:g} s"
        time.sleep(0.002)


def matched(publisher: Any) -> bool:
    """Whether a subscriber matching ``publisher`` is known to its session (declarations arrived)."""
    return bool(publisher.matching_status.matching)


#: How long a test query may take (s). A query ends as soon as the router has every answer, so this
#: bound only matters on a loaded machine, where 1 s was once too short (a liveliness query, under
#: two CPU hogs and the rest of the suite). A query the policy drops waits for it in full: the tests
#: that expect nothing ask with :data:`REFUSED_S`.
QUERY_S = 10.0
#: How long a query that must get no answer waits (s): what arrives later is not seen.
REFUSED_S = 1.0


def replies(session: Any, selector: str, timeout: float = QUERY_S) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(selector, timeout=timeout) if r.ok is not None]


def test_files_are_private_and_credentials_distinct(tmp_path: Path) -> None:
    files = security.write_run_security(tmp_path / "s", KeySpace("run1"), NEIGHBOURS)
    assert stat.S_IMODE(files.directory.stat().st_mode) == 0o700
    written = [files.dictionary, files.router_config, *files.credentials.values()]
    assert sorted(files.credentials) == ["agent-1", "agent-2", "agent-3", "agent-4", "coordinator", "recorder"]
    for path in written:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700, path
    # one directory per process, so that each container can mount only its own
    assert sorted(p.name for p in files.directory.iterdir()) == [
        ".formation-secrets", "agent-1", "agent-2", "agent-3", "agent-4", "coordinator", "recorder", "router"]
    assert {path.parent.name for path in files.credentials.values()} == set(files.credentials)
    assert sorted(p.name for p in (files.directory / "router").iterdir()) == ["security.json", "users.txt"]
    lines = files.dictionary.read_text().splitlines()
    users = dict(line.split(":") for line in lines)
    assert len(set(users.values())) == 6
    assert all(len(p) == 32 for p in users.values())
    for user, path in files.credentials.items():
        assert security.load_credentials(path) == (user, users[user])
    with pytest.raises(FileExistsError):  # never overwrite (or follow a planted file)
        security.write_private(files.dictionary, "x")
    again = security.write_run_security(tmp_path / "t", KeySpace("run1"), NEIGHBOURS)
    assert again.dictionary.read_text() != files.dictionary.read_text()  # fresh per run


def test_router_config_paths_are_relative_to_it_wherever_it_is_mounted(tmp_path: Path) -> None:
    files = security.write_run_security(tmp_path / "s", KeySpace("run1"), NEIGHBOURS)
    doc = json.loads(files.router_config.read_text())
    assert doc["transport/auth/usrpwd"] == {"dictionary_file": "users.txt"}
    moved = tmp_path / "elsewhere"
    files.router_config.parent.rename(moved)  # e.g. mounted at another path in a container
    entries = security.load_entries(moved / "security.json")
    assert entries["transport/auth/usrpwd"] == {"dictionary_file": str((moved / "users.txt").resolve())}
    assert entries["access_control"] == doc["access_control"]
    (moved / "users.txt").unlink()
    with pytest.raises(UsageError, match=r"^--security-config: .*security\.json: transport/auth/usrpwd/"
                                         r"dictionary_file: no such file .*/elsewhere/users\.txt$"):
        security.load_entries(moved / "security.json")


def test_replacing_secrets_is_all_or_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    keys = KeySpace("run1")
    target = tmp_path / "s"

    def contents() -> dict[str, bytes]:
        return {str(p.relative_to(tmp_path)): p.read_bytes() for p in sorted(tmp_path.rglob("*")) if p.is_file()}

    first = security.replace_run_security(target, keys, NEIGHBOURS)
    before = contents()
    real_write, calls = security.write_private, []

    def disk_full_on_the_fourth_file(path: Path, text: str) -> Path:  # a failure halfway through a new set
        calls.append(path)
        if len(calls) == 4:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(path, text)

    monkeypatch.setattr(security, "write_private", disk_full_on_the_fourth_file)
    with pytest.raises(UsageError, match=rf"^--out: cannot write {re.escape(str(target))}: No space left on device$"):
        security.replace_run_security(target, keys, NEIGHBOURS)
    assert len(calls) == 4
    assert contents() == before  # the previous set, untouched, and nothing half-written beside it
    monkeypatch.undo()
    second = security.replace_run_security(target, keys, NEIGHBOURS)
    assert second.directory == first.directory == target
    assert [p.name for p in tmp_path.iterdir()] == ["s"]
    assert second.dictionary.read_text() != before["s/router/users.txt"].decode()


def test_replacing_secrets_removes_what_a_killed_replacement_left(tmp_path: Path) -> None:
    keys = KeySpace("run1")
    target = tmp_path / "s"
    security.replace_run_security(target, keys, NEIGHBOURS)
    # SIGKILL between the two renames: the previous set retired, the new one still staged
    target.rename(tmp_path / ".s.old-0123abcd")
    staged = security.write_run_security(tmp_path / ".s.new-0123abcd", keys, NEIGHBOURS).dictionary.read_text()
    (tmp_path / "keep").mkdir()
    lookalikes = [tmp_path / ".s.new-notours", tmp_path / ".t.old-0123abcd", tmp_path / "keep" / ".s.old-89abcdef"]
    for path in lookalikes:
        path.mkdir()
        (path / "notes.txt").write_text("keep me")
    written = security.replace_run_security(target, keys, NEIGHBOURS)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".s.new-notours", ".t.old-0123abcd", "keep", "s"]
    assert all((path / "notes.txt").read_text() == "keep me" for path in lookalikes)
    assert written.dictionary.read_text() != staged


def test_replacing_secrets_refuses_a_directory_it_did_not_write(tmp_path: Path) -> None:
    keys = KeySpace("run1")
    (tmp_path / "docker-made" / "router").mkdir(parents=True)  # empty bind-mount sources: replaced
    written = security.replace_run_security(tmp_path / "docker-made", keys, NEIGHBOURS)
    assert written.dictionary.is_file()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(UsageError, match=r"^--out: .*mine holds files that formation secrets did not write; "
                                         r"refusing to replace it$"):
        security.replace_run_security(tmp_path / "mine", keys, NEIGHBOURS)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize(("text", "match"), [
    ("nope", r"^--credentials: .*x\.json is not JSON"),
    ('["a"]', r"^--credentials: .*: expected a JSON object"),
    ('{"user": "a"}', r"^--credentials: .*: field 'password' must be a non-empty string"),
    ('{"user": "a:b", "password": "p"}', r"^--credentials: .*: field 'user' must be"),
])
def test_bad_credentials_file_is_a_one_line_usage_error(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "x.json"
    path.write_text(text)
    with pytest.raises(UsageError, match=match):
        security.load_credentials(path)


def test_missing_credentials_file(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=r"^--credentials: cannot read .*missing\.json: No such file"):
        security.load_credentials(tmp_path / "missing.json")


def test_no_or_wrong_credentials_cannot_connect(secured: tuple[KeySpace, str, security.RunSecurity]) -> None:
    _keys, endpoint, files = secured
    with pytest.raises(zenoh.ZError, match=r"^Unable to connect"):
        zenoh.open(config("client", {"connect/endpoints": [endpoint]}))
    with pytest.raises(zenoh.ZError, match=r"^Unable to connect"):
        zenoh.open(config("client", {"connect/endpoints": [endpoint],
                                     **security.client_entries("agent-3", "0" * 32)}))
    with login(endpoint, files, "agent-3") as s:  # the genuine password does connect
        assert len(s.info.routers_zid()) == 1


def test_policy_allows_the_protocol_and_refuses_everything_else(
        secured: tuple[KeySpace, str, security.RunSecurity]) -> None:
    keys, endpoint, files = secured
    with contextlib.ExitStack() as stack:
        coord = stack.enter_context(login(endpoint, files, "coordinator"))
        agents = {i: stack.enter_context(login(endpoint, files, f"agent-{i}")) for i in NEIGHBOURS}
        commands, truth1, truth3, truth3_by_1, all_truths_by_2, control_by_2 = (Inbox() for _ in range(6))
        coord.declare_subscriber(keys.all_commands, commands)
        agents[3].declare_subscriber(keys.truth(3), truth3)
        agents[1].declare_subscriber(keys.truth(3), truth3_by_1)  # not agent 1's feed
        agents[1].declare_subscriber(keys.truth(1), truth1)  # its own: declared after, so matched after
        agents[2].declare_subscriber(f"{keys.prefix}/truth/**", all_truths_by_2)  # a superset of its feed
        agents[2].declare_subscriber(keys.control, control_by_2)
        # positions: each agent subscribes to its neighbours' keys, as the processes do ...
        positions = {(i, j): Inbox() for i in NEIGHBOURS for j in NEIGHBOURS[i]}
        for (i, j), inbox in positions.items():
            agents[i].declare_subscriber(keys.position(j), inbox)
        position4_by_2, all_positions_by_coord = Inbox(), Inbox()
        agents[2].declare_subscriber(keys.position(4), position4_by_2)  # ... and 4 is not a neighbour of 2
        coord.declare_subscriber(f"{keys.prefix}/agent/*/position", all_positions_by_coord)  # nor of anyone
        for i, s in agents.items():  # every agent serves its own position
            s.declare_queryable(keys.position(i), lambda q, i=i: (q.reply(q.key_expr, f"real-{i}".encode()), q.drop()))
        # agent 4 tries to impersonate agent 2's queryable
        agents[4].declare_queryable(keys.position(2), lambda q: (q.reply(q.key_expr, b"forged-2"), q.drop()))

        # declared publishers, as the processes use (they send only to subscribers they know of):
        # wait until each allowed one knows its subscriber; the router handled every declaration
        # a session made before the one that matched (in order), the refused ones included
        pubs = {"truth-3": coord.declare_publisher(keys.truth(3)), "truth-1": coord.declare_publisher(keys.truth(1)),
                "control": coord.declare_publisher(keys.control),
                **{f"cmd-{i}": agents[i].declare_publisher(keys.command(i)) for i in NEIGHBOURS},
                **{f"pos-{i}": agents[i].declare_publisher(keys.position(i)) for i in NEIGHBOURS}}
        for name, pub in pubs.items():
            wait_for(lambda pub=pub: matched(pub), f"subscriber for {name}")
        for i in NEIGHBOURS:
            pubs[f"pos-{i}"].put(f"pos-{i}".encode())
        agents[4].declare_publisher(keys.position(3)).put(b"pos-3-by-4")  # a forged position of 3
        pubs["truth-3"].put(b"truth-3")
        pubs["control"].put(b"control")
        pubs["cmd-3"].put(b"cmd-3-by-3")
        agents[4].declare_publisher(keys.command(3)).put(b"cmd-3-by-4")  # forged command for agent 3
        agents[4].put(keys.truth(3), b"truth-3-by-4")  # forged truth
        agents[4].declare_publisher(keys.control).put(b"control-by-4")  # forged end of run
        # the barrier: agent 4's own command, after its forgeries, reaches the coordinator ...
        pubs["cmd-4"].put(b"end-4")
        wait_for(lambda: b"end-4" in commands.items, "agent 4's own command")
        # ... and then one message from the coordinator to each inbox, after everything above
        pubs["truth-3"].put(b"end")
        pubs["truth-1"].put(b"end")
        pubs["control"].put(b"end")
        for name, inbox in (("agent 3's truth", truth3), ("agent 1's truth", truth1),
                            ("agent 2's control", control_by_2)):
            wait_for(lambda inbox=inbox: b"end" in inbox.items, name)
        # positions: each agent's last one, after the forgery, reaches every neighbour; then every
        # agent's command, after its positions, reaches the coordinator
        for i in NEIGHBOURS:
            pubs[f"pos-{i}"].put(b"end")
        for (i, j), inbox in positions.items():
            wait_for(lambda inbox=inbox: b"end" in inbox.items, f"agent {j}'s last position at agent {i}")
        for i in (1, 2, 3):
            pubs[f"cmd-{i}"].put(f"end-{i}".encode())
        wait_for(lambda: len(commands.items) == 5, "every agent's last command")
        for (i, j), inbox in positions.items():  # only the owner's positions, only to its neighbours
            # (agent 4's own subscription to 3 sees its forgery: session-local, it never passes the router)
            forged = [b"pos-3-by-4"] if (i, j) == (4, 3) else []
            assert sorted(inbox.items) == sorted([f"pos-{j}".encode(), b"end", *forged]), (i, j)
        assert position4_by_2.items == []
        assert all_positions_by_coord.items == []
        assert sorted(commands.items) == [b"cmd-3-by-3", b"end-1", b"end-2", b"end-3", b"end-4"]
        assert truth3.items == [b"truth-3", b"end"]
        assert truth1.items == [b"end"]
        assert truth3_by_1.items == []
        assert all_truths_by_2.items == []
        assert control_by_2.items == [b"control", b"end"]

        assert replies(agents[1], keys.position(2)) == [b"real-2"]  # the forger's reply is dropped
        querier = agents[1].declare_querier(keys.position(3), timeout=QUERY_S)  # as the agents ask
        assert [r.ok.payload.to_bytes() for r in querier.get(parameters="tick=1") if r.ok] == [b"real-3"]
        assert replies(agents[3], keys.position(2)) == [b"real-2"]
        assert replies(agents[4], keys.position(1)) == [b"real-1"]
        # 2 is not a neighbour of 4: the query never leaves (only its own forged queryable, in the
        # same session, answers: session-local traffic does not pass the router)
        assert replies(agents[4], keys.position(2)) == [b"forged-2"]
        assert replies(agents[2], keys.position(4), REFUSED_S) == []  # 4 is not a neighbour of 2
        assert replies(coord, keys.position(1), REFUSED_S) == []


def test_only_the_recorder_reads_the_telemetry(secured: tuple[KeySpace, str, security.RunSecurity]) -> None:
    """Each agent publishes telemetry on its own key only; only the recorder receives it; the world
    batches and the events only come from the coordinator."""
    keys, endpoint, files = secured
    with contextlib.ExitStack() as stack:
        coord = stack.enter_context(login(endpoint, files, "coordinator"))
        rec = stack.enter_context(login(endpoint, files, "recorder"))
        agents = {i: stack.enter_context(login(endpoint, files, f"agent-{i}")) for i in NEIGHBOURS}
        telemetry, world, events, by_coord, by_agent = (Inbox() for _ in range(5))
        rec.declare_subscriber(keys.all_telemetry, telemetry)
        rec.declare_subscriber(keys.world, world)
        rec.declare_subscriber(keys.events, events)
        coord.declare_subscriber(keys.all_telemetry, by_coord)  # not the recorder: nothing
        agents[1].declare_subscriber(keys.all_telemetry, by_agent)
        pubs = {**{f"tel-{i}": s.declare_publisher(keys.telemetry(i)) for i, s in agents.items()},
                "world": coord.declare_publisher(keys.world), "events": coord.declare_publisher(keys.events)}
        for name, pub in pubs.items():
            wait_for(lambda pub=pub: matched(pub), f"the recorder's subscription for {name}")
        for i in agents:
            pubs[f"tel-{i}"].put(f"tel-{i}".encode())
        agents[4].declare_publisher(keys.telemetry(3)).put(b"tel-3-by-4")  # forged
        agents[2].declare_publisher(keys.world).put(b"world-by-2")  # forged world truth
        pubs["world"].put(b"world")
        pubs["events"].put(b"event")
        for i in agents:  # the barriers: each sender's last message after its forgeries
            pubs[f"tel-{i}"].put(b"end")
        wait_for(lambda: telemetry.items.count(b"end") == 4, "every agent's last telemetry")
        pubs["events"].put(b"end")
        wait_for(lambda: b"end" in events.items, "the coordinator's last event")
        assert sorted(telemetry.items) == [b"end"] * 4 + [b"tel-1", b"tel-2", b"tel-3", b"tel-4"]
        assert world.items == [b"world"]
        assert events.items == [b"event", b"end"]
        assert by_coord.items == []
        assert by_agent.items == [b"tel-1", b"end"]  # (its own, session-local: it never passes the router)


def test_liveliness_only_of_the_right_processes(secured: tuple[KeySpace, str, security.RunSecurity]) -> None:
    keys, endpoint, files = secured
    with contextlib.ExitStack() as stack:
        coord = stack.enter_context(login(endpoint, files, "coordinator"))
        a1 = stack.enter_context(login(endpoint, files, "agent-1"))
        a4 = stack.enter_context(login(endpoint, files, "agent-4"))
        seen: list[tuple[str, bool]] = []
        seen_by_1: list[tuple[str, bool]] = []
        coord.liveliness().declare_subscriber(
            keys.alive_agents, lambda s: seen.append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)), history=True)
        a1.liveliness().declare_subscriber(
            keys.alive_coordinator, lambda s: seen_by_1.append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
            history=True)
        tokens = [a1.liveliness().declare_token(keys.alive_agent(1)),
                  a4.liveliness().declare_token(keys.alive_agent(3)),  # agent 4 pretends agent 3 is up
                  a4.liveliness().declare_token(keys.alive_coordinator),  # ... and to be the coordinator
                  a4.liveliness().declare_token(keys.alive_agent(4))]  # its own, after the forgeries
        # the barrier: agent 4's own token reached the coordinator, so the router had handled its
        # forged ones before; the real coordinator token, declared after that, reaches agent 1
        # after anything the router forwarded to it before
        wait_for(lambda: (keys.alive_agent(1), True) in seen and (keys.alive_agent(4), True) in seen, "agent tokens")
        token = coord.liveliness().declare_token(keys.alive_coordinator)
        wait_for(lambda: bool(seen_by_1), "the coordinator's token")
        assert seen_by_1 == [(keys.alive_coordinator, True)]  # the forged coordinator token never arrived
        assert sorted(seen) == [(keys.alive_agent(1), True), (keys.alive_agent(4), True)]  # nor the forged 3
        # A liveliness query right after the declarations has come back empty (2 in 6 runs of this
        # file, in well under its timeout): ask again until the real tokens are in. A forged token
        # that got through would be in that answer too, and fail the equality below.
        answers: list[set[str]] = []

        def real_tokens_answered() -> bool:
            answers.append({str(r.ok.key_expr) for r in coord.liveliness().get(keys.alive_agents, timeout=QUERY_S)
                            if r.ok})
            return {keys.alive_agent(1), keys.alive_agent(4)} <= answers[-1]

        wait_for(real_tokens_answered, "liveliness answer with the real tokens")
        assert answers[-1] == {keys.alive_agent(1), keys.alive_agent(4)}, answers
        del tokens, token


def make_certificates(d: Path) -> security.TlsFiles:
    """A throw-away CA and a router certificate for localhost / 127.0.0.1 (openssl CLI)."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("no openssl CLI to make test certificates")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=formation-test-ca")
    run("req", *ec, "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "router.pem", "-days", "2", "-extfile", "ext.cnf")
    return security.TlsFiles(d / "ca.pem", d / "router.pem", d / "router.key")


def test_tls_with_credentials_and_policy(tmp_path: Path) -> None:
    tls = make_certificates(tmp_path)
    tls.check(for_router=True)
    keys = KeySpace("tls-run")
    files = security.write_run_security(tmp_path / "secrets", keys, NEIGHBOURS, tls)
    endpoint = f"tls/localhost:{free_port(within=PORTS)}"
    with zenoh.open(config("router", {"listen/endpoints": [endpoint], **security.load_entries(files.router_config)})):
        user, password = security.load_credentials(files.credentials_of("agent-2"))
        no_ca = security.client_entries(user, password)
        with pytest.raises(zenoh.ZError, match=r"^Unable to connect"):  # the router's certificate is not trusted
            zenoh.open(config("client", {"connect/endpoints": [endpoint], **no_ca}))
        entries = {"connect/endpoints": [endpoint], **security.client_entries(user, password, tls)}
        c_user, c_password = security.load_credentials(files.credentials_of("coordinator"))
        coord_entries = {"connect/endpoints": [endpoint], **security.client_entries(c_user, c_password, tls)}
        with zenoh.open(config("client", entries)) as agent, zenoh.open(config("client", coord_entries)) as coord:
            inbox = Inbox()
            agent.declare_subscriber(keys.truth(2), inbox)
            truth2 = coord.declare_publisher(keys.truth(2))
            wait_for(lambda: matched(truth2), "agent 2's subscription over TLS")
            truth2.put(b"over tls")
            coord.put(keys.truth(3), b"not for agent 2")
            truth2.put(b"end")  # after the one for agent 3: the proof that it was not delivered
            wait_for(lambda: b"end" in inbox.items, "the last message over TLS")
            assert inbox.items == [b"over tls", b"end"]


def test_tls_files_must_exist(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=r"^--tls-certificate: expected a PEM file, got nothing$"):
        security.TlsFiles(_touch(tmp_path / "ca.pem")).check(for_router=True)
    with pytest.raises(UsageError, match=r"^--tls-ca: expected a PEM file, got .*nope\.pem$"):
        security.TlsFiles(tmp_path / "nope.pem").check(for_router=False)


def _touch(path: Path) -> Path:
    path.write_text("")
    return path
