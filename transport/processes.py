"""Ports and child processes: the operating-system side of starting a run's pieces.

Every package that starts a process or picks a port uses this module (and only this one):

* :func:`free_port` / :func:`free_ports`: TCP ports on ``host`` that nobody listens on now. Given
  a range, they draw from it but never from the kernel's ephemeral range
  (:func:`ephemeral_ports`): a port there can be handed to any outgoing connection (a client
  retrying its router) between the moment it is found free and the moment a router binds it.
* :func:`router_port`: the port of a run's own router (:data:`ROUTER_PORTS`, registered ports
  below Linux's default ephemeral range).
* :func:`listening`: whether a router could not listen on a port.
* :func:`die_with_parent`: the ``preexec_fn`` of a child that must not outlive its parent.

Standard library only.
"""

from __future__ import annotations

import ctypes
import random
import signal
import socket
from pathlib import Path
from typing import Any

#: The range a local run's router port is drawn from (``--port`` unset): registered ports, below
#: Linux's default ephemeral range (32768-60999), which the kernel hands to outgoing connections.
ROUTER_PORTS = (28000, 32767)


class NoFreePortError(RuntimeError):
    """No free port was found where one was asked for."""


def ephemeral_ports() -> tuple[int, int] | None:
    """The kernel's ephemeral port range ``(low, high)``, or None where it cannot be read."""
    try:
        low, high = (int(v) for v in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        return None
    return low, high


def _bindable(host: str, port: int) -> int | None:
    """The port bound on ``host`` (``port`` 0: one the kernel picks), or None if it is taken."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return None
        return int(s.getsockname()[1])


def free_ports(count: int, host: str = "127.0.0.1", within: tuple[int, int] | None = None) -> list[int]:
    """``count`` distinct TCP ports on ``host`` that nobody listens on now.

    ``within`` ``(low, high)``: drawn at random from that range, never from the kernel's
    ephemeral range; None: picked by the kernel. Raises :class:`NoFreePortError`.
    """
    if within is None:
        candidates: list[int] = []
    else:
        ephemeral = ephemeral_ports() or (32768, 60999)  # (Linux's default where it cannot be read)
        candidates = [p for p in range(within[0], within[1] + 1) if not ephemeral[0] <= p <= ephemeral[1]]
        if not candidates:
            raise NoFreePortError(f"ports {within[0]}-{within[1]} all lie in the kernel's ephemeral range "
                             f"{ephemeral[0]}-{ephemeral[1]}")
    found: list[int] = []
    for _ in range(max(500, 20 * count)):
        port = _bindable(host, random.choice(candidates) if candidates else 0)
        if port is not None and port not in found:
            found.append(port)
            if len(found) == count:
                return found
    where = f"in {within[0]}-{within[1]}" if within else "from the kernel"
    raise NoFreePortError(f"no {count} free TCP port{'s' if count > 1 else ''} on {host} {where}")


def free_port(host: str = "127.0.0.1", within: tuple[int, int] | None = None) -> int:
    """One port of :func:`free_ports`."""
    return free_ports(1, host, within)[0]


def router_port(host: str = "127.0.0.1") -> int:
    """A free port on ``host`` for a run's own router: from :data:`ROUTER_PORTS` when that range
    lies outside the ephemeral one (and has a free port), else any the kernel picks."""
    low, high = ROUTER_PORTS
    ephemeral = ephemeral_ports()
    if ephemeral is None or high < ephemeral[0] or low > ephemeral[1]:
        try:
            return free_port(host, ROUTER_PORTS)
        except NoFreePortError:
            pass
    return free_port(host)


def listening(host: str, port: int) -> bool:
    """Whether something holds ``port`` on ``host`` so that a router could not listen there.

    Binds with ``SO_REUSEADDR``, as the router does: connections of an earlier run still in
    TIME_WAIT on the port do not count.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


PR_SET_PDEATHSIG = 1


def _prctl() -> Any:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux
        return None


#: Looked up once in the parent, so the child only makes the system call between fork and exec.
_PRCTL = _prctl()


def die_with_parent() -> None:
    """``preexec_fn`` of a child that must get SIGTERM when its parent dies (Linux's
    ``PR_SET_PDEATHSIG``: even a SIGKILLed parent, which cannot clean up, takes it along; a no-op
    elsewhere).

    The kernel ties the signal to the *thread* that started the child: start such children from
    a thread that lives as long as the parent does (the main thread).
    """
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, signal.SIGTERM)
