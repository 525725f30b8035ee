"""Per-run security of a distributed run: user/password authentication and access control.

``formation run --secure`` makes, for every run, a fresh password for each process (user
``coordinator`` and ``agent-<i>``), a Zenoh user/password dictionary for the router, and an
access-control policy for the router that denies everything except the message flows of the
protocol (``docs/protocol.md``), per process:

* agent ``i`` may put only on ``agent/<i>/command`` and ``agent/<i>/report``, declare only the
  queryable ``agent/<i>/position`` and the token ``alive/agent/<i>``, query only its neighbours'
  ``agent/<j>/position``, and subscribe only to its own truth feed ``truth/<i>/**``, to
  ``control`` and to the coordinator's token;
* only the coordinator may put the truth feed (``truth/*``) and ``control``, and only it may
  subscribe to (i.e. receive) the commands and reports.

A put, query or declaration that is not allowed is silently dropped by the router; a client
without valid credentials cannot connect at all. TLS is optional: with certificate paths the
router listens on ``tls/`` endpoints and the clients verify it against a CA certificate.

Everything here is a pure function returning Zenoh configuration values (``key -> JSON value``,
as taken by ``zenoh.Config.insert_json5`` after ``json.dumps``), plus :func:`write_private` and
:func:`write_run_security`, which write the secrets with mode 0600 in a 0700 directory. The
verified Zenoh 1.10 configuration keys are ``access_control`` (``enabled``,
``default_permission``, ``rules`` with ``messages``/``flows``/``key_exprs``/``permission``,
``subjects`` with ``usernames``, ``policies``) and ``transport/auth/usrpwd``
(``user``/``password`` on a client, ``dictionary_file`` on the router: lines ``user:password``).
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.errors import UsageError
from transport.keys import KeySpace

#: User name of the coordinator process.
COORDINATOR_USER = "coordinator"
#: Fields of a credentials file (JSON).
CREDENTIAL_FIELDS = ("user", "password")


def agent_user(agent_id: int) -> str:
    """User name of agent ``agent_id`` (``"agent-3"``)."""
    return f"agent-{agent_id}"


# --------------------------------------------------------------------------- credentials


def new_password() -> str:
    """A fresh random password (32 hex digits: no ``:`` or newline, safe in the dictionary)."""
    return secrets.token_hex(16)


def make_credentials(agent_ids: Sequence[int]) -> dict[str, str]:
    """``{user: password}`` for the coordinator and every agent of the run (fresh each call)."""
    users = [COORDINATOR_USER, *(agent_user(i) for i in agent_ids)]
    return {user: new_password() for user in users}


def dictionary_text(credentials: Mapping[str, str]) -> str:
    """The router's user/password dictionary: one ``user:password`` line per user."""
    for user, password in credentials.items():
        for text in (user, password):
            if not text or any(c in text for c in ":\n\r") or text != text.strip():
                raise UsageError(f"credentials: user names and passwords must be non-empty without ':' or "
                                 f"line breaks, got user {user!r}")
    return "".join(f"{user}:{password}\n" for user, password in credentials.items())


# --------------------------------------------------------------------------- access control


def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": sorted(set(key_exprs))}


