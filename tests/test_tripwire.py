"""The ``no_processes_or_sessions`` tripwire (tests/conftest.py) trips on every way to start a
process this project uses, a spawn-context process pool (the sweep's) among them: a test that
relies on it to prove "starts no process" would otherwise pass whatever the code starts."""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

import pytest
import zenoh

from tests.conftest import TripwireError


def _spawn_pool() -> None:
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        pool.submit(abs, -1).result(timeout=60)


def _forkserver_pool() -> None:
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("forkserver")) as pool:
        pool.submit(abs, -1).result(timeout=60)


def _spawn_process() -> None:
    proc = multiprocessing.get_context("spawn").Process(target=abs, args=(-1,))
    proc.start()
    proc.join(60)


def _run() -> None:
    subprocess.run([sys.executable, "-c", "pass"], check=True)


def _fork() -> None:
    if os.fork() == 0:
        os._exit(0)


def _zenoh() -> None:
    zenoh.open(zenoh.Config())  # (the tripwire raises: nothing to close)


STARTS: dict[str, Callable[[], None]] = {
    "spawn-pool": _spawn_pool, "forkserver-pool": _forkserver_pool, "spawn-process": _spawn_process,
    "subprocess.run": _run, "os.fork": _fork, "zenoh.open": _zenoh,
}


@pytest.mark.parametrize("start", STARTS.values(), ids=STARTS.keys())
def test_tripwire_trips_on_every_way_to_start_a_process(no_processes_or_sessions: None,
                                                        start: Callable[[], None]) -> None:
    with pytest.raises(TripwireError):
        start()
