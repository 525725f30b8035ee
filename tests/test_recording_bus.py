"""The recording travels on the bus: one recorder process writes it from telemetry and world batches.

Real processes on loopback (ports 26400-26999). The pieces are started one by one, as on several
machines; the agents are given no output directory. The recording's content is compared with the
one ``formation simulate`` writes for the same spec: the reference recorder recomputes every
agent's view with the batched sensor, independently of the agents' own telemetry.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from formation.analysis import analyse
from formation.plugins import load_spec
from protocol.codec import Event, FlushRequest
from protocol.telemetry import TelemetryBuffer, WorldBuffer, decode_telemetry, decode_world
from recording.commands import RECORDER_NICE
from recording.recorder import Ledger, RunRecorder
from tests.distributed_support import formation, new_run_id, start_router, stop, write_spec
from tests.recording_support import read_recording, verify
from tests.worker_ports import worker_ports
from transport.keys import KeySpace
from transport.processes import free_port
from transport.session import client_options, open_session

pytestmark = pytest.mark.slow

PORTS = worker_ports(26400, 26999)


def pieces(spec: Path, out: Path, endpoint: str, run_id: str) -> tuple[subprocess.Popen[str], ...]:
    """Recorder, coordinator (``--recorder``) and one agent per id, each its own command."""
    common = ["--connect", endpoint, "--run-id", run_id]
    recorder = subprocess.Popen(formation("recorder", str(spec), "--out", str(out), *common),
                                stderr=subprocess.PIPE, text=True)
    coordinator = subprocess.Popen(formation("coordinator", str(spec), "--out", str(out), "--quiet", "--recorder",
                                             *common), stderr=subprocess.PIPE, text=True)
    agents = tuple(subprocess.Popen(formation("agent", str(spec), "--id", str(i), *common), stderr=subprocess.PIPE,
                                    text=True) for i in load_spec(spec).ids)
    return recorder, coordinator, *agents


def test_pieces_one_by_one_make_one_recording_equal_to_the_reference_s(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=240, noise={"position_sigma": 0.02}, delay={"steps": 2},
                      loss={"probability": 0.25})
    out, sim = tmp_path / "run", tmp_path / "sim"
    endpoint = f"tcp/127.0.0.1:{free_port(within=PORTS)}"
    router = start_router(endpoint)
    procs: tuple[subprocess.Popen[str], ...] = ()
    try:
        procs = pieces(spec, out, endpoint, new_run_id("bus"))
        niceness = niceness_once_set(procs[0])  # the recorder lowers its priority (before its session)
        errs = [p.communicate(timeout=120)[1] for p in procs]
    finally:
        for p in procs:  # (a failed assertion above must not leave them running)
            stop(p)
        stop(router)
    assert [p.returncode for p in procs] == [0] * len(procs), errs
    assert niceness == RECORDER_NICE
    summary = json.loads((out / "summary.json").read_text())
    table = summary["recording"]
    assert table["status"] == "complete"
    assert table["telemetry_batches_recorded"] == table["telemetry_batches_sent"]
    assert table["recorder_rss_mb"] > 0
    assert sorted(x.name for x in out.iterdir()) == ["recording.rrd", "spec.toml", "summary.json", "trajectory.npz"]
    done = subprocess.run(formation("simulate", str(spec), "--out", str(sim), "--quiet"), capture_output=True,
                          text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    run_rec, sim_rec = read_recording(out / "recording.rrd"), read_recording(sim / "recording.rrd")
    verify(out / "recording.rrd")
    assert run_rec.entities == sim_rec.entities
    for i in (1, 2, 3, 4):  # what each agent sensed (noise, delay, held readings) and commanded, to the bit
        for entity, column in ((f"/world/agents/{i}/view", "Points2D:positions"),
                               (f"/world/agents/{i}/view", "Points2D:colors"),
                               (f"/world/agents/{i}/command", "Arrows2D:vectors"),
                               (f"/metrics/lost/{i}", "Scalars:scalars")):
            ticks, values = run_rec.rows(entity, column)
            ref_ticks, ref_values = sim_rec.rows(entity, column)
            np.testing.assert_array_equal(ticks, ref_ticks)
            np.testing.assert_array_equal(np.array(values), np.array(ref_values))
    ticks, positions = run_rec.rows("/world/positions", "Points2D:positions")
    ref_ticks, ref_positions = sim_rec.rows("/world/positions", "Points2D:positions")
    np.testing.assert_array_equal(ticks, ref_ticks)
    np.testing.assert_array_equal(np.array(positions), np.array(ref_positions))


def niceness_once_set(proc: subprocess.Popen[str]) -> int:
    """The nice value of ``proc`` once it is not 0 any more, or its last one before it exited."""
    value = 0
    while proc.poll() is None:
        try:
            stat = Path(f"/proc/{proc.pid}/stat").read_text()
        except OSError:
            break
        value = int(stat[stat.rfind(")") + 2:].split()[16])  # field 19 of proc(5): nice
        if value:
            break
        time.sleep(0.01)
    return value


def garbage_for(keys: KeySpace) -> list[tuple[str, bytes]]:
    """Malformed batches on the keys the recorder reads: (key, payload)."""
    wrong_k = TelemetryBuffer(1, 2, 2, 0.0, batch_ticks=1).add(0, [[0.0] * 2] * 2, [True] * 2, [0.0] * 2, 0.0)
    assert wrong_k is not None  # agent 1 has 3 neighbours, not 2
    return [(keys.telemetry(1), b"\x00junk"), (keys.telemetry(1), msgpack.packb({"v": 2, "t": "telemetry", "n": 1})),
            (keys.telemetry(1), wrong_k), (keys.telemetry(99), wrong_k), (keys.world, b"not a batch")]


def started(endpoint: str, keys: KeySpace, coordinator: subprocess.Popen[str]) -> None:
    """Until the run's world batches flow (the recorder and the coordinator are up and ticking)."""
    seen: list[int] = []
    with open_session(client_options([endpoint], None)) as s:
        s.declare_subscriber(keys.world, lambda _sample: seen.append(1))
        deadline = time.monotonic() + 60  # generous: 7 processes start on 2 cores
        while not seen:
            assert coordinator.poll() is None, "the coordinator exited"
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.01)


