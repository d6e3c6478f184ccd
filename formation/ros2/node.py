"""A ROS 2 node on a Zenoh session, as rmw_zenoh lays it out (``bus/rmw_zenoh.py``).

`RosNode` declares the node's liveliness token; its `RosPublisher` and `RosSubscriber` declare
their endpoint tokens, so ``ros2 topic list`` and ``ros2 topic echo`` (rmw_zenoh) see them, and put
or take CDR payloads on the topic keys with rmw_zenoh's attachment.

A subscriber listens on its topic with the type hash left open (``.../<type>/*``): a sample of the
right topic and type but another hash (another definition of the type) is thus received,
refused and counted (``type_hash``) instead of never arriving unnoticed. It keeps what arrives in
a bounded FIFO channel, drained by its owner (no work on Zenoh's threads); rejections are counted
by reason in ``rejected`` and logged once per reason.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import zenoh

from bus.closing import Closing
from bus.rmw_zenoh import (
    Attachment,
    dds_type_name,
    decode_attachment,
    endpoint_token,
    fully_qualified,
    gid_of,
    node_token,
    qos_key,
    topic_key,
)
from bus.session import undeclare_quietly
from formation.ros2.messages import TYPE_HASHES

log = logging.getLogger("formation.ros2")

CDR_ENCODING = "application/cdr"


class RosNode(Closing):
    """A ROS 2 node ``/<namespace>/<name>`` of ``domain_id`` on ``session``.

    Parameters
    ----------
    session : an open Zenoh session (its id names the node's tokens).
    domain_id : ROS_DOMAIN_ID, 0..232.
    namespace : the node's namespace ("" for none).
    name : the node's name (one ROS 2 name token).
    """

    def __init__(self, session: zenoh.Session, domain_id: int, namespace: str, name: str) -> None:
        self.session = session
        self.domain_id = int(domain_id)
        self.namespace = namespace
        self.name = name
        self.zid = str(session.info.zid())
        self.key = node_token(self.domain_id, self.zid, 0, namespace, name)
        self._entities = 0
        self._closing: list[Closing] = []
        self.token: zenoh.LivelinessToken | None = session.liveliness().declare_token(self.key)

    def _entity(self, kind: str, topic: str, ros_type: str, depth: int) -> tuple[str, str, str]:
        """(fully qualified topic, its key, the endpoint token key) of a new endpoint."""
        self._entities += 1
        fq = fully_qualified(self.namespace, topic)
        digest = TYPE_HASHES[ros_type]
        token = endpoint_token(self.key, 10 + self._entities, kind,  # type: ignore[arg-type]
                               fq, ros_type, digest, qos_key(depth))
        return fq, topic_key(self.domain_id, fq, ros_type, digest), token

    def publisher(self, topic: str, ros_type: str, depth: int = 10) -> RosPublisher:
        """A publisher of ``ros_type`` on ``topic`` (relative to the node's namespace unless it
        starts with ``/``), keep-last ``depth``."""
        fq, key, token = self._entity("MP", topic, ros_type, depth)
        pub = RosPublisher(self.session, fq, key, token)
        self._closing.append(pub)
        return pub

    def subscriber(self, topic: str, ros_type: str, depth: int = 10,
                   capacity: int = 256) -> RosSubscriber:
        """A subscription to ``ros_type`` on ``topic`` (see `publisher`); ``capacity``: samples
        kept until drained (the oldest are dropped beyond it)."""
        fq, key, token = self._entity("MS", topic, ros_type, depth)
        sub = RosSubscriber(self.session, fq, key, token, capacity)
        self._closing.append(sub)
        return sub

    def close(self) -> None:
        """Undeclare the endpoints and the node's token (idempotent)."""
        for c in reversed(self._closing):
            c.close()
        self._closing.clear()
        undeclare_quietly(self.token)
        self.token = None


class RosPublisher(Closing):
    """Puts CDR payloads on one topic key with rmw_zenoh's attachment (module docstring)."""

    def __init__(self, session: zenoh.Session, fq_topic: str, key: str, token_key: str) -> None:
        self.topic = fq_topic
        self.key = key
        self.gid = gid_of(token_key)
        self.seq = 0
        self.failed = 0  # puts that raised (counted; a view never stops a car)
        self._pub = session.declare_publisher(key, encoding=zenoh.Encoding(CDR_ENCODING))
        self._token = session.liveliness().declare_token(token_key)

    def put(self, payload: bytes, source_ns: int | None = None) -> None:
        """Publish ``payload`` (CDR); ``source_ns``: its source time, ns since the UNIX epoch
        (default: now). Never raises (a failure is counted in ``failed`` and logged once)."""
        self.seq += 1
        att = Attachment(self.seq, time.time_ns() if source_ns is None else source_ns, self.gid)
        try:
            self._pub.put(payload, attachment=att.encode())
        except Exception as exc:  # noqa: BLE001 - a lost session must not stop the caller
            self.failed += 1
            if self.failed == 1:
                log.warning("%s: put failed: %s", self.topic, exc)

    def close(self) -> None:
        """Undeclare the publisher and its token (idempotent)."""
        undeclare_quietly(self._pub, self._token)


@dataclass(frozen=True, slots=True)
class Received:
    """One accepted sample: its CDR payload and attachment."""

    payload: bytes
    attachment: Attachment


class RosSubscriber(Closing):
    """Receives one topic (module docstring); `drain` takes what arrived."""

    def __init__(self, session: zenoh.Session, fq_topic: str, key: str, token_key: str,
                 capacity: int) -> None:
        self.topic = fq_topic
        self.key = key
        self.prefix = key.rsplit("/", 1)[0]
        self.type_hash = key.rsplit("/", 1)[1]
        self.accepted = 0
        self.rejected: dict[str, int] = {}
        self._sub = session.declare_subscriber(f"{self.prefix}/*",
                                               zenoh.handlers.RingChannel(capacity))
        self._token = session.liveliness().declare_token(token_key)

    def reject(self, reason: str) -> None:
        """Count a refused sample by ``reason`` (the first of each reason is logged)."""
        n = self.rejected.get(reason, 0) + 1
        self.rejected[reason] = n
        if n == 1:
            log.warning("%s: refused a sample (%s); counted, the next ones silently",
                        self.topic, reason)

    def drain(self) -> list[Received]:
        """The samples that arrived since the last call with the right type hash and a valid
        attachment, oldest first; the others counted in ``rejected``. Never raises."""
        out: list[Received] = []
        while True:
            try:
                sample = self._sub.try_recv()
            except Exception:  # noqa: BLE001 - a closed session: nothing more to take
                return out
            if sample is None:
                return out
            if str(sample.key_expr).rsplit("/", 1)[-1] != self.type_hash:
                self.reject("type_hash")
                continue
            raw = sample.attachment
            att = decode_attachment(None if raw is None else raw.to_bytes())
            if isinstance(att, str):
                self.reject(att)
                continue
            self.accepted += 1
            out.append(Received(sample.payload.to_bytes(), att))

    def close(self) -> None:
        """Undeclare the subscriber and its token (idempotent)."""
        undeclare_quietly(self._sub, self._token)


__all__ = ["CDR_ENCODING", "Received", "RosNode", "RosPublisher", "RosSubscriber",
           "dds_type_name"]
