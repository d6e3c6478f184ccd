"""rmw_zenoh's wire protocol: topic keys, sample attachments, graph tokens, ROS names.

Only this module knows how ``rmw_zenoh_cpp`` (ROS 2's Zenoh middleware, tier 1 since Kilted) lays
a ROS 2 graph onto Zenoh, as its design document (``docs/design.md`` of ros2/rmw_zenoh) states:

- a topic is the key expression ``<domain_id>/<fully qualified name>/<type name>/<type hash>``,
  the name without its leading slash, the type in its DDS spelling
  (``geometry_msgs::msg::dds_::Twist_``), the hash REP-2016's ``RIHS01_<64 hex>``, e.g.
  ``0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45...8d2a``;
- the payload is CDR (``formation/ros2/messages.py`` encodes it with rosbags);
- every sample carries an attachment of 8 + 8 + 1 + 16 bytes: the sequence number (int64,
  little-endian), the source timestamp (int64 ns since the UNIX epoch, little-endian), the length
  of the publisher's GID (1 byte, 16) and the GID;
- the graph is discovered from liveliness tokens in the hermetic namespace ``@ros2_lv``, one per
  node (kind ``NN``)::

      @ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node_name>

  and one per endpoint (``MP`` publisher, ``MS`` subscription), which append the topic::

      .../<node_id>/<entity_id>/MP/<enclave>/<namespace>/<node_name>/<topic>/<type>/<hash>/<qos>

  where a *mangled* name has every ``/`` replaced by ``%`` (an empty namespace or enclave is
  ``%``), ``<zid>`` is the Zenoh session id and ``<qos>`` the compact QoS string of rmw_zenoh's
  ``qos_to_keyexpr``: reliability, durability, ``history,depth``, deadline ``s,ns``, lifespan
  ``s,ns`` and liveliness ``kind,s,ns``, separated by ``:``, each left empty when it equals
  rmw_zenoh's default (reliable, volatile, keep-last 42, infinite durations, automatic).

A GID is 16 bytes that name one endpoint: rmw_zenoh hashes the endpoint's token key into them, and
so does :func:`gid_of` (its first 16 bytes of SHA-256; any stable, distinct 16 bytes will do for
a subscriber, which only compares them).

Decoding never raises: :func:`decode_attachment` returns an `Attachment` or the reason it was
refused, so a hostile sample is counted, never raised into a control loop.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass
from typing import Literal

__all__ = [
    "ADMIN_SPACE", "ATTACHMENT_BYTES", "GID_BYTES", "Attachment", "EndpointKind", "QOS_DEFAULT",
    "decode_attachment", "dds_type_name", "endpoint_token", "fully_qualified", "gid_of",
    "mangle", "node_token", "qos_key", "topic_key", "type_hash_valid", "validate_ros_name",
]

ADMIN_SPACE = "@ros2_lv"
GID_BYTES = 16
ATTACHMENT_BYTES = 8 + 8 + 1 + GID_BYTES
_ATTACHMENT = struct.Struct("<qqB")
RMW_DEFAULT_DEPTH = 42  # rmw_zenoh's default history depth (omitted from a QoS string)
EndpointKind = Literal["MP", "MS"]

_TOKEN_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
_TYPE_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*/msg/[A-Z][A-Za-z0-9]*")
_HASH_RE = re.compile(r"RIHS01_[0-9a-f]{64}")


def validate_ros_name(value: str, what: str = "name") -> str:
    """``value`` if it is a ROS 2 name of one or more tokens separated by ``/`` (a token is a
    letter followed by letters, digits and ``_``; no empty token, no trailing ``/``); a leading
    ``/`` is allowed. Else ValueError naming ``what``."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a str, got {type(value).__name__}")
    body = value[1:] if value.startswith("/") else value
    if not body or any(_TOKEN_RE.fullmatch(t) is None or "__" in t for t in body.split("/")):
        raise ValueError(f"{what} {value!r} is not a ROS 2 name: tokens of a letter then "
                         f"letters, digits or '_' (no '__'), separated by '/'")
    return value


