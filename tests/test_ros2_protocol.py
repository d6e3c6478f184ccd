"""rmw_zenoh's wire format (bus/rmw_zenoh.py) and the ROS 2 messages (formation/ros2/messages.py),
checked against rmw_zenoh's own design document and published values, not against this code.

The expected strings are the examples of ros2/rmw_zenoh's ``docs/design.md`` ("Topic and Service
name mapping", "Graph Cache"); the type hashes are the ones that document and rmw_zenoh users'
keys show (``std_msgs/msg/String``, ``geometry_msgs/msg/Twist``).
"""

from __future__ import annotations

import math
import struct

import pytest

from bus import rmw_zenoh as rz
from formation.ros2 import messages as m

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"


def test_topic_keys_are_the_design_documents_examples() -> None:
    assert rz.topic_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == (
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}")
    fq = rz.fully_qualified("/robot1", "chatter")
    assert fq == "/robot1/chatter"
    assert rz.topic_key(0, fq, "std_msgs/msg/String", STRING_HASH) == (
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}")
    assert rz.fully_qualified("formation", "/tf") == "/tf"  # absolute names stay


def test_graph_tokens_are_the_design_documents_examples() -> None:
    node = rz.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "", "listener")
    assert node == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    talker = rz.node_token(2, "8b20917502ee955ac4476e0266340d5c", 0, "/", "talker")
    pub = rz.endpoint_token(talker, 10, "MP", "/chatter", "std_msgs/msg/String", STRING_HASH,
                            rz.qos_key(7))
    assert pub == ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                   f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
    sub = rz.endpoint_token(node, 10, "MS", "/chatter", "std_msgs/msg/String", STRING_HASH,
                            rz.qos_key(10))
    assert sub.endswith(f"/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
                        f"{STRING_HASH}/::,10:,:,:,,")
    ns = rz.node_token(0, "1f", 0, "formation", "L")
    assert ns == "@ros2_lv/0/1f/0/0/NN/%/%formation/L"
    assert rz.qos_key(42) == "::,:,:,:,,"  # rmw_zenoh's default depth is left out


def test_attachment_is_seq_time_and_gid_little_endian() -> None:
    gid = bytes(range(16))
    raw = rz.Attachment(7, 1_700_000_000_123_456_789, gid).encode()
    expected = ((7).to_bytes(8, "little", signed=True)
                + (1_700_000_000_123_456_789).to_bytes(8, "little", signed=True)
                + bytes([16]) + gid)
    assert raw == expected and len(raw) == 33
    back = rz.decode_attachment(raw)
    assert back == rz.Attachment(7, 1_700_000_000_123_456_789, gid)
    assert rz.decode_attachment(None) == "missing"
    assert rz.decode_attachment(raw[:-1]) == "attachment_size"
    assert rz.decode_attachment(raw[:16] + bytes([15]) + gid) == "gid_length"
    with pytest.raises(ValueError):
        rz.Attachment(0, 0, b"short").encode()


def test_gid_is_stable_and_distinct_per_endpoint() -> None:
    a = rz.gid_of("@ros2_lv/0/1f/0/11/MP/%/%/L/%x/std_msgs::msg::dds_::String_/h/q")
    b = rz.gid_of("@ros2_lv/0/1f/0/12/MP/%/%/L/%x/std_msgs::msg::dds_::String_/h/q")
    assert len(a) == 16 and a != b
    assert a == rz.gid_of("@ros2_lv/0/1f/0/11/MP/%/%/L/%x/std_msgs::msg::dds_::String_/h/q")


@pytest.mark.parametrize("bad", ["", "/", "1robot", "a-b", "a//b", "a/", "a__b", "a b"])
def test_names_that_ros_refuses_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        rz.validate_ros_name(bad)


def test_type_hashes_match_the_published_ones() -> None:
    assert m.TYPE_HASHES[m.TWIST] == TWIST_HASH
    assert all(rz.type_hash_valid(h) for h in m.TYPE_HASHES.values())
    assert len(set(m.TYPE_HASHES.values())) == len(m.TYPE_HASHES)
    assert rz.dds_type_name(m.ODOMETRY) == "nav_msgs::msg::dds_::Odometry_"


def test_stamps_are_exact_nanoseconds_of_the_run_clock() -> None:
    epoch = 1_797_000_000.25
    ns = m.stamp_ns(epoch, 12.345678912)
    assert ns - 1_797_000_000_250_000_000 == 12_345_678_912
    assert m.stamp_ns(epoch, 0.0) == 1_797_000_000_250_000_000


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.9, math.pi - 1e-9])
def test_yaw_survives_the_quaternion(yaw: float) -> None:
    q = m.yaw_quaternion(yaw)
    assert math.isclose(sum(c * c for c in q), 1.0)
    assert math.isclose(m.quaternion_yaw(*q), yaw, abs_tol=1e-12)


def test_odometry_round_trip_and_fields() -> None:
    raw = m.encode_odometry(1_700_000_001_500_000_000, "map", "F1/base_link", 1.5, -2.25, 0.7,
                            0.4, -0.1)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little endian, as rmw_zenoh sends
    od = m.decode_odometry(raw)
    assert not isinstance(od, str)
    assert (od.stamp_ns, od.frame, od.child) == (1_700_000_001_500_000_000, "map",
                                                 "F1/base_link")
    assert (od.x_m, od.y_m, od.v_mps, od.w_radps) == (1.5, -2.25, 0.4, -0.1)
    assert math.isclose(od.yaw_rad, 0.7, abs_tol=1e-12)
    assert m.decode_twist(m.encode_twist(0.25, -0.5)) == (0.25, -0.5)


def test_hostile_payloads_are_refused_never_raised() -> None:
    good = m.encode_odometry(0, "map", "c", 0.0, 0.0, 0.0, 0.0, 0.0)
    assert m.decode_odometry(good[: len(good) // 2]) == "malformed_cdr"  # truncated
    assert m.decode_odometry(good + b"\x00" * 16) == "malformed_cdr"  # trailing junk
    assert m.decode_odometry(b"\x07\x07" + good[2:]) == "malformed_cdr"  # bad encapsulation
    assert m.decode_odometry(b"") == "malformed_cdr"
    assert m.decode_odometry(m.encode_twist(1.0, 0.0)) == "malformed_cdr"  # another type
    nan = m.encode_odometry(0, "map", "c", math.nan, 0.0, 0.0, 0.0, 0.0)
    assert m.decode_odometry(nan) == "non_finite"
    inf_twist = m.encode_odometry(0, "map", "c", 0.0, 0.0, 0.0, math.inf, 0.0)
    assert m.decode_odometry(inf_twist) == "non_finite"
    assert m.decode_twist(m.encode_twist(math.nan, 0.0)) == "non_finite"
    # a length prefix claiming far more than the payload holds (the frame_id string)
    forged = good[:12] + struct.pack("<I", 1 << 30) + good[16:]
    assert m.decode_odometry(forged) == "malformed_cdr"