def acl_config(keys: KeySpace, neighbours: Mapping[int, Sequence[int]]) -> dict[str, Any]:
    """The router's ``access_control`` section for run ``keys`` (default: deny).

    ``neighbours[i]`` lists the agents whose positions agent ``i`` may query. Flows are seen
    from the router: ``ingress`` is what a process sends to the router, ``egress`` what the
    router forwards to it. A rule's key expressions must *include* the message's key (a
    subscription to ``truth/**`` is not covered by a rule on ``truth/1``, so it is denied).

    Besides the data, a process must learn of the *declarations* it sends to (egress
    ``declare_subscriber`` / ``declare_queryable``): Zenoh's declared publishers and queriers
    send nothing when they know of no matching subscriber or queryable. Knowing that someone
    subscribes reveals no data.
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def grant(user: str, *user_rules: dict[str, Any]) -> None:
        rules.extend(user_rules)
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": f"policy-{user}", "rules": [r["id"] for r in user_rules], "subjects": [user]})

    c = COORDINATOR_USER
    truth_all = f"{keys.prefix}/truth/*"
    grant(
        c,
        _rule(f"{c}-send", "ingress", ["put"], [truth_all, keys.control]),
        _rule(f"{c}-subscribe", "ingress", ["declare_subscriber"], [keys.all_commands, keys.all_reports]),
        _rule(f"{c}-receive", "egress", ["put"], [keys.all_commands, keys.all_reports]),
        # declared publishers send only when they know of a matching subscriber: let the
        # coordinator learn of the agents' subscriptions (not their data)
        _rule(f"{c}-readers", "egress", ["declare_subscriber"], [f"{keys.prefix}/truth/**", keys.control]),
        _rule(f"{c}-announce", "ingress", ["liveliness_token"], [keys.alive_coordinator]),
        _rule(f"{c}-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [keys.alive_agents]),
        _rule(f"{c}-see", "egress", ["liveliness_token", "reply"], [keys.alive_agents]),
    )
    for i, nbrs in sorted(neighbours.items()):
        u = agent_user(i)
        own_truth = keys.truth(i)
        nbr_positions = [keys.position(j) for j in nbrs]
        grant(
            u,
            _rule(f"{u}-send", "ingress", ["put"], [keys.command(i), keys.report(i)]),
            _rule(f"{u}-subscribe", "ingress", ["declare_subscriber"], [f"{own_truth}/**", keys.control]),
            _rule(f"{u}-receive", "egress", ["put"], [own_truth, keys.control]),
            _rule(f"{u}-readers", "egress", ["declare_subscriber"], [keys.all_commands, keys.all_reports]),
            _rule(f"{u}-serve", "ingress", ["declare_queryable", "reply"], [keys.position(i)]),
            _rule(f"{u}-asked", "egress", ["query"], [keys.position(i)]),
            *([_rule(f"{u}-ask", "ingress", ["query"], nbr_positions),
               _rule(f"{u}-answers", "egress", ["reply", "declare_queryable"], nbr_positions)] if nbrs else []),
            _rule(f"{u}-announce", "ingress", ["liveliness_token"], [keys.alive_agent(i)]),
            _rule(f"{u}-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [keys.alive_coordinator]),
            _rule(f"{u}-see", "egress", ["liveliness_token", "reply"], [keys.alive_coordinator]),
        )
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------- TLS


@dataclass(frozen=True)
class TlsFiles:
    """PEM files for TLS links: the router's key and certificate, the CA that signed it."""

    ca_certificate: Path
    router_certificate: Path | None = None
    router_private_key: Path | None = None

    def check(self, for_router: bool) -> None:
        """Raise :class:`UsageError` naming the first missing file."""
        paths: dict[str, Path | None] = {"--tls-ca": self.ca_certificate}
        if for_router:
            paths.update({"--tls-certificate": self.router_certificate, "--tls-key": self.router_private_key})
        for flag, path in paths.items():
            if path is None or not Path(path).is_file():
                raise UsageError(f"{flag}: expected a PEM file, got {str(path) if path else 'nothing'}")


def tls_entries(tls: TlsFiles, for_router: bool) -> dict[str, Any]:
    """``transport/link/tls`` entries: the router presents its certificate, clients verify it."""
    entries: dict[str, Any] = {"transport/link/tls/root_ca_certificate": str(tls.ca_certificate)}
    if for_router:
        entries["transport/link/tls/listen_certificate"] = str(tls.router_certificate)
        entries["transport/link/tls/listen_private_key"] = str(tls.router_private_key)
    return entries


# --------------------------------------------------------------------------- session entries


