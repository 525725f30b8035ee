"""rmw_zenoh's wire format, as ros2/rmw_zenoh ``docs/design.md`` describes it (no I/O).

* **Data key** of a topic: ``<domain>/<fully qualified name without its leading />/<DDS type
  name>/<type hash>``, e.g. ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...``.
* **Liveliness tokens** (the ROS graph), under the hermetic prefix ``@ros2_lv``: a node
  ``@ros2_lv/<domain>/<session id>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>``, a
  publisher ``@ros2_lv/<domain>/<session id>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node>/
  <topic>/<type>/<hash>/<qos>``, each name *mangled* (every ``/`` becomes ``%``; an empty one
  is ``%``).
* **QoS** in a token: relative to rmw_zenoh's default profile (reliable, volatile, keep-last,
  depth 42, no deadline/lifespan, automatic liveliness): each field is empty when it equals the
  default, ``reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,lifespan_ns:
  liveliness,lease_s,lease_ns`` (rmw_zenoh's ``qos_to_keyexpr``); reliable, volatile, keep-last 10
  reads ``::,10:,:,:,,``.
* **Attachment** of every sample (mandatory: a subscriber drops a sample without one): 33 bytes,
  the sequence number (int64 LE), the source time (int64 LE, ns since the Unix epoch), the GID
  length (one byte, 16) and the publisher's GID (16 bytes).
* **Payload**: CDR, little-endian, with the 4-byte encapsulation header ``00 01 00 00``.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass

#: The hermetic prefix of every rmw_zenoh liveliness token.
ADMIN_SPACE = "@ros2_lv"
#: Largest ROS_DOMAIN_ID rmw_zenoh accepts (the DDS range 0-232).
MAX_DOMAIN_ID = 232
#: rmw_zenoh's default history depth (a QoS depth equal to it is left out of a token).
DEFAULT_DEPTH = 42
#: Bytes of an attachment: int64 sequence number, int64 source time (ns), GID length, 16-byte GID.
ATTACHMENT_SIZE = 33
GID_SIZE = 16
#: CDR little-endian encapsulation header that starts every payload.
CDR_HEADER = b"\x00\x01\x00\x00"

_ATTACHMENT = struct.Struct("<qqB")
_NAME_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def check_domain(domain: int, flag: str = "--domain") -> int:
    """``domain`` if it is a valid ROS_DOMAIN_ID (0-232), else a usage error naming ``flag``."""
    from formation.errors import UsageError

    if not 0 <= domain <= MAX_DOMAIN_ID:
        raise UsageError(f"{flag}: expected a ROS domain id from 0 to {MAX_DOMAIN_ID}, got {domain}")
    return domain


def check_name(name: str, flag: str) -> str:
    """``name`` if it is an absolute ROS 2 name (``/a/b_c``: tokens of letters, digits and ``_``,
    none starting with a digit, no ``__``, no trailing ``/``), else a usage error naming ``flag``."""
    from formation.errors import UsageError

    tokens = name[1:].split("/") if name.startswith("/") else []
    if not tokens or not all(_NAME_TOKEN.match(t) and "__" not in t for t in tokens):
        raise UsageError(f"{flag}: expected an absolute ROS 2 name such as /formation (tokens of letters, digits "
                         f"and _, none starting with a digit), got {name!r}")
    return name


def dds_type_name(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the type name as DDS and rmw_zenoh spell it)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A name in a liveliness token: every ``/`` becomes ``%``; an empty name is ``%``."""
    return name.replace("/", "%") if name else "%"


def data_key(domain: int, topic: str, msgtype: str, type_hash: str) -> str:
    """The key expression the samples of ``topic`` (absolute, e.g. ``/formation/agent_1/pose``) travel on."""
    return f"{domain}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


@dataclass(frozen=True)
class QoS:
    """The QoS fields a publisher announces (durations are not used here: always the defaults)."""

    reliable: bool = True
    transient_local: bool = False
    keep_all: bool = False
    depth: int = 10

    def keyexpr(self) -> str:
        """rmw_zenoh's compact form (module docstring); rmw enum values: best effort 2, transient
        local 1, keep all 2."""
        reliability = "" if self.reliable else "2"
        durability = "1" if self.transient_local else ""
        history = "2" if self.keep_all else ""
        depth = "" if self.depth == DEFAULT_DEPTH else str(self.depth)
        return f"{reliability}:{durability}:{history},{depth}:,:,:,,"


def node_token(domain: int, session_id: str, node_id: int, node: str, namespace: str = "",
               enclave: str = "") -> str:
    """The liveliness key of a node (entity kind ``NN``)."""
    return (f"{ADMIN_SPACE}/{domain}/{session_id}/{node_id}/{node_id}/NN/{mangle(enclave)}/{mangle(namespace)}/"
            f"{node}")


def entity_token(kind: str, domain: int, session_id: str, node_id: int, entity_id: int, node: str, topic: str,
                 msgtype: str, type_hash: str, qos: QoS, namespace: str = "", enclave: str = "") -> str:
    """The liveliness key of a publisher (``MP``), subscription (``MS``), service server (``SS``)
    or client (``SC``) of ``node`` on ``topic`` (absolute name)."""
    return (f"{ADMIN_SPACE}/{domain}/{session_id}/{node_id}/{entity_id}/{kind}/{mangle(enclave)}/"
            f"{mangle(namespace)}/{node}/{mangle(topic)}/{dds_type_name(msgtype)}/{type_hash}/{qos.keyexpr()}")


@dataclass(frozen=True)
class Token:
    """A liveliness token's fields (names unmangled: ``%`` back to ``/``; topic fields empty for a node)."""

    domain: int
    session_id: str
    node_id: int
    entity_id: int
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str = ""
    dds_type: str = ""
    type_hash: str = ""
    qos: str = ""


def _unmangle(field: str) -> str:
    return "" if field == "%" else field.replace("%", "/")


def parse_token(key: str) -> Token:
    """Split a liveliness key into its fields (ValueError when it is not one of rmw_zenoh's)."""
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE:
        raise ValueError(f"not an rmw_zenoh liveliness token: {key!r}")
    kind = parts[5]
    if kind == "NN" and len(parts) == 9:
        topic: list[str] = ["", "", "", ""]
    elif kind in ("MP", "MS", "SS", "SC") and len(parts) == 13:
        topic = parts[9:13]
    else:
        raise ValueError(f"liveliness token of kind {kind!r} with {len(parts)} fields: {key!r}")
    return Token(int(parts[1]), parts[2], int(parts[3]), int(parts[4]), kind, _unmangle(parts[6]),
                 _unmangle(parts[7]), parts[8], _unmangle(topic[0]), topic[1], topic[2], topic[3])


def gid_of(token_key: str) -> bytes:
    """A 16-byte GID for the entity announced by ``token_key``. rmw_zenoh hashes the token key too
    (XXH3-128); this is BLAKE2b-128 of it: unique per entity, stable across restarts."""
    return hashlib.blake2b(token_key.encode(), digest_size=GID_SIZE).digest()


def attachment(sequence: int, time_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of one sample."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(sequence, time_ns, GID_SIZE) + gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source time in ns, GID) of an attachment (ValueError when malformed)."""
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"an attachment has {ATTACHMENT_SIZE} bytes, got {len(data)}")
    sequence, time_ns, size = _ATTACHMENT.unpack_from(data)
    if size != GID_SIZE:
        raise ValueError(f"attachment GID length {size}, expected {GID_SIZE}")
    return sequence, time_ns, bytes(data[_ATTACHMENT.size:])
