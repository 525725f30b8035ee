"""``formation bag``: a run written as a ROS 2 bag and read back by two independent readers.

The bag (MCAP, CDR, ROS 2 Jazzy types) is read with rosbags' rosbag2 ``Reader`` / ``AnyReader``
and with mcap-ros2-support's decoder, neither of which shares code with the writer's message
building. Expected values come from the run's own files (``trajectory.npz``, the spec) through
independent numpy: poses equal the trajectory to 1e-12, a tick's ``cmd`` is the finite difference
of the trajectory, the errors are ``|p_j - p_i| - d_ij`` from the spec's edges, the tf rotations
are each agent's local frame (the compiled model's frames; under the unicycle the heading's
rotation for the agents without a compass).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.model import compile_model
from formation.plugins import load_spec
from tests.distributed_support import write_spec

Cli = Callable[..., tuple[int, str, str]]
TICKS = 120
TOPICS = {"pose": "geometry_msgs/msg/PoseStamped", "cmd": "geometry_msgs/msg/TwistStamped"}


def rotation_of(q: Any) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion message (x, y, z, w): the textbook formula."""
    x, y, z, w = q.x, q.y, q.z, q.w
    assert math.isclose(x * x + y * y + z * z + w * w, 1.0, abs_tol=1e-12)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def embed(frame: np.ndarray) -> np.ndarray:
    """A 2-D frame as the 3x3 rotation about z (3-D frames as they are)."""
    if frame.shape == (3, 3):
        return frame
    out = np.eye(3)
    out[:2, :2] = frame
    return out


def simulate_and_bag(cli: Cli, tmp_path: Path, spec: Path, *extra: str) -> tuple[Path, Path]:
    run = tmp_path / "run"
    code, _, err = cli("simulate", str(spec), "--out", str(run), "--no-record", "--quiet")
    assert code == 0, err
    bag = tmp_path / "run.mcap"
    code, out, err = cli("bag", str(run), "--out", str(bag), *extra)
    assert code == 0, err
    assert "wrote" in out
    assert bag.is_file()
    return run, bag


def read_anyreader(bag: Path) -> dict[str, list[tuple[int, Any]]]:
    """topic -> [(log time ns, message)] through rosbags' AnyReader (types from the bag itself)."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with AnyReader([bag]) as reader:
        for connection, timestamp, raw in reader.messages():
            out[connection.topic].append((timestamp, reader.deserialize(raw, connection.msgtype)))
    return out


def read_mcap_ros2(bag: Path) -> dict[str, list[tuple[int, Any]]]:
    """topic -> [(log time ns, message)] through mcap-ros2-support (schemas from the bag itself)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with bag.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert channel.message_encoding == "cdr"
            assert schema is not None
            assert schema.encoding == "ros2msg"
            assert message.publish_time == message.log_time
            out[channel.topic].append((message.log_time, decoded))
    return out


def expected_topics(ids: list[int], prefix: str = "/formation") -> dict[str, str]:
    topics = {f"{prefix}/agent_{i}/{kind}": t for i in ids for kind, t in TOPICS.items()}
    topics.update({"/tf": "tf2_msgs/msg/TFMessage", f"{prefix}/edges": "visualization_msgs/msg/MarkerArray",
                   f"{prefix}/errors": "std_msgs/msg/Float64MultiArray"})
    return topics


