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
        self.turns = bool(robot.turns)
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
    """Builds the messages of one instant of ``model``'s formation (module docstring).

    What does not change from one instant to the next (the constant frames' quaternions, the
    markers' pose, scale and colour, the errors' layout) is built once and shared by the messages
    of every instant, and the instant's one header by all its messages: the serializer only reads
    them."""

    def __init__(self, model: FormationModel, prefix: str = DEFAULT_PREFIX) -> None:
        self.model = model
        self.ids = [int(i) for i in model.ids]
        self.d = model.d
        self.view = RobotView(model)
        self.channels = channels(model, prefix)
        self.frame_ids = [agent_frame_id(i) for i in self.ids]
        T = typestore().types
        self.T = T
        self.header_cls, self.time_cls = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
        self.point_cls, self.vector_cls = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Vector3"]
        self.quaternion_cls = T["geometry_msgs/msg/Quaternion"]
        self.zero = self.vector_cls(x=0.0, y=0.0, z=0.0)
        self.constant_frames: list[Any] | None = None
        if not self.view.turns:  # the frames (and, without a heading, the pose orientations) never change
            self.constant_frames = [self._quaternion(quaternion(f)) for f in self.view.frames(None)]
        self.edge_rows = [int(i) for pair in model.edges for i in pair]
        self.orient_rows = [int(i) for pair in model.orient_edges for i in pair]
        label = "edges: " + " ".join(f"{self.ids[int(a)]}-{self.ids[int(b)]}" for a, b in model.edges)
        m = len(model.edges)
        self.layout = T["std_msgs/msg/MultiArrayLayout"](
            dim=[T["std_msgs/msg/MultiArrayDimension"](label=label, size=m, stride=m)], data_offset=0)
        self.edge_pairs = np.asarray(model.edges, dtype=np.int64).reshape(-1, 2)
        self.distances = np.asarray(model.distances, dtype=np.float64)
        self.marker_parts = {name: self._marker_parts(colour, width) for name, colour, width in
                             (("distance", DISTANCE_COLOUR, DISTANCE_WIDTH),
                              ("orientation", ORIENTATION_COLOUR, ORIENTATION_WIDTH))}

    def _marker_parts(self, colour: tuple[float, float, float, float], width: float) -> dict[str, Any]:
        T = self.T
        empty = np.zeros(0, dtype=np.uint8)
        unit = self.quaternion_cls(x=0.0, y=0.0, z=0.0, w=1.0)
        return {
            "pose": T["geometry_msgs/msg/Pose"](position=self.point_cls(x=0.0, y=0.0, z=0.0), orientation=unit),
            "scale": self.vector_cls(x=width, y=0.0, z=0.0),
            "color": T["std_msgs/msg/ColorRGBA"](r=colour[0], g=colour[1], b=colour[2], a=colour[3]),
            "lifetime": T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
            "texture": T["sensor_msgs/msg/CompressedImage"](header=self._header(0), format="", data=empty),
            "mesh_file": T["visualization_msgs/msg/MeshFile"](filename="", data=empty),
        }

    def _header(self, ns: int) -> Any:
        return self.header_cls(stamp=self.time_cls(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
                               frame_id=WORLD_FRAME)

    def _point(self, p: list[float]) -> Any:
        return self.point_cls(x=p[0], y=p[1], z=p[2] if self.d == 3 else 0.0)

    def _vector(self, v: list[float]) -> Any:
        return self.vector_cls(x=v[0], y=v[1], z=v[2] if self.d == 3 else 0.0)

    def _quaternion(self, q: tuple[float, float, float, float]) -> Any:
        return self.quaternion_cls(x=q[0], y=q[1], z=q[2], w=q[3])

    def messages(self, t: float, p: FloatArray, state: FloatArray | None = None,
                 velocity: FloatArray | None = None, wanted: set[str] | None = None) -> list[tuple[Channel, Any]]:
        """The messages at simulated time ``t`` (s) with positions ``p`` (n, d) m, the robot's state
        beyond position ``state`` (n, S) and the world velocity applied from now to the next
        instant ``velocity`` (n, d) m/s (None: no ``cmd`` messages, e.g. at the last instant);
        only those of the topics in ``wanted`` (None: all)."""
        T, n, ch = self.T, len(self.ids), self.channels

        def want(c: Channel) -> bool:
            return wanted is None or c.topic in wanted

        header = self._header(stamp_ns(t))
        rows: list[list[float]] = np.asarray(p, dtype=np.float64).tolist()
        out: list[tuple[Channel, Any]] = []
        poses = [r for r in range(n) if want(ch[r])]
        if poses or want(ch[2 * n]):
            if self.constant_frames is not None:
                rotations = self.constant_frames
            else:
                rotations = [self._quaternion(quaternion(f)) for f in self.view.frames(state)]
        if poses:
            if self.constant_frames is not None and not (self.view.has_heading and state is not None):
                orientations = rotations
            else:
                orientations = [self._quaternion(q) for q in self.view.orientations(state, self.view.frames(state))]
            pose_cls, stamped = T["geometry_msgs/msg/Pose"], T[POSE]
            out += [(ch[r], stamped(header=header, pose=pose_cls(position=self._point(rows[r]),
                                                                 orientation=orientations[r])))
                    for r in poses]
        cmds = [r for r in range(n) if want(ch[n + r])] if velocity is not None else []
        if cmds:
            twist_cls, stamped = T["geometry_msgs/msg/Twist"], T[TWIST]
            speeds: list[list[float]] = np.asarray(velocity, dtype=np.float64).tolist()
            out += [(ch[n + r], stamped(header=header, twist=twist_cls(linear=self._vector(speeds[r]),
                                                                       angular=self.zero)))
                    for r in cmds]
        if want(ch[2 * n]):
            transform_cls, tf_cls = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/TransformStamped"]
            transforms = [tf_cls(header=header, child_frame_id=self.frame_ids[r],
                                 transform=transform_cls(translation=self._vector(rows[r]), rotation=rotations[r]))
                          for r in range(n)]
            out.append((ch[2 * n], T[TF](transforms=transforms)))
        if want(ch[2 * n + 1]):
            out.append((ch[2 * n + 1], self._edges(header, rows)))
        if want(ch[2 * n + 2]):
            out.append((ch[2 * n + 2], self._errors(p)))
        return out

    def _marker(self, header: Any, name: str, key: int, ends: list[int], rows: list[list[float]]) -> Any:
        marker: Any = self.T["visualization_msgs/msg/Marker"]
        return marker(header=header, ns=name, id=key, type=marker.LINE_LIST, action=marker.ADD, frame_locked=False,
                      points=[self._point(rows[i]) for i in ends], colors=[], texture_resource="",
                      uv_coordinates=[], text="", mesh_resource="", mesh_use_embedded_materials=False,
                      **self.marker_parts[name])

    def _edges(self, header: Any, rows: list[list[float]]) -> Any:
        markers = [self._marker(header, "distance", 0, self.edge_rows, rows)]
        if self.orient_rows:
            markers.append(self._marker(header, "orientation", 1, self.orient_rows, rows))
        return self.T[MARKERS](markers=markers)

    def _errors(self, p: FloatArray) -> Any:
        """``|p_j - p_i| - d_ij`` (m) per edge, the definition of :func:`formation.metrics.distance_errors`."""
        z = p[self.edge_pairs[:, 1]] - p[self.edge_pairs[:, 0]]
        return self.T[ERRORS](layout=self.layout, data=np.sqrt((z * z).sum(axis=1)) - self.distances)

    def clock(self, t: float) -> Any:
        ns = stamp_ns(t)
        return self.T[CLOCK](clock=self.time_cls(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000))
