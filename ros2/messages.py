"""The ROS 2 messages of a formation at one instant: the topics, their types, and the messages built
with the ROS 2 Jazzy definitions of ``rosbags`` (its typestore gives the classes, the CDR encoder
and the RIHS01 type hashes; nothing here is hand-typed).

Topics (``PREFIX`` is ``/formation`` unless told otherwise; ``<id>`` is the spec's agent id):

=================================  ===================================  ===========================================
topic                              type                                 what
=================================  ===================================  ===========================================
``PREFIX/agent_<id>/pose``         ``geometry_msgs/msg/PoseStamped``    world position (m; z = 0 in 2-D) and
                                                                        orientation: the heading under a robot
                                                                        model with one (the unicycle), else the
                                                                        agent's local frame ``R_i``
``PREFIX/agent_<id>/cmd``          ``geometry_msgs/msg/TwistStamped``   the world velocity applied over the tick
                                                                        from this instant to the next (m/s)
``/tf``                            ``tf2_msgs/msg/TFMessage``           ``world`` -> ``agent_<id>`` for every agent:
                                                                        its position and local-frame rotation
``PREFIX/edges``                   ``visualization_msgs/msg/MarkerArray``  the distance edges (LINE_LIST, ns
                                                                        ``distance``) and the orientation edges
                                                                        (ns ``orientation``, their own colour)
``PREFIX/errors``                  ``std_msgs/msg/Float64MultiArray``   ``|p_j - p_i| - d_ij`` per distance edge
                                                                        (m), in the spec's edge order (the
                                                                        layout's label lists it)
``/clock`` (live bridge only)      ``rosgraph_msgs/msg/Clock``          the simulated time
=================================  ===================================  ===========================================

Every header is stamped with the simulated time ``t`` (s from the run's start) in frame ``world``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from formation.model import FormationModel

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

FloatArray = NDArray[np.float64]

DEFAULT_PREFIX = "/formation"
WORLD_FRAME = "world"
POSE = "geometry_msgs/msg/PoseStamped"
TWIST = "geometry_msgs/msg/TwistStamped"
TF = "tf2_msgs/msg/TFMessage"
MARKERS = "visualization_msgs/msg/MarkerArray"
ERRORS = "std_msgs/msg/Float64MultiArray"
CLOCK = "rosgraph_msgs/msg/Clock"
#: Colours (r, g, b, a) of the edges: distance edges grey-blue, orientation edges orange.
DISTANCE_COLOUR = (0.45, 0.55, 0.75, 1.0)
ORIENTATION_COLOUR = (1.0, 0.55, 0.0, 1.0)
#: Line widths (m) of the edge markers.
DISTANCE_WIDTH = 0.03
ORIENTATION_WIDTH = 0.06


@cache
def typestore() -> Typestore:
    """The ROS 2 Jazzy typestore of ``rosbags`` (message classes, CDR, RIHS01 hashes)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def type_hash(msgtype: str) -> str:
    """``RIHS01_<64 hex>`` of ``msgtype`` (REP-2016), from the typestore."""
    value: str = typestore().hash_rihs01(msgtype)
    return value


def serialize(msg: Any, msgtype: str) -> bytes:
    """CDR little-endian with the encapsulation header ``00 01 00 00``."""
    return bytes(typestore().serialize_cdr(msg, msgtype))


@dataclass(frozen=True)
class Channel:
    """One topic: its absolute name, its message type and the history depth it is offered with."""

    topic: str
    msgtype: str
    depth: int = 10


def agent_frame_id(agent_id: int) -> str:
    return f"agent_{agent_id}"


def channels(model: FormationModel, prefix: str = DEFAULT_PREFIX, clock: bool = False) -> list[Channel]:
    """The topics of ``model``'s formation, in the order :meth:`TickMessages.messages` fills them."""
    ids = [int(i) for i in model.ids]
    out = [Channel(f"{prefix}/agent_{i}/pose", POSE) for i in ids]
    out += [Channel(f"{prefix}/agent_{i}/cmd", TWIST) for i in ids]
    out += [Channel("/tf", TF, depth=100), Channel(f"{prefix}/edges", MARKERS), Channel(f"{prefix}/errors", ERRORS)]
    if clock:
        out.append(Channel("/clock", CLOCK, depth=1))
    return out


