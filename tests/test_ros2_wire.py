"""rmw_zenoh's wire format (``ros2/rmw.py``) against the examples of its own design document.

Fixtures: the examples of ros2/rmw_zenoh ``docs/design.md`` (rolling), sections "Topic and Service
name mapping to Zenoh key expressions" (the data keys, from the ``demo_nodes_cpp`` package) and
"Graph Cache" (the liveliness tokens of the ``listener``/``talker`` nodes and the ``add_two_ints``
service), copied verbatim. The attachment layout is that document's "Publishers" section; its
bytes are checked against Zenoh's own serializer (``zenoh.ext.z_serialize``), which rmw_zenoh's
C++ side uses to write it.
"""

from __future__ import annotations

import pytest

from ros2 import rmw

# docs/design.md, "Topic and Service name mapping to Zenoh key expressions"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
KEY_CHATTER = f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
KEY_CHATTER_NS = f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
KEY_ADD_TWO_INTS = f"2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS_HASH}"

# docs/design.md, "Graph Cache": examples using the demo_nodes_cpp package
TOKEN_LISTENER = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
TOKEN_LISTENER_SUB = ("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
                      f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,")
TOKEN_TALKER_PUB = ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
TOKEN_SERVER = ("@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
                f"example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS_HASH}/::,10:,:,:,,")
TOKEN_CLIENT = ("@ros2_lv/2/e1dc8d1b45ae8717fce78689cc655685/0/10/SC/%/%/add_two_ints_client/%add_two_ints/"
                f"example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS_HASH}/::,10:,:,:,,")


def test_the_type_hash_of_the_typestore_is_the_design_docs() -> None:
    from ros2.messages import type_hash

    assert type_hash("std_msgs/msg/String") == STRING_HASH


def test_data_keys_are_the_design_docs() -> None:
    assert rmw.data_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == KEY_CHATTER
    assert rmw.data_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == KEY_CHATTER_NS
    assert rmw.data_key(2, "/add_two_ints", "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS_HASH) == KEY_ADD_TWO_INTS


def test_tokens_are_built_as_in_the_design_doc() -> None:
    assert rmw.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == TOKEN_LISTENER
    assert rmw.entity_token("MS", 2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, "listener", "/chatter",
                            "std_msgs/msg/String", STRING_HASH, rmw.QoS(depth=10)) == TOKEN_LISTENER_SUB
    assert rmw.entity_token("MP", 2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "talker", "/chatter",
                            "std_msgs/msg/String", STRING_HASH, rmw.QoS(depth=7)) == TOKEN_TALKER_PUB
    assert rmw.entity_token("SS", 2, "f9980ee0495eaafb3e38f0d19e2eae12", 0, 10, "add_two_ints_server",
                            "/add_two_ints", "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS_HASH,
                            rmw.QoS(depth=10)) == TOKEN_SERVER


@pytest.mark.parametrize(("key", "kind", "node", "topic"), [
    (TOKEN_LISTENER, "NN", "listener", ""),
    (TOKEN_LISTENER_SUB, "MS", "listener", "/chatter"),
    (TOKEN_TALKER_PUB, "MP", "talker", "/chatter"),
    (TOKEN_SERVER, "SS", "add_two_ints_server", "/add_two_ints"),
    (TOKEN_CLIENT, "SC", "add_two_ints_client", "/add_two_ints"),
])
def test_the_design_docs_tokens_parse(key: str, kind: str, node: str, topic: str) -> None:
    token = rmw.parse_token(key)
    assert (token.domain, token.kind, token.node, token.topic) == (2, kind, node, topic)
    assert (token.enclave, token.namespace) == ("", "")
    assert len(token.session_id) == 32
    int(token.session_id, 16)
    if kind != "NN":
        assert token.dds_type.endswith("_")
        assert token.type_hash in (STRING_HASH, ADD_TWO_INTS_HASH)
        assert token.qos in ("::,10:,:,:,,", "::,7:,:,:,,")
        assert token.entity_id == 10


@pytest.mark.parametrize("key", ["@ros2_lv/2/x/0/0/NN/%/%", "ros2_lv/2/x/0/0/NN/%/%/listener",
                                 TOKEN_TALKER_PUB.rsplit("/", 1)[0], "@ros2_lv/2/x/0/0/XX/%/%/listener"])
def test_malformed_tokens_are_refused(key: str) -> None:
    with pytest.raises(ValueError, match="token"):
        rmw.parse_token(key)


def test_qos_fields_relative_to_rmw_zenohs_defaults() -> None:
    assert rmw.QoS(depth=10).keyexpr() == "::,10:,:,:,,"
    assert rmw.QoS(depth=42).keyexpr() == "::,:,:,:,,"  # (the default depth is left out)
    assert rmw.QoS(reliable=False, transient_local=True, depth=1).keyexpr() == "2:1:,1:,:,:,,"


def test_names_are_mangled_and_checked() -> None:
    from formation.errors import UsageError

    assert rmw.mangle("/formation/agent_1/pose") == "%formation%agent_1%pose"
    assert rmw.mangle("") == "%"
    assert rmw.dds_type_name("geometry_msgs/msg/PoseStamped") == "geometry_msgs::msg::dds_::PoseStamped_"
    assert rmw.check_name("/formation", "--prefix") == "/formation"
    for bad in ("formation", "/", "/a//b", "/a/", "/9a", "/a b", "/a__b"):
        with pytest.raises(UsageError, match="--prefix"):
            rmw.check_name(bad, "--prefix")
    for domain in (0, 232):
        assert rmw.check_domain(domain) == domain
    for domain in (-1, 233):
        with pytest.raises(UsageError, match="--domain"):
            rmw.check_domain(domain)


def test_the_attachment_is_zenohs_serialization_of_its_three_fields() -> None:
    from zenoh.ext import Int64, z_serialize

    gid = bytes(range(16))
    data = rmw.attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(data) == rmw.ATTACHMENT_SIZE == 33
    assert data == z_serialize((Int64(7), Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert rmw.parse_attachment(data) == (7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError, match="33 bytes"):
        rmw.parse_attachment(data[:-1])


def test_cdr_payloads_start_with_the_little_endian_encapsulation_header() -> None:
    from ros2.messages import serialize, typestore

    msg = typestore().types["std_msgs/msg/String"](data="hello")
    data = serialize(msg, "std_msgs/msg/String")
    assert data[:4] == rmw.CDR_HEADER == b"\x00\x01\x00\x00"
    assert data[4:8] == (6).to_bytes(4, "little")  # the string's length, NUL included


def test_the_bridges_types_hash_the_same_in_jazzy_and_kilted() -> None:
    """A Kilted host (rmw_zenoh Tier 1) matches the keys the bridge builds from the Jazzy typestore."""
    from rosbags.typesys import Stores, get_typestore

    from ros2.messages import CLOCK, ERRORS, MARKERS, POSE, TF, TWIST, type_hash

    kilted = get_typestore(Stores.ROS2_KILTED)
    for msgtype in (POSE, TWIST, TF, MARKERS, ERRORS, CLOCK):
        assert type_hash(msgtype) == kilted.hash_rihs01(msgtype), msgtype
