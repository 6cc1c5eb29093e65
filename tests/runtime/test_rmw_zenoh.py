"""rmw_zenoh's wire as serve writes and reads it, against the test client's own implementation of it."""

from __future__ import annotations

from edge_pred.runtime.autoware.rmw_zenoh import (
    Attachment,
    NodeName,
    check_sample_key,
    decode_attachment,
    qos_key,
    topic_key,
)
from edge_pred.runtime.autoware.types import TRACKED_OBJECTS
from tests.runtime import ros2_client

TOPIC = "/perception/object_recognition/tracking/objects"


def test_topic_keys_and_tokens_are_the_clients():
    assert topic_key(3, TOPIC, TRACKED_OBJECTS) == ros2_client.topic_key(3, TOPIC, TRACKED_OBJECTS)
    node = NodeName(3, "abcdef0123456789", 0, "/", "edge_pred")
    assert node.token() == ros2_client.liveliness_key(3, "abcdef0123456789", 0, 0, "NN", "edge_pred")
    assert node.endpoint_token(1, "MS", TOPIC, TRACKED_OBJECTS, 1) == ros2_client.liveliness_key(
        3, "abcdef0123456789", 0, 1, "MS", "edge_pred", TOPIC, TRACKED_OBJECTS)
    assert qos_key(42) == "::,:,:,:,," and qos_key(7) == "::,7:,:,:,,"  # as in a Jazzy talker's token


def test_attachments_of_either_layout_and_any_gid_length_are_read():
    assert decode_attachment(ros2_client.attachment(5, 123, bytes(16))) == Attachment(5, 123, bytes(16))
    assert decode_attachment(Attachment(9, 1, bytes(range(24))).encode()) == Attachment(9, 1, bytes(range(24)))  # Humble: 24
    labelled = b"\x0fsequence_number\x08" + bytes(8) + b"\x10source_timestamp\x08" + bytes(8) + b"\x0asource_gid\x10" + bytes(16)
    assert decode_attachment(labelled) == Attachment(-1, -1, b"")
    assert decode_attachment(None) is None and decode_attachment(b"") is None and decode_attachment(b"\x01\x02") is None


def test_a_sample_of_another_type_or_hash_is_refused_with_the_reason_and_humbles_placeholder_is_taken():
    key = topic_key(0, TOPIC, TRACKED_OBJECTS)
    assert check_sample_key(key, 0, TOPIC, TRACKED_OBJECTS) is None
    assert check_sample_key(key.rpartition("/")[0] + "/TypeHashNotSupported", 0, TOPIC, TRACKED_OBJECTS) is None
    assert "is not autoware_perception_msgs/msg/TrackedObjects's RIHS01_" in check_sample_key(
        key.rpartition("/")[0] + "/RIHS01_" + "0" * 64, 0, TOPIC, TRACKED_OBJECTS)
    other = f"0/{TOPIC.strip('/')}/std_msgs::msg::dds_::String_/RIHS01_x"
    assert "type std_msgs::msg::dds_::String_ is not autoware_perception_msgs::msg::dds_::TrackedObjects_" in check_sample_key(
        other, 0, TOPIC, TRACKED_OBJECTS)