def check_bag(bag: Path, run: Path, spec_path: Path, reader: Callable[[Path], dict[str, list[tuple[int, Any]]]],
              heading: bool = False) -> None:
    doc = load_spec(spec_path)
    model = compile_model(doc)
    ids = [a.id for a in doc.agents]
    with np.load(run / "trajectory.npz") as f:
        t, p = f["t"], f["p"]
        headings = f["heading"] if heading else None
    _T, _n, d = p.shape
    msgs = reader(bag)
    assert set(msgs) == set(expected_topics(ids))
    stamps = [round(float(x) * 1e9) for x in t]
    assert stamps[0] == 0
    for row, i in enumerate(ids):
        poses = msgs[f"/formation/agent_{i}/pose"]
        assert [ts for ts, _ in poses] == stamps
        for k, (ts, m) in enumerate(poses):
            assert m.header.frame_id == "world"
            assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == ts
            got = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
            want = np.append(p[k, row], 0.0) if d == 2 else p[k, row]
            assert np.max(np.abs(got - want)) <= 1e-12, (i, k)
            r = rotation_of(m.pose.orientation)
            if headings is not None:
                th = float(headings[k, row])
                assert np.allclose(r, embed(np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])),
                                   atol=1e-12)
            else:
                assert np.allclose(r, embed(model.frames[row]), atol=1e-12)
        cmds = msgs[f"/formation/agent_{i}/cmd"]
        assert [ts for ts, _ in cmds] == stamps[:-1]
        for k, (_, m) in enumerate(cmds):
            v = (p[k + 1, row] - p[k, row]) / (t[k + 1] - t[k])
            got = np.array([m.twist.linear.x, m.twist.linear.y, m.twist.linear.z])
            assert np.allclose(got, np.append(v, 0.0) if d == 2 else v, rtol=0, atol=1e-9)
            assert (m.twist.angular.x, m.twist.angular.y, m.twist.angular.z) == (0.0, 0.0, 0.0)
    compass = {a for o in doc.orientation for a in o.agents}
    tf = msgs["/tf"]
    assert [ts for ts, _ in tf] == stamps
    for k, (_, m) in enumerate(tf):
        assert [x.child_frame_id for x in m.transforms] == [f"agent_{i}" for i in ids]
        for row, x in enumerate(m.transforms):
            assert x.header.frame_id == "world"
            got = np.array([x.transform.translation.x, x.transform.translation.y, x.transform.translation.z])
            assert np.max(np.abs(got[:d] - p[k, row])) <= 1e-12
            frame = model.frames[row]
            if headings is not None and ids[row] not in compass:  # a body frame turns with the heading
                th = float(headings[k, row])
                frame = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
            assert np.allclose(rotation_of(x.transform.rotation), embed(frame), atol=1e-12), (k, ids[row])
    index = {a.id: r for r, a in enumerate(doc.agents)}
    pairs = [(index[e.agents[0]], index[e.agents[1]], e.distance) for e in doc.edges]
    errors = msgs["/formation/errors"]
    assert [ts for ts, _ in errors] == stamps
    for k, (_, m) in enumerate(errors):
        want = [math.dist(p[k, a], p[k, b]) - dist for a, b, dist in pairs]
        assert np.allclose(np.asarray(m.data), want, rtol=0, atol=1e-12)
        assert m.layout.dim[0].size == len(pairs)
    oriented = [(index[o.agents[0]], index[o.agents[1]]) for o in doc.orientation]
    edges = msgs["/formation/edges"]
    assert [ts for ts, _ in edges] == stamps
    for k, (_, m) in enumerate(edges):
        by_ns = {mk.ns: mk for mk in m.markers}
        assert set(by_ns) == ({"distance", "orientation"} if oriented else {"distance"})
        for name, wanted in (("distance", [(a, b) for a, b, _ in pairs]), ("orientation", oriented)):
            if not wanted:
                continue
            mk = by_ns[name]
            assert mk.type == 5
            assert mk.header.frame_id == "world"
            pts = np.array([[q.x, q.y, q.z] for q in mk.points])
            ends = np.array([p[k, r] for pair in wanted for r in pair])
            assert np.max(np.abs(pts[:, :d] - ends)) <= 1e-12
        if oriented:
            a, b = by_ns["distance"].color, by_ns["orientation"].color
            assert (a.r, a.g, a.b) != (b.r, b.g, b.b)


@pytest.mark.parametrize("reader", [read_anyreader, read_mcap_ros2], ids=["rosbags-AnyReader", "mcap-ros2-support"])
def test_bag_of_the_rectangle_reads_back_as_the_trajectory(cli: Cli, tmp_path: Path, reader: Any) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", TICKS)
    run, bag = simulate_and_bag(cli, tmp_path, spec)
    check_bag(bag, run, spec, reader)


def test_bag_of_the_tetrahedron_3d(cli: Cli, tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "tetrahedron_3d", 60)
    run, bag = simulate_and_bag(cli, tmp_path, spec)
    check_bag(bag, run, spec, read_mcap_ros2)


def test_bag_under_the_unicycle_carries_the_heading(cli: Cli, tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "hexagon_2d", 80, dynamics={"model": "unicycle"})
    run, bag = simulate_and_bag(cli, tmp_path, spec)
    check_bag(bag, run, spec, read_anyreader, heading=True)


def test_bag_metadata_types_and_hashes_are_the_jazzy_ones(cli: Cli, tmp_path: Path) -> None:
    """rosbags' rosbag2 Reader opens the bare .mcap (MCAP storage, CDR); the rosbag2 metadata record
    inside it (read with the mcap library) gives each topic the RIHS01 hash of its Jazzy type."""
    import yaml
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    spec = write_spec(tmp_path, "rectangle_2d", 10)
    _, bag = simulate_and_bag(cli, tmp_path, spec)
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        assert reader.start_time == 0
        assert reader.duration == round(10 * 0.01 * 1e9) + 1  # (rosbags: last - first + 1 ns)
        found = {c.topic: c for c in reader.connections}
        assert set(found) == set(expected_topics([1, 2, 3, 4]))
        for topic, msgtype in expected_topics([1, 2, 3, 4]).items():
            c = found[topic]
            assert c.msgtype == msgtype
            assert getattr(c.ext, "serialization_format", None) == "cdr"
    with bag.open("rb") as f:
        records = list(make_reader(f).iter_metadata())
    assert [r.name for r in records] == ["rosbag2"]
    meta = yaml.safe_load(records[0].metadata["serialized_metadata"])
    assert meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == [bag.name]
    hashes = {x["topic_metadata"]["name"]: (x["topic_metadata"]["type"], x["topic_metadata"]["type_description_hash"])
              for x in meta["topics_with_message_count"]}
    assert hashes == {topic: (msgtype, jazzy.hash_rihs01(msgtype))
                      for topic, msgtype in expected_topics([1, 2, 3, 4]).items()}
    assert list(tmp_path.glob(".run.mcap*")) == []  # nothing half-written left beside it