def quaternion(rotation: FloatArray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (2x2: about z; 3x3), with w >= 0."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape == (2, 2):
        half = 0.5 * math.atan2(r[1, 0], r[0, 0])
        return 0.0, 0.0, math.sin(half), math.cos(half)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = (0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s)
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = ((r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = ((r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s)
    norm = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[3] < 0 else 1.0
    x, y, z, w = (sign * c / norm for c in q)
    return x, y, z, w


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``theta`` rad about z."""
    return quaternion(np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]))


def stamp_ns(t: float) -> int:
    """Simulated time ``t`` (s) in integer nanoseconds."""
    return round(t * 1e9)


class RobotView:
    """What the messages need of the robot model: each agent's local frame and the pose orientation
    (the one place that reads ``model.robot``)."""

    def __init__(self, model: FormationModel) -> None:
        robot = model.robot
        self.robot = robot
        self.width = robot.width
        self.has_heading = bool(getattr(robot.dynamics, "heading", False))
        self.state_name: str | None = getattr(robot.dynamics, "state_name", None) if robot.width else None

    def frames(self, state: FloatArray | None) -> FloatArray:
        """The local frames (n, d, d) in ``state`` (n, S) (S = 0: the constant frames)."""
        return self.robot.frames(state) if state is not None else self.robot.frames0

    def orientations(self, state: FloatArray | None, frames: FloatArray) -> list[tuple[float, float, float, float]]:
        """Each agent's pose orientation (x, y, z, w): its heading when the model has one, else its frame."""
        if self.has_heading and state is not None:
            headings = self.robot.dynamics.heading_of(state)
            return [yaw_quaternion(float(h)) for h in np.asarray(headings).reshape(-1)]
        return [quaternion(f) for f in frames]


class TickMessages:
    """Builds the messages of one instant of ``model``'s formation (module docstring)."""

    def __init__(self, model: FormationModel, prefix: str = DEFAULT_PREFIX) -> None:
        self.model = model
        self.ids = [int(i) for i in model.ids]
        self.d = model.d
        self.view = RobotView(model)
        self.channels = channels(model, prefix)
        self.label = "edges: " + " ".join(f"{self.ids[int(a)]}-{self.ids[int(b)]}" for a, b in model.edges)
        t = typestore().types
        self.T = t
        self.header_cls, self.time_cls = t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"]

    def _header(self, ns: int) -> Any:
        return self.header_cls(stamp=self.time_cls(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
                               frame_id=WORLD_FRAME)

    def _point(self, p: FloatArray) -> Any:
        return self.T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]) if self.d == 3 else 0.0)

    def _vector(self, v: FloatArray) -> Any:
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]) if self.d == 3 else 0.0)

    def _quaternion(self, q: tuple[float, float, float, float]) -> Any:
        return self.T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])

    def messages(self, t: float, p: FloatArray, state: FloatArray | None = None,
                 velocity: FloatArray | None = None) -> list[tuple[Channel, Any]]:
        """The messages at simulated time ``t`` (s) with positions ``p`` (n, d) m, the robot's state
        beyond position ``state`` (n, S) and the world velocity applied from now to the next
        instant ``velocity`` (n, d) m/s (None: no ``cmd`` messages, e.g. at the last instant)."""
        T, n = self.T, len(self.ids)
        ns = stamp_ns(t)
        frames = self.view.frames(state)
        orientations = self.view.orientations(state, frames)
        out: list[tuple[Channel, Any]] = []
        for r in range(n):
            pose = T["geometry_msgs/msg/Pose"](position=self._point(p[r]),
                                               orientation=self._quaternion(orientations[r]))
            out.append((self.channels[r], T[POSE](header=self._header(ns), pose=pose)))
        if velocity is not None:
            zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            for r in range(n):
                twist = T["geometry_msgs/msg/Twist"](linear=self._vector(velocity[r]), angular=zero)
                out.append((self.channels[n + r], T[TWIST](header=self._header(ns), twist=twist)))
        transforms = [T["geometry_msgs/msg/TransformStamped"](
            header=self._header(ns), child_frame_id=agent_frame_id(self.ids[r]),
            transform=T["geometry_msgs/msg/Transform"](translation=self._vector(p[r]),
                                                       rotation=self._quaternion(quaternion(frames[r]))))
            for r in range(n)]
        out.append((self.channels[2 * n], T[TF](transforms=transforms)))
        out.append((self.channels[2 * n + 1], self._edges(ns, p)))
        out.append((self.channels[2 * n + 2], self._errors(p)))
        return out

    def _marker(self, ns: int, name: str, key: int, pairs: NDArray[np.int64], p: FloatArray,
                colour: tuple[float, float, float, float], width: float) -> Any:
        T = self.T
        points = [self._point(p[int(i)]) for pair in pairs for i in pair]
        origin = T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0)
        unit = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
        identity = T["geometry_msgs/msg/Pose"](position=origin, orientation=unit)
        marker: Any = T["visualization_msgs/msg/Marker"]
        return marker(
            header=self._header(ns), ns=name, id=key, type=marker.LINE_LIST, action=marker.ADD, pose=identity,
            scale=T["geometry_msgs/msg/Vector3"](x=width, y=0.0, z=0.0),
            color=T["std_msgs/msg/ColorRGBA"](r=colour[0], g=colour[1], b=colour[2], a=colour[3]),
            lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False, points=points,
            colors=[], texture_resource="",
            texture=T["sensor_msgs/msg/CompressedImage"](header=self._header(ns), format="",
                                                         data=np.zeros(0, dtype=np.uint8)),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8)),
            mesh_use_embedded_materials=False)

    def _edges(self, ns: int, p: FloatArray) -> Any:
        markers = [self._marker(ns, "distance", 0, self.model.edges, p, DISTANCE_COLOUR, DISTANCE_WIDTH)]
        if len(self.model.orient_edges):
            markers.append(self._marker(ns, "orientation", 1, self.model.orient_edges, p, ORIENTATION_COLOUR,
                                        ORIENTATION_WIDTH))
        return self.T[MARKERS](markers=markers)

    def _errors(self, p: FloatArray) -> Any:
        from formation.metrics import distance_errors

        T, m = self.T, len(self.model.edges)
        layout = T["std_msgs/msg/MultiArrayLayout"](
            dim=[T["std_msgs/msg/MultiArrayDimension"](label=self.label, size=m, stride=m)], data_offset=0)
        return T[ERRORS](layout=layout, data=np.asarray(distance_errors(self.model, p), dtype=np.float64))

    def clock(self, t: float) -> Any:
        ns = stamp_ns(t)
        return self.T[CLOCK](clock=self.time_cls(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000))
