"""A ROS 2 node's publisher and subscription over a zenoh session, as rmw_zenoh makes them (`rmw_zenoh`):
serve's and sim's side of the Autoware interface. Payloads are CDR bytes; what they hold is `messages`."""

from __future__ import annotations

import time
from collections.abc import Callable

from edge_pred.runtime.autoware.rmw_zenoh import (
    NODE,
    PUBLISHER,
    SUBSCRIPTION,
    Attachment,
    NodeName,
    check_sample_key,
    decode_attachment,
    gid_of,
    topic_key,
    topic_key_any_type,
)

NO_ATTACHMENT = "no rmw_zenoh attachment (sequence number, source timestamp, GID): rmw_zenoh drops such samples too"


class RosNode:
    """A node's liveliness token; its endpoints get the ids after it (as rmw_zenoh numbers a context's entities)."""

    def __init__(self, session, domain_id: int, namespace: str, name: str) -> None:
        self.session = session
        self.name = NodeName(domain_id, str(session.zid()), 0, namespace, name)
        self.token = session.liveliness().declare_token(self.name.token(kind=NODE))
        self._next_id = 1
        self.endpoints: list = []

    def entity_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def publisher(self, topic: str, type_name: str, depth: int) -> RosPublisher:
        endpoint = RosPublisher(self, topic, type_name, depth)
        self.endpoints.append(endpoint)
        return endpoint

    def subscription(self, topic: str, type_name: str, depth: int, on_sample: Callable[[object, str | None], None]) -> RosSubscription:
        endpoint = RosSubscription(self, topic, type_name, depth, on_sample)
        self.endpoints.append(endpoint)
        return endpoint

    def undeclare(self) -> None:
        for endpoint in self.endpoints:
            endpoint.undeclare()
        self.token.undeclare()


class RosPublisher:
    """Samples on the topic's key, each with an attachment (its sequence number from 1, the send time, the
    publisher's GID); a liveliness token for the graph tools."""

    def __init__(self, node: RosNode, topic: str, type_name: str, depth: int) -> None:
        self.key = topic_key(node.name.domain_id, topic, type_name)
        self.token_key = node.name.endpoint_token(node.entity_id(), PUBLISHER, topic, type_name, depth)
        self.gid = gid_of(self.token_key)
        self.publisher = node.session.declare_publisher(self.key)
        self.token = node.session.liveliness().declare_token(self.token_key)
        self.sequence = 0

    @property
    def matching_status(self):
        return self.publisher.matching_status

    def put(self, payload: bytes) -> None:
        self.sequence += 1
        self.publisher.put(payload, attachment=Attachment(self.sequence, time.time_ns(), self.gid).encode())

    def undeclare(self) -> None:
        self.token.undeclare()
        self.publisher.undeclare()


class RosSubscription:
    """Samples of any type on the topic: on_sample(payload, None) for the topic's type and hash with an
    attachment, on_sample(payload, reason) for the others (another type, another hash, no attachment), so
    that those are counted rather than never seen."""

    def __init__(self, node: RosNode, topic: str, type_name: str, depth: int,
                 on_sample: Callable[[object, str | None], None]) -> None:
        self.domain_id, self.topic, self.type_name, self.on_sample = node.name.domain_id, topic, type_name, on_sample
        self.token_key = node.name.endpoint_token(node.entity_id(), SUBSCRIPTION, topic, type_name, depth)
        self.subscriber = node.session.declare_subscriber(topic_key_any_type(self.domain_id, topic), self._receive)
        self.token = node.session.liveliness().declare_token(self.token_key)

    def _receive(self, sample) -> None:
        reason = check_sample_key(str(sample.key_expr), self.domain_id, self.topic, self.type_name)
        if reason is None:
            attachment = sample.attachment
            if decode_attachment(attachment.to_bytes() if attachment is not None else None) is None:
                reason = NO_ATTACHMENT
        self.on_sample(sample.payload, reason)

    def undeclare(self) -> None:
        self.token.undeclare()
        self.subscriber.undeclare()
