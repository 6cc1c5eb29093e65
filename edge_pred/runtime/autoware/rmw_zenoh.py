"""rmw_zenoh's wire: topic key expressions, per-sample attachments, liveliness tokens.

As ros2/rmw_zenoh has them in its releases on zenoh 1.x (for Jazzy, Kilted and Rolling; checked
against its `liveliness_utils.cpp`, `attachment_helpers.cpp`, `rmw_publisher_data.cpp`, `qos.cpp`):
- a topic's key expression is `<domain>/<topic without leading and trailing '/'>/<pkg>::msg::dds_::<Type>_/<hash>`
  with the REP-2011 hash `RIHS01_<sha256 hex>` (Humble's releases put `TypeHashNotSupported` there);
- every sample carries an attachment: the zenoh-ext serialisation of (int64 sequence number, int64 source
  timestamp in ns, uint8[16] publisher GID), i.e. little-endian `<q q B 16s>`, the byte being the array's
  LEB128 length (Humble's GID has 24 bytes, length byte 24; releases before zenoh 1.0 wrote labelled
  key/value pairs instead). rmw_zenoh's subscribers drop a sample without one;
- entities announce themselves with liveliness tokens
  `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/<node>` and, for a
  publisher (MP) or subscription (MS), `/<topic>/<type>/<hash>/<qos>`; names have '/' as '%' (the root
  enclave and namespace are '%'), and the QoS is written relative to rmw_zenoh's default (reliable,
  volatile, keep last 42). Data flows on the key match alone; the tokens make the endpoints visible to
  `ros2 node list` / `ros2 topic info`.
The GID rmw_zenoh derives from an entity's token (XXH3-128) is an opaque identifier to every other node;
ours is the first 16 bytes of the token's BLAKE2b digest.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

from edge_pred.runtime.autoware.types import HUMBLE_TYPE_HASH, dds_type_name, type_hash

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
GID_BYTES = 16
DEFAULT_DEPTH = 42  # rmw_zenoh's default history depth; the QoS of a token is written relative to it
_HEAD = struct.Struct("<qqB")


def topic_key(domain_id: int, topic: str, type_name: str, hash_: str | None = None) -> str:
    """The key expression of a topic's samples (hash_: the type's RIHS01 hash unless given)."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(type_name)}/{hash_ or type_hash(type_name)}"


def topic_key_any_type(domain_id: int, topic: str) -> str:
    """Every type and hash on a topic (so that a sample of another type or hash is seen and counted)."""
    return f"{domain_id}/{topic.strip('/')}/*/*"


def check_sample_key(key: str, domain_id: int, topic: str, type_name: str) -> str | None:
    """None when a sample's key is the topic's with the type and its hash (or Humble's placeholder), else
    why the sample is refused."""
    expected = topic_key(domain_id, topic, type_name)
    if key == expected:
        return None
    prefix, _, found_hash = key.rpartition("/")
    if prefix == expected.rpartition("/")[0]:
        if found_hash == HUMBLE_TYPE_HASH:
            return None
        return f"type hash {found_hash[:80]} is not {type_name}'s {type_hash(type_name)}"
    return f"type {prefix.rpartition('/')[2][:80]} is not {dds_type_name(type_name)}"


@dataclass(frozen=True)
class Attachment:
    sequence: int
    stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        return _HEAD.pack(self.sequence, self.stamp_ns, len(self.gid)) + self.gid


def decode_attachment(data: bytes | None) -> Attachment | None:
    """The attachment of a sample: the zenoh 1.x layout (any GID length); a labelled pre-1.0 attachment as
    Attachment(-1, -1, b""); None when there is none or it is neither."""
    if not data:
        return None
    if len(data) >= _HEAD.size:
        sequence, stamp, n = _HEAD.unpack_from(data)
        if len(data) == _HEAD.size + n:
            return Attachment(sequence, stamp, bytes(data[_HEAD.size:]))
    if b"sequence_number" in data and b"source_gid" in data:
        return Attachment(-1, -1, b"")
    return None


def mangle(name: str) -> str:
    return name.replace("/", "%")


def qos_key(depth: int = DEFAULT_DEPTH) -> str:
    """A reliable, volatile, keep-last `depth` QoS with default deadline, lifespan and liveliness, as
    rmw_zenoh writes it into a token (fields equal to its default left empty)."""
    return f"::,{'' if depth == DEFAULT_DEPTH else depth}:,:,:,,"


@dataclass(frozen=True)
class NodeName:
    domain_id: int
    zid: str
    node_id: int
    namespace: str
    name: str
    enclave: str = "/"

    def token(self, entity_id: int | None = None, kind: str = NODE) -> str:
        entity = self.node_id if entity_id is None else entity_id
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity}/{kind}/{mangle(self.enclave)}/"
                f"{mangle(self.namespace)}/{mangle(self.name)}")

    def endpoint_token(self, entity_id: int, kind: str, topic: str, type_name: str, depth: int) -> str:
        return (f"{self.token(entity_id, kind)}/{mangle(topic)}/{dds_type_name(type_name)}/{type_hash(type_name)}/"
                f"{qos_key(depth)}")


def gid_of(token: str) -> bytes:
    return hashlib.blake2b(token.encode(), digest_size=GID_BYTES).digest()
