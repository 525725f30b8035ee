"""Ports and child processes: the operating-system side of starting a run's pieces.

Every package that starts a process or picks a port uses this module (and only this one):

* :func:`free_port` / :func:`free_ports`: TCP ports on ``host`` that nobody listens on now. Given
  a range, they draw from it but never from the kernel's ephemeral range
  (:func:`ephemeral_ports`): a port there can be handed to any outgoing connection (a client
  retrying its router) between the moment it is found free and the moment a router binds it.
* :func:`router_port`: the port of a run's own router (:func:`router_ports`: registered ports
  below Linux's default ephemeral range, or the range ``FORMATION_ROUTER_PORTS`` names).
* :func:`listening`: whether a router could not listen on a port.
* :func:`die_with_parent`: the ``preexec_fn`` of a child that must not outlive its parent.
* :class:`ForkedChildren`: children forked from a pre-imported parent (a *zygote*, which must
  hold no Zenoh session and no threads of its own), each running one function, none outliving it.

Standard library only (and the core's errors).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import random
import signal
import socket
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from formation.errors import UsageError

#: The range a local run's router port is drawn from (``--port`` unset): registered ports, below
#: Linux's default ephemeral range (32768-60999), which the kernel hands to outgoing connections.
ROUTER_PORTS = (28000, 32767)
#: The environment variable that replaces :data:`ROUTER_PORTS`: ``LOW-HIGH`` (e.g. the ports a
#: firewall opens; the test suite gives each of its parallel workers a slice of its own).
ROUTER_PORTS_ENV = "FORMATION_ROUTER_PORTS"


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


def router_ports() -> tuple[int, int]:
    """The range ``(low, high)`` a run's own router port is drawn from: ``FORMATION_ROUTER_PORTS``
    (``LOW-HIGH``) where it is set, else :data:`ROUTER_PORTS`. Raises :class:`UsageError`."""
    text = os.environ.get(ROUTER_PORTS_ENV, "").strip()
    if not text:
        return ROUTER_PORTS
    low_text, _, high_text = text.partition("-")
    try:
        low, high = int(low_text), int(high_text)
    except ValueError:
        low, high = 0, -1
    if not 1 <= low <= high <= 65535:
        raise UsageError(f"{ROUTER_PORTS_ENV}: expected LOW-HIGH with 1 <= LOW <= HIGH <= 65535, got {text!r}")
    return low, high


def router_port(host: str = "127.0.0.1") -> int:
    """A free port on ``host`` for a run's own router: from :func:`router_ports` when that range
    lies outside the ephemeral one (and has a free port), else any the kernel picks."""
    low, high = router_ports()
    ephemeral = ephemeral_ports()
    if ephemeral is None or high < ephemeral[0] or low > ephemeral[1]:
        try:
            return free_port(host, (low, high))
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


def die_with_parent(signum: int = signal.SIGTERM) -> None:
    """``preexec_fn`` of a child that must get SIGTERM when its parent dies (Linux's
    ``PR_SET_PDEATHSIG``: even a SIGKILLed parent, which cannot clean up, takes it along; a no-op
    elsewhere).

    The kernel ties the signal to the *thread* that started the child: start such children from
    a thread that lives as long as the parent does (the main thread). ``signum``: the signal
    (SIGKILL also ends a stopped child, in which a handled SIGTERM would wait until it is resumed).
    """
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, signum)


PR_SET_NAME = 15


def set_process_name(name: str) -> None:
    """Name this process ``name`` (its first 15 bytes) where ``ps``, ``top`` and ``/proc/<pid>/comm``
    show it (Linux; a no-op elsewhere)."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)


#: After a stop signal, how long the forked children get to leave before SIGKILL (s).
FORKED_GRACE_S = 2.0


