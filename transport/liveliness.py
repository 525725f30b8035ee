"""Liveliness helpers: announce a process with a token, watch the tokens of others.

A token lives as long as the session that declared it: a process that exits, is killed
(SIGKILL: seen by the others within milliseconds) or stops answering for one link lease
(SIGSTOP: about :data:`transport.session.DEFAULT_LEASE_MS`) disappears, and every watcher gets
a DELETE sample for its key.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

#: A token that disappears while no router is reachable (the router died, not necessarily its
#: owner) counts as gone only if it has not come back after this long (s): every client
#: reconnects to a restarted router by itself and re-declares its tokens.
ROUTER_OUTAGE_GRACE_S = 5.0

#: ``on_change(key, alive)``: ``alive`` is True when the token appears, False when it goes.
ChangeCallback = Callable[[str, bool], None]


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Announce this process under ``key`` until the session closes."""
    return session.liveliness().declare_token(key)


def watch_tokens(session: zenoh.Session, key_expr: str, on_change: ChangeCallback) -> Any:
    """Call ``on_change(key, alive)`` for every token matching ``key_expr``.

    Tokens that already exist are reported first (``history=True``). Keep ``on_change`` short:
    it runs on a Zenoh thread while holding the GIL. Returns the subscriber (closed with the
    session).
    """
    import zenoh

    def callback(sample: zenoh.Sample) -> None:
        on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(key_expr, callback, history=True)


def router_reachable(session: zenoh.Session) -> bool:
    """Whether the session is connected to at least one router now.

    When the router dies, every remote token is reported gone at once (the session cannot tell
    that from every other process dying); by then this is already False.
    """
    try:
        return bool(session.info.routers_zid())
    except RuntimeError:  # "Already mutably borrowed": the session is being closed by another thread
        return False