def test_rate_thins_the_instants(cli: Cli, tmp_path: Path) -> None:
    """dt = 0.01 s, 120 ticks (t = 0 ... 1.2 s) at 10 Hz: t = 0, 0.1, ..., 1.2 (13 instants)."""
    spec = write_spec(tmp_path, "rectangle_2d", TICKS)
    run, bag = simulate_and_bag(cli, tmp_path, spec, "--rate", "10", "--prefix", "/swarm/a")
    msgs = read_anyreader(bag)
    assert set(msgs) == set(expected_topics([1, 2, 3, 4], "/swarm/a"))
    with np.load(run / "trajectory.npz") as f:
        t, p = f["t"], f["p"]
    poses = msgs["/swarm/a/agent_2/pose"]
    assert [ts for ts, _ in poses] == [k * 100_000_000 for k in range(13)]
    for k, (_, m) in enumerate(poses):
        assert (m.pose.position.x, m.pose.position.y) == tuple(p[10 * k, 1])
    cmd = msgs["/swarm/a/agent_2/cmd"]
    assert len(cmd) == 12  # (the last instant has no next tick)
    v = (p[11, 1] - p[10, 1]) / (t[11] - t[10])  # the velocity over the tick, not over the thinned step
    assert np.allclose([cmd[1][1].twist.linear.x, cmd[1][1].twist.linear.y], v, rtol=0, atol=1e-9)


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("formation: error: ")
    return lines[0]


def test_a_run_directory_without_a_trajectory_is_exit_2(cli: Cli, tmp_path: Path) -> None:
    (tmp_path / "run").mkdir()
    code, _, err = cli("bag", str(tmp_path / "run"), "--out", str(tmp_path / "x.mcap"))
    assert code == 2
    assert "trajectory.npz" in one_error_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


@pytest.mark.parametrize(("flags", "needle"), [
    (("--prefix", "formation"), "--prefix"),
    (("--prefix", "/bad prefix"), "--prefix"),
    (("--prefix", "/1abc"), "--prefix"),
    (("--rate", "0"), "--rate"),
])
def test_bad_flags_of_bag_are_exit_2(cli: Cli, tmp_path: Path, flags: tuple[str, ...], needle: str) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", 5)
    code, _, err = cli("simulate", str(spec), "--out", str(tmp_path / "run"), "--no-record", "--quiet")
    assert code == 0
    code, _, err = cli("bag", str(tmp_path / "run"), "--out", str(tmp_path / "x.mcap"), *flags)
    assert code == 2
    line = one_error_line(err)
    assert needle in line
    assert flags[1] in line
    assert not (tmp_path / "x.mcap").exists()


def test_an_out_that_is_not_mcap_is_exit_2(cli: Cli, tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", 5)
    cli("simulate", str(spec), "--out", str(tmp_path / "run"), "--no-record", "--quiet")
    code, _, err = cli("bag", str(tmp_path / "run"), "--out", str(tmp_path / "x.bag"))
    assert code == 2
    assert "--out" in one_error_line(err)


@pytest.mark.parametrize(("flags", "needle"), [
    (("--domain", "233"), "--domain"),
    (("--domain", "-1"), "--domain"),
    (("--prefix", "no/leading/slash"), "--prefix"),
])
def test_bad_flags_of_the_bridge_are_exit_2_before_any_session(
        cli: Cli, tmp_path: Path, no_processes_or_sessions: None, flags: tuple[str, ...], needle: str) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", 5)
    code, _, err = cli("ros2", str(spec), "--connect", "tcp/127.0.0.1:1", *flags)
    assert code == 2
    line = one_error_line(err)
    assert needle in line
    assert flags[1] in line


def test_thinning_keeps_the_first_each_due_and_the_last_instant() -> None:
    """At 7 Hz on t = 0, 0.01, ..., 1.19 s: each instant is due 1/7 s = 0.1429 s after the last kept
    one, so ticks 0, 15, 30, ..., 105 (the first at or after each due time); the next would be due
    at 1.1929 s, after the last tick (1.19 s), which is kept anyway."""
    from ros2.bag import kept_rows

    t = np.arange(120) * 0.01
    assert kept_rows(t, 7.0) == [0, 15, 30, 45, 60, 75, 90, 105, 119]
    assert kept_rows(t, None) == list(range(120))
    assert kept_rows(t[:1], 7.0) == [0]