class ForkedChildren:
    """Children forked from this process, each running one function; :meth:`wait` supervises them.

    For a pre-imported parent (a zygote): it imports and prepares once, then forks one child per
    job, which skips the interpreter's start and the imports. The parent must hold no Zenoh session
    (a session opened in a child forked after its parent opened one hangs) and run no threads of
    its own. None outlives the parent: each child asks for SIGKILL when the parent dies
    (:func:`die_with_parent`, also after a SIGKILL of the parent: its children write nothing that
    an orderly stop would finish), and the parent forwards SIGINT/SIGTERM to them
    (with SIGCONT, for a stopped one), then SIGKILLs those still there :data:`FORKED_GRACE_S` later.
    """

    def __init__(self) -> None:
        self.pids: dict[int, str] = {}  # pid -> name, of the children not reaped yet
        self.codes: dict[str, int] = {}  # name -> exit code (negative: killed by that signal)
        self._signal: int | None = None
        self._previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self._signal = signum

    def fork(self, name: str, run: Callable[[], int]) -> int:
        """Fork a child named ``name`` (:func:`set_process_name`) that exits with ``run()``'s code;
        returns its pid. In the child, SIGINT and SIGTERM get their default handlers back; an
        exception ``run`` raises is printed and exits 1."""
        parent = os.getpid()
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid:
            self.pids[pid] = name
            return pid
        code = 1
        try:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            die_with_parent(signal.SIGKILL)  # (the parent is gone: nothing is left to shut down in order)
            if os.getppid() != parent:  # the parent died before the request took effect
                os._exit(1)
            set_process_name(name)
            code = run()
        except SystemExit as err:
            code = err.code if isinstance(err.code, int) else 1
        except KeyboardInterrupt:
            code = 128 + signal.SIGINT
        except BaseException:  # (whatever it is, the child must not return into the parent's code)
            traceback.print_exc()
            code = 1
        finally:
            with contextlib.suppress(Exception):
                sys.stdout.flush()
                sys.stderr.flush()
            os._exit(code)

    def wait(self) -> int:
        """Wait until every child has exited; returns 0 if each exited 0, else the first non-zero
        code (128 + N for one killed by signal N). A stop signal that arrives meanwhile is forwarded
        (see the class docstring)."""
        forwarded: int | None = None
        kill_at = float("inf")
        while self.pids:
            if self._signal is not None and forwarded is None:
                forwarded = self._signal
                for pid in self.pids:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, forwarded)
                        os.kill(pid, signal.SIGCONT)
                kill_at = time.monotonic() + FORKED_GRACE_S
            if time.monotonic() >= kill_at:
                for pid in self.pids:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
                kill_at = float("inf")
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                time.sleep(0.02)
                continue
            name = self.pids.pop(pid, None)
            if name is not None:
                self.codes[name] = os.waitstatus_to_exitcode(status)
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        failed = [c for c in self.codes.values() if c != 0]
        if not failed:
            return 0
        return failed[0] if failed[0] > 0 else 128 - failed[0]


# --------------------------------------------------------------------------- processes, from /proc


def children(pid: int) -> list[int]:
    """Pids of the direct children of ``pid`` (from ``/proc``; Linux)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        if int(stat[stat.rfind(")") + 2:].split()[1]) == pid:
            out.append(int(entry.name))
    return out


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children, grandchildren, ...)."""
    out: list[int] = []
    todo = [pid]
    while todo:
        kids = children(todo.pop())
        out += kids
        todo += kids
    return out


def process_state(pid: int) -> str:
    """The one-letter state of ``pid`` from ``/proc`` (R, S, T, Z, ...), or "gone"."""
    try:
        stat = (Path("/proc") / str(pid) / "stat").read_text()
    except OSError:
        return "gone"
    return stat[stat.rfind(")") + 2]


def alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    return process_state(pid) not in ("gone", "Z")


def wait_gone(pids: list[int], timeout: float) -> list[int]:
    """Wait until none of ``pids`` is alive (polling ``/proc`` every 50 ms, at most ``timeout`` s);
    the pids still alive after it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.05)
    return [p for p in pids if alive(p)]