def fully_qualified(namespace: str, name: str) -> str:
    """The fully qualified name ``/<namespace>/<name>`` (``namespace`` "" or "/" for none); a
    ``name`` starting with ``/`` is absolute and kept as it is."""
    validate_ros_name(name, "name")
    if name.startswith("/"):
        return name
    ns = namespace.strip("/")
    if ns:
        validate_ros_name(ns, "namespace")
    return f"/{ns}/{name}" if ns else f"/{name}"


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the type name in keys and tokens)."""
    if _TYPE_RE.fullmatch(ros_type) is None:
        raise ValueError(f"{ros_type!r} is not a ROS 2 message type 'pkg/msg/Name'")
    pkg, _, name = ros_type.split("/")
    return f"{pkg}::msg::dds_::{name}_"


def type_hash_valid(type_hash: str) -> bool:
    """True for a REP-2016 type hash ``RIHS01_<64 lowercase hex digits>``."""
    return _HASH_RE.fullmatch(type_hash) is not None


def topic_key(domain_id: int, fq_name: str, ros_type: str, type_hash: str) -> str:
    """The key expression of a topic (module docstring)."""
    _check_domain(domain_id)
    validate_ros_name(fq_name, "topic")
    if not type_hash_valid(type_hash):
        raise ValueError(f"{type_hash!r} is not a RIHS01 type hash")
    return f"{domain_id}/{fq_name.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def mangle(name: str) -> str:
    """A name with every ``/`` replaced by ``%`` (``""`` and ``"/"`` become ``%``)."""
    return name.replace("/", "%") if name and name != "/" else "%"


def qos_key(depth: int = 10) -> str:
    """rmw_zenoh's QoS string of a reliable, volatile, keep-last ``depth`` endpoint with
    infinite deadline and lifespan and automatic liveliness (rmw_zenoh's defaults but the
    depth): ``::,10:,:,:,,`` for depth 10."""
    if not (isinstance(depth, int) and depth >= 1):
        raise ValueError(f"depth must be an int >= 1, got {depth!r}")
    d = "" if depth == RMW_DEFAULT_DEPTH else str(depth)
    return f"::,{d}:,:,:,,"


QOS_DEFAULT = qos_key(10)
"""ROS 2's default profile (reliable, volatile, keep last 10), as the token spells it."""


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node_name: str,
               enclave: str = "/") -> str:
    """The liveliness key of a node (module docstring)."""
    _check_domain(domain_id)
    _check_zid(zid)
    validate_ros_name(node_name, "node name")
    if "/" in node_name:
        raise ValueError(f"node name {node_name!r} must be one token")
    ns = "/" + namespace.strip("/") if namespace.strip("/") else "/"
    if ns != "/":
        validate_ros_name(ns, "namespace")
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{int(node_id)}/{int(node_id)}/NN/"
            f"{mangle(enclave)}/{mangle(ns)}/{node_name}")


def endpoint_token(node_key: str, entity_id: int, kind: EndpointKind, fq_topic: str,
                   ros_type: str, type_hash: str, qos: str = QOS_DEFAULT) -> str:
    """The liveliness key of a publisher (``MP``) or subscription (``MS``) of the node whose
    token is ``node_key`` (:func:`node_token`)."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"kind must be 'MP' or 'MS', got {kind!r}")
    parts = node_key.split("/")
    if len(parts) != 9 or parts[0] != ADMIN_SPACE or parts[5] != "NN":
        raise ValueError(f"{node_key!r} is not a node token")
    validate_ros_name(fq_topic, "topic")
    if not fq_topic.startswith("/"):
        raise ValueError(f"topic {fq_topic!r} must be fully qualified (start with '/')")
    if not type_hash_valid(type_hash):
        raise ValueError(f"{type_hash!r} is not a RIHS01 type hash")
    parts[4], parts[5] = str(int(entity_id)), kind
    return "/".join([*parts, mangle(fq_topic), dds_type_name(ros_type), type_hash, qos])


def gid_of(token_key: str) -> bytes:
    """The 16-byte GID of the endpoint whose liveliness key is ``token_key``."""
    return hashlib.sha256(token_key.encode()).digest()[:GID_BYTES]


@dataclass(frozen=True, slots=True)
class Attachment:
    """The attachment of one sample.

    Attributes
    ----------
    seq : the publisher's sequence number (int64).
    source_ns : the source timestamp, ns since the UNIX epoch (int64).
    gid : the publisher's GID (16 bytes).
    """

    seq: int
    source_ns: int
    gid: bytes

    def encode(self) -> bytes:
        """The 33 bytes of the attachment (module docstring)."""
        if len(self.gid) != GID_BYTES:
            raise ValueError(f"gid must be {GID_BYTES} bytes, got {len(self.gid)}")
        return _ATTACHMENT.pack(int(self.seq), int(self.source_ns), GID_BYTES) + bytes(self.gid)


def decode_attachment(data: bytes | None) -> Attachment | str:
    """The attachment, or why it was refused (``missing``, ``attachment_size``,
    ``gid_length``); never raises."""
    if data is None:
        return "missing"
    if len(data) != ATTACHMENT_BYTES:
        return "attachment_size"
    seq, source_ns, n = _ATTACHMENT.unpack_from(data)
    if n != GID_BYTES:
        return "gid_length"
    return Attachment(seq, source_ns, bytes(data[_ATTACHMENT.size:]))


def _check_domain(domain_id: int) -> None:
    if not (isinstance(domain_id, int) and not isinstance(domain_id, bool)
            and 0 <= domain_id <= 232):
        raise ValueError(f"ROS domain id must be an int in 0..232, got {domain_id!r}")


def _check_zid(zid: str) -> None:
    if not re.fullmatch(r"[0-9a-f]{1,32}", zid):
        raise ValueError(f"{zid!r} is not a Zenoh session id (hex)")