def router_entries(dictionary_file: Path, acl: Mapping[str, Any], tls: TlsFiles | None = None) -> dict[str, Any]:
    """Configuration entries of a secured router (on top of :mod:`transport.session`'s)."""
    entries: dict[str, Any] = {"transport/auth/usrpwd": {"dictionary_file": str(dictionary_file)},
                               "access_control": dict(acl)}
    if tls is not None:
        entries.update(tls_entries(tls, for_router=True))
    return entries


def client_entries(user: str, password: str, tls: TlsFiles | None = None) -> dict[str, Any]:
    """Configuration entries of a coordinator or agent logging in as ``user``."""
    entries: dict[str, Any] = {"transport/auth/usrpwd": {"user": user, "password": password}}
    if tls is not None:
        entries.update(tls_entries(tls, for_router=False))
    return entries


# --------------------------------------------------------------------------- files


def write_private(path: Path, text: str) -> Path:
    """Write ``text`` to a new file ``path`` readable by its owner only (mode 0600).

    The file is created with that mode (never world-readable, not even briefly); an existing
    file is an error, so a secret is never written through a planted symlink.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    return path


def credentials_text(user: str, password: str) -> str:
    """Contents of one process's credentials file (JSON ``{"user": ..., "password": ...}``)."""
    return json.dumps({"user": user, "password": password}) + "\n"


def load_credentials(path: str | Path, flag: str = "--credentials") -> tuple[str, str]:
    """``(user, password)`` from a credentials file; a one-line :class:`UsageError` otherwise."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise UsageError(f"{flag}: cannot read {path}: {err.strerror}") from None
    try:
        doc = json.loads(text)
    except ValueError:
        raise UsageError(f"{flag}: {path} is not JSON (expected {{\"user\": ..., \"password\": ...}})") from None
    if not isinstance(doc, dict):
        raise UsageError(f"{flag}: {path}: expected a JSON object with \"user\" and \"password\"")
    values = []
    for name in CREDENTIAL_FIELDS:
        value = doc.get(name)
        if not isinstance(value, str) or not value or any(c in value for c in ":\n\r"):
            raise UsageError(f"{flag}: {path}: field {name!r} must be a non-empty string without ':' or line breaks")
        values.append(value)
    return values[0], values[1]


@dataclass(frozen=True)
class RunSecurity:
    """The secret files of one run (all mode 0600 in a 0700 directory)."""

    directory: Path
    dictionary: Path
    router_config: Path
    credentials: dict[str, Path]

    def credentials_of(self, user: str) -> Path:
        return self.credentials[user]


def write_run_security(directory: Path, keys: KeySpace, neighbours: Mapping[int, Sequence[int]],
                       tls: TlsFiles | None = None) -> RunSecurity:
    """Create ``directory`` (0700, must not exist) with fresh credentials for every process,
    the router's dictionary and its security configuration (JSON: ``key -> value`` entries).
    """
    directory.mkdir(mode=0o700)
    os.chmod(directory, 0o700)  # whatever the umask
    creds = make_credentials(sorted(neighbours))
    dictionary = write_private(directory / "users.txt", dictionary_text(creds))
    entries = router_entries(dictionary, acl_config(keys, neighbours), tls)
    router_config = write_private(directory / "router-security.json", json.dumps(entries, indent=1) + "\n")
    paths = {user: write_private(directory / f"{user}.json", credentials_text(user, password))
             for user, password in creds.items()}
    return RunSecurity(directory, dictionary, router_config, paths)


def load_entries(path: str | Path, flag: str = "--security-config") -> dict[str, Any]:
    """Configuration entries (``key -> JSON value``) from a file written by :func:`write_run_security`."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise UsageError(f"{flag}: cannot read {path}: {err.strerror}") from None
    except ValueError:
        raise UsageError(f"{flag}: {path} is not JSON") from None
    if not isinstance(doc, dict) or not all(isinstance(k, str) for k in doc):
        raise UsageError(f"{flag}: {path}: expected a JSON object of configuration entries")
    return doc
