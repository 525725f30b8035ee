"""``formation ros2`` and ``formation run --ros2``: the live bridge seen by a plain Zenoh client.

Real processes on loopback (ports 26400-26599): a ``formation router``, the bridge, a lockstep run.
A plain zenoh-python session (not the bridge's code) subscribes to the key expressions built here
from ros2/rmw_zenoh ``docs/design.md``'s format, ``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/
RIHS01_<hash>``, with the hashes from rosbags' Jazzy typestore, and watches ``@ros2_lv/<domain>/**``.
The payloads are deserialised with rosbags and compared with the run's ``trajectory.npz`` tick by
tick; the run itself must still equal the reference simulator exactly (the bridge only listens).
"""

from __future__ import annotations

import itertools
import json
import re
import struct
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.plugins import load_spec
from tests.distributed_support import formation, reference, router, stop, write_spec
from tests.worker_ports import worker_ports

PORTS = worker_ports(26400, 26599)
TICKS = 150
#: Generous bound (s) on waiting for processes on a loaded 2-core machine; the waits end on events.
WAIT_S = 60.0


def expected_keys(domain: int, ids: list[int]) -> dict[str, tuple[str, str]]:
    """data key -> (topic, type), written out from the design doc's format (not the bridge's code)."""
    from rosbags.typesys import Stores, get_typestore

    jazzy = get_typestore(Stores.ROS2_JAZZY)
    topics = {f"/formation/agent_{i}/pose": "geometry_msgs/msg/PoseStamped" for i in ids}
    topics |= {f"/formation/agent_{i}/cmd": "geometry_msgs/msg/TwistStamped" for i in ids}
    topics |= {"/tf": "tf2_msgs/msg/TFMessage", "/formation/edges": "visualization_msgs/msg/MarkerArray",
               "/formation/errors": "std_msgs/msg/Float64MultiArray", "/clock": "rosgraph_msgs/msg/Clock"}
    out = {}
    for topic, msgtype in topics.items():
        pkg, _, name = msgtype.split("/")
        out[f"{domain}{topic}/{pkg}::msg::dds_::{name}_/{jazzy.hash_rihs01(msgtype)}"] = (topic, msgtype)
    return out


class RosListener:
    """A plain Zenoh client: every sample on ``<domain>/**`` (key, payload, attachment) and the
    liveliness tokens under ``@ros2_lv/<domain>/**``."""

    def __init__(self, endpoint: str, domain: int, data: bool = True) -> None:
        import zenoh

        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(cfg)
        self.samples: dict[str, list[tuple[bytes, bytes | None]]] = defaultdict(list)
        self.tokens: set[str] = set()
        self.changed = threading.Condition()
        self.session.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", self._token, history=True)
        if data:  # (without: only the tokens)
            self.session.declare_subscriber(f"{domain}/**", self._sample)

    def _token(self, sample: Any) -> None:
        import zenoh

        with self.changed:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self.tokens.add(key)
            else:
                self.tokens.discard(key)
            self.changed.notify_all()

    def _sample(self, sample: Any) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        self.samples[str(sample.key_expr)].append((sample.payload.to_bytes(), attachment))

    def wait_tokens(self, count: int) -> set[str]:
        with self.changed:
            assert self.changed.wait_for(lambda: len(self.tokens) >= count, timeout=WAIT_S), self.tokens
            return set(self.tokens)

    def close(self) -> None:
        self.session.close()  # type: ignore[no-untyped-call]


def deserialize(payload: bytes, msgtype: str) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(payload, msgtype)


def check_samples(listener: RosListener, out: Path, spec: Path, domain: int, complete: bool) -> None:
    """Every topic arrived on its documented key; payloads decode into the truth of their tick;
    attachments are 33 bytes with strictly increasing sequence numbers, one GID per publisher."""
    doc = load_spec(spec)
    ids = [a.id for a in doc.agents]
    dt = doc.run.dt
    with np.load(out / "trajectory.npz") as f:
        t, p = f["t"], f["p"]
    keys = expected_keys(domain, ids)
    assert set(listener.samples) == set(keys)
    gids = set()
    for key, samples in listener.samples.items():
        topic, msgtype = keys[key]
        sequences = []
        for payload, attachment in samples:
            assert payload[:4] == b"\x00\x01\x00\x00"
            assert attachment is not None
            assert len(attachment) == 33
            seq, stamp_ns, gid_size, gid = struct.unpack("<qqB16s", attachment)  # design.md, "Publishers"
            assert gid_size == 16
            assert abs(stamp_ns - time.time_ns()) < 3600 * 10**9  # (a wall-clock source time)
            sequences.append(seq)
            gids.add(gid)
        assert all(b > a for a, b in itertools.pairwise(sequences)), (topic, sequences[:10])
        if topic.endswith("/pose"):
            row = ids.index(int(topic.split("/")[2].removeprefix("agent_")))
            ticks = []
            for payload, _ in samples:
                m = deserialize(payload, msgtype)
                k = round((m.header.stamp.sec + m.header.stamp.nanosec * 1e-9) / dt)
                ticks.append(k)
                assert m.header.frame_id == "world"
                got = (m.pose.position.x, m.pose.position.y, m.pose.position.z)
                assert got == (p[k, row, 0], p[k, row, 1], 0.0), (topic, k)
            if complete:
                assert ticks == list(range(len(t)))
            else:  # (a bridge that joined late: the ticks from then on)
                assert ticks == list(range(ticks[0], len(t))), ticks[:5]
    assert len(gids) == len(keys)