def test_garbage_on_the_recorders_keys_is_dropped_and_counted(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=1500)
    out = tmp_path / "run"
    run_id = new_run_id("busgarbage")
    keys = KeySpace(run_id)
    endpoint = f"tcp/127.0.0.1:{free_port(within=PORTS)}"
    router = start_router(endpoint)
    procs: tuple[subprocess.Popen[str], ...] = ()
    try:
        procs = pieces(spec, out, endpoint, run_id)
        started(endpoint, keys, procs[1])
        with open_session(client_options([endpoint], None)) as s:
            for key, payload in garbage_for(keys):
                s.put(key, payload)
        errs = [p.communicate(timeout=120)[1] for p in procs]
    finally:
        for p in procs:
            stop(p)
        stop(router)
    assert [p.returncode for p in procs] == [0] * len(procs), errs
    table = json.loads((out / "summary.json").read_text())["recording"]
    assert table["garbage_dropped"] == len(garbage_for(keys))
    assert table["status"] == "complete"  # and nothing of the run was lost for it
    texts = [t[0] for t in read_recording(out / "recording.rrd").rows("/log", "TextLog:text")[1]]
    assert f"recorder: {len(garbage_for(keys))} malformed messages dropped" in texts


def world_rows(path: Path) -> int:
    """Rows of world truth in a recording, also one the recorder has not finished (Rerun warns: no
    footer; 0 while its last message is still being written)."""
    import warnings

    from rerun.error_utils import RerunWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RerunWarning)
        try:
            rec = read_recording(path)
        except (RuntimeError, ValueError, AssertionError):  # not there yet, or a message cut by the writer
            return 0
    return sum(b.num_rows for b in rec.batches.get("/world/positions", []) if "tick" in b.schema.names)


def test_a_dead_recorder_does_not_stop_the_run(tmp_path: Path) -> None:
    """The recorder of a ``formation run`` is SIGKILLed mid-run: the run goes on and says so, and the
    file keeps what was written (``formation run`` salvages it into a valid recording)."""
    from tests.distributed_support import find_child

    spec = write_spec(tmp_path, "rectangle_2d", ticks=3000)
    out = tmp_path / "run"
    port = str(free_port(within=PORTS))
    run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--quiet", "--port", port),
                           stderr=subprocess.PIPE, text=True)
    try:
        recorder = find_child(run.pid, "recorder")
        deadline = time.monotonic() + 60  # generous: rows reach the file in chunks of <= 2 s (CHUNK_S)
        before = 0
        while not before:  # until the (unfinished) file holds rows of the run
            assert time.monotonic() < deadline, "no rows reached the recording"
            assert run.poll() is None, "the run ended first"
            before = world_rows(out / "recording.rrd")
        os.kill(recorder, signal.SIGKILL)
        _, err = run.communicate(timeout=120)
    finally:
        stop(run)
    assert run.returncode == 0, err
    assert "formation coordinator: the recorder was lost at tick " in err
    assert "formation run: the recording was not finished (recorder lost at tick " in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is True
    assert summary["recording"]["status"].startswith("recorder lost at tick ")
    verify(out / "recording.rrd")  # salvaged: a valid recording ...
    assert world_rows(out / "recording.rrd") >= before  # ... with what was written before the recorder died


