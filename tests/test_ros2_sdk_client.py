"""An independent ROS 2 client, zenoh-ros2-sdk (a third-party pure-Python rmw_zenoh client), subscribes
to the bridge's pose topic and receives the run's poses.

As shipped, the SDK fetches message definitions with git at run time; here it runs offline with
the definitions given locally: ``.msg`` files written from rosbags' Jazzy typestore into a
directory the SDK's message registry is pointed at. The SDK computes the RIHS01 hash and the key
expression itself (the bridge's are not given to it), so receiving anything means both sides
agree on the key. It is the only subscriber of any data key, so the bridge, which builds only the
topics someone matches, sends it that one topic. It runs in a child process (its session is a
process-wide singleton).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.distributed_support import formation, router, stop, write_spec
from tests.test_ros2_bridge import WAIT_S, RosListener
from tests.worker_ports import worker_ports

PORTS = worker_ports(26400, 26599)
TICKS = 100
SEPARATOR = "=" * 80 + "\nMSG: "

CLIENT = r"""
import json, sys, threading
from zenoh_ros2_sdk.message_registry import get_registry
get_registry(messages_dir=sys.argv[1])  # the local definitions: no git, no network
from zenoh_ros2_sdk import ROS2Subscriber
host, port = sys.argv[2].removeprefix("tcp/").rsplit(":", 1)
expected, done = int(sys.argv[4]), threading.Event()
seen = []
def on_pose(msg):
    seen.append([msg.header.stamp.sec, msg.header.stamp.nanosec, msg.pose.position.x, msg.pose.position.y])
    if len(seen) >= expected:
        done.set()
sub = ROS2Subscriber("/formation/agent_1/pose", "geometry_msgs/msg/PoseStamped", on_pose, domain_id=int(sys.argv[3]),
                     router_ip=host, router_port=int(port))
print("subscribed", sub.keyexpr, flush=True)
done.wait(float(sys.argv[5]))
print(json.dumps(seen), flush=True)
sub.close()
sub.session_mgr.close()
"""


def write_definitions(root: Path, msgtype: str) -> None:
    """``<root>/<pkg>/msg/<Name>.msg`` for ``msgtype`` and every type it uses, from the typestore."""
    from rosbags.typesys import Stores, get_typestore

    text, _ = get_typestore(Stores.ROS2_JAZZY).generate_msgdef(msgtype, ros_version=2)
    main, *others = text.split(SEPARATOR)
    parts = [(msgtype, main)] + [(o.split("\n", 1)[0], o.split("\n", 1)[1]) for o in others]
    for name, body in parts:
        pkg, *_, short = name.split("/")
        path = root / pkg / "msg" / f"{short}.msg"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(body.strip() + "\n")


def test_zenoh_ros2_sdk_receives_the_poses_offline(tmp_path: Path) -> None:
    definitions = tmp_path / "msg"
    write_definitions(definitions, "geometry_msgs/msg/PoseStamped")
    spec = write_spec(tmp_path, "rectangle_2d", TICKS)
    domain = 3
    out = tmp_path / "run"
    with router(PORTS) as endpoint:
        # Tokens only (to see when the SDK's subscription is there): the SDK is the one subscriber of
        # any data, so the bridge builds and sends only the pose topic it matches.
        listener = RosListener(endpoint, domain, data=False)
        bridge = subprocess.Popen(formation("ros2", str(spec), "--connect", endpoint, "--run-id", "sdk-t",
                                            "--domain", str(domain)), stderr=subprocess.PIPE, text=True)
        client = subprocess.Popen([sys.executable, "-c", CLIENT, str(definitions), endpoint, str(domain),
                                   str(TICKS + 1), str(WAIT_S)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path),
                                                  "ZENOH_CONFIG_OVERRIDE": 'mode="client"'})
        try:
            assert client.stdout is not None
            assert client.stderr is not None
            first = client.stdout.readline()
            assert first.startswith("subscribed 3/formation/agent_1/pose/"), (first, client.stderr.read())
            with listener.changed:  # the SDK's node and subscription tokens, and the bridge's node + 12 publishers
                assert listener.changed.wait_for(
                    lambda: any("/MS/" in k for k in listener.tokens) and len(listener.tokens) >= 15, timeout=WAIT_S)
            run = subprocess.run(formation("run", str(spec), "--out", str(out), "--connect", endpoint, "--run-id",
                                           "sdk-t", "--quiet"), capture_output=True, text=True, timeout=300)
            assert run.returncode == 0, run.stderr
            received = json.loads(client.stdout.readline())
            assert client.wait(WAIT_S) == 0, client.stderr.read()
            assert bridge.wait(WAIT_S) == 0
        finally:
            stop(client)
            stop(bridge)
            listener.close()
    with np.load(out / "trajectory.npz") as f:
        t, p = f["t"], f["p"]
    assert len(received) == len(t)
    for k, (sec, nanosec, x, y) in enumerate(received):
        assert sec * 1_000_000_000 + nanosec == round(float(t[k]) * 1e9)
        assert (x, y) == (p[k, 0, 0], p[k, 0, 1])