def check_tokens(tokens: set[str], domain: int, ids: list[int], node: str = "formation_bridge") -> None:
    from ros2 import rmw

    parsed = [rmw.parse_token(k) for k in tokens]
    nodes = [x for x in parsed if x.kind == "NN"]
    pubs = [x for x in parsed if x.kind == "MP"]
    assert len(nodes) == 1
    assert len(pubs) == len(parsed) - 1
    assert nodes[0].node == node
    # the bridge's Zenoh session id as Zenoh writes it (so does rmw_zenoh): up to 32 hex digits,
    # without leading zeros (31 digits in one run of 16)
    assert re.fullmatch(r"[1-9a-f][0-9a-f]{0,31}", nodes[0].session_id), nodes[0].session_id
    assert {x.domain for x in parsed} == {domain}
    assert {x.session_id for x in parsed} == {nodes[0].session_id}
    keys = expected_keys(domain, ids)
    by_topic = {x.topic: x for x in pubs}
    assert set(by_topic) == {topic for topic, _ in keys.values()}
    for topic, msgtype in keys.values():
        x = by_topic[topic]
        pkg, _, name = msgtype.split("/")
        assert (x.dds_type, x.node) == (f"{pkg}::msg::dds_::{name}_", node)
        assert f"{domain}{topic}/{x.dds_type}/{x.type_hash}" in keys
        depth = {"/tf": 100, "/clock": 1}.get(topic, 10)
        assert x.qos == f"::,{depth}:,:,:,,"  # reliable, volatile, keep last `depth`
    assert len({x.entity_id for x in pubs}) == len(pubs)


def test_the_bridge_publishes_a_lockstep_run_as_rmw_zenoh_does(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", TICKS)
    ids = [1, 2, 3, 4]
    domain = 7
    out = tmp_path / "run"
    with router(PORTS) as endpoint:
        listener = RosListener(endpoint, domain)
        bridge = subprocess.Popen(formation("ros2", str(spec), "--connect", endpoint, "--run-id", "ros2-t",
                                            "--domain", str(domain)), stderr=subprocess.PIPE, text=True)
        try:
            tokens = listener.wait_tokens(1 + len(expected_keys(domain, ids)))
            check_tokens(tokens, domain, ids)
            run = subprocess.run(formation("run", str(spec), "--out", str(out), "--connect", endpoint, "--run-id",
                                           "ros2-t", "--quiet"), capture_output=True, text=True, timeout=300)
            assert run.returncode == 0, run.stderr
            assert bridge.wait(WAIT_S) == 0, bridge.stderr.read() if bridge.stderr else ""
            with listener.changed:  # the bridge's tokens go with it
                assert listener.changed.wait_for(lambda: not listener.tokens, timeout=WAIT_S)
        finally:
            stop(bridge)
            listener.close()
    check_samples(listener, out, spec, domain, complete=True)
    with np.load(out / "trajectory.npz") as f:
        assert np.array_equal(f["p"], reference(spec).p)  # the run is unchanged: lockstep = reference


def test_run_with_ros2_starts_the_bridge(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", TICKS)
    domain = 11
    out = tmp_path / "run"
    with router(PORTS) as endpoint:
        listener = RosListener(endpoint, domain)
        try:
            run = subprocess.run(formation("run", str(spec), "--out", str(out), "--connect", endpoint, "--quiet",
                                           "--ros2", "--ros2-domain", str(domain)),
                                 capture_output=True, text=True, timeout=300)
            assert run.returncode == 0, run.stderr
            with listener.changed:  # `formation run` stopped the bridge with the rest
                assert listener.changed.wait_for(lambda: not listener.tokens, timeout=WAIT_S)
        finally:
            listener.close()
    check_samples(listener, out, spec, domain, complete=True)  # (the run waited for the bridge)
    with np.load(out / "trajectory.npz") as f:
        assert np.array_equal(f["p"], reference(spec).p)


def test_the_bridge_gives_up_without_a_coordinator(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", 5)
    with router(PORTS) as endpoint:
        done = subprocess.run(formation("ros2", str(spec), "--connect", endpoint, "--run-id", "nobody",
                                        "--wait-coordinator", "0.5"), capture_output=True, text=True, timeout=120)
    assert done.returncode == 4
    assert done.stderr.strip().splitlines() == [
        "formation: error: ros2 bridge: no coordinator for run 'nobody' within 0.5 s"]


@pytest.mark.parametrize(("flags", "needle"), [
    (("--ros2", "--no-record"), "--no-record"),
    (("--ros2", "--ros2-domain", "300"), "--ros2-domain"),
    (("--ros2-domain", "3"), "only with --ros2"),
])
def test_bad_ros2_flags_of_run_are_exit_2(tmp_path: Path, flags: tuple[str, ...], needle: str) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", 5)
    done = subprocess.run(formation("run", str(spec), "--out", str(tmp_path / "run"), *flags),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1
    assert needle in lines[0]
    assert not (tmp_path / "run").exists()