def test_garbage_counted_in_the_answer(tmp_path: Path) -> None:
    """In-process: the recorder's books count malformed batches (the service drops them the same way)."""
    analysis = analyse(load_spec(Path(__file__).resolve().parents[1] / "specs" / "rectangle_2d.toml"))
    rec = RunRecorder(analysis, tmp_path, "rid")
    world = WorldBuffer(4, 2, 0.0, batch_ticks=2)
    batches = [world.add(k, analysis.model.positions0.tolist(), 0.0) for k in range(4)]
    for b in batches:
        if b is not None:
            rec.world(decode_world(b, 4, 2))
    rec.event(Event(3, "INFO", "a line of the run's log"))
    missing = rec.close(FlushRequest(3, world_batches=3, telemetry_batches={1: 2}))
    assert missing == 1 + 2  # one world batch and agent 1's two batches never came
    texts = [t[0] for t in read_recording(tmp_path / "recording.rrd").rows("/log", "TextLog:text")[1]]
    assert "a line of the run's log" in texts
    assert any(t.startswith("recorder: 3 batches sent were never recorded (world: 1, agent 1: 2)") for t in texts)


def test_ledger_counts_gaps_and_what_never_came() -> None:
    ledger = Ledger()
    for seq in (0, 1, 3, 4):
        ledger.got("world", seq)
    ledger.got(2, 0)
    assert ledger.gaps == 1
    request = FlushRequest(10, world_batches=6, telemetry_batches={2: 1, 3: 2})
    assert ledger.missing(request) == {"world": 2, 3: 2}
    assert not ledger.complete(request)
    assert ledger.complete(FlushRequest(10, world_batches=4, telemetry_batches={2: 1}))


def test_telemetry_decoding_refuses_malformed_batches() -> None:
    buffer = TelemetryBuffer(3, 2, 2, 0.0, batch_ticks=1)
    good = buffer.add(5, [[1.0, 2.0], [3.0, 4.0]], [True, False], [0.5, -0.5], 1.0, lost=1, stale=0)
    assert good is not None
    batch = decode_telemetry(good, 2, 2, 3)
    assert (batch.ticks.tolist(), batch.delivered.tolist(), batch.lost.tolist()) == ([5], [[True, False]], [1])
    assert math.isnan(float(batch.latency_ms[0]))
    doc = msgpack.unpackb(good)
    from protocol.codec import MessageError

    for bad, why in ((b"\xc1", "not msgpack"), (msgpack.packb({**doc, "v": 1}), "schema version"),
                     (msgpack.packb({**doc, "k": 3}), "field 'k'"), (msgpack.packb({**doc, "z": b"\x00" * 7}), "'z'"),
                     (msgpack.packb({**doc, "u": np.array([math.nan, 0.0]).tobytes()}), "non-finite")):
        with pytest.raises(MessageError, match=why):
            decode_telemetry(bad, 2, 2, 3)
    with pytest.raises(MessageError, match="on the key of agent 4"):
        decode_telemetry(good, 2, 2, 4)


@pytest.mark.parametrize(("args", "message"), [
    (["--run-id", "a/b"], r"--run-id: expected 1-64 characters"),
    (["--wait-coordinator", "0"], r"--wait-coordinator: expected a number > 0, got 0"),
    (["--nice", "20"], r"--nice: expected an integer from 0 to 19, got 20"),
    (["--nice", "-1"], r"--nice: expected an integer from 0 to 19, got -1"),
    (["--viewer", "x", "--spawn"], r"argument --spawn: not allowed with argument --viewer"),
])
def test_recorder_usage_errors_are_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    done = subprocess.run(formation("recorder", str(spec), "--out", str(tmp_path / "o"), *args),
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert __import__("re").search(message, done.stderr), done.stderr
    assert not (tmp_path / "o").exists()
