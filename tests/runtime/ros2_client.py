"""A ROS 2 / rmw_zenoh client for the tests, written from the published definitions only, not from edge_pred's
Autoware modules: the Autoware `.msg` files in ../shared/ros2, the standard ROS 2 (Jazzy) definitions they
use (below), REP-2011 for the type hashes, rmw_zenoh's design and sources for key expressions, attachments
and liveliness tokens, and mcap-ros2-support for the CDR payloads.
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
from pathlib import Path

SHARED_ROS2 = Path(__file__).resolve().parents[2].parent / "shared" / "ros2"
AUTOWARE_MSG_DIR = SHARED_ROS2 / "autoware_perception_msgs" / "msg"

# The standard ROS 2 message definitions (fields only) that the Autoware perception messages use.
STANDARD = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec",
    "builtin_interfaces/msg/Duration": "int32 sec\nuint32 nanosec",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "std_msgs/msg/String": "string data",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Point32": "float32 x\nfloat32 y\nfloat32 z",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/msg/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/msg/PoseWithCovariance": "Pose pose\nfloat64[36] covariance",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Twist": "Vector3 linear\nVector3 angular",
    "geometry_msgs/msg/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "geometry_msgs/msg/Accel": "Vector3 linear\nVector3 angular",
    "geometry_msgs/msg/AccelWithCovariance": "Accel accel\nfloat64[36] covariance",
    "geometry_msgs/msg/Polygon": "Point32[] points",
    "unique_identifier_msgs/msg/UUID": "uint8[16] uuid",
}
# ROS 2 Jazzy's own hashes (`ros2 topic info -v`), which the REP-2011 code below must reproduce
PUBLISHED_HASHES = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "geometry_msgs/msg/Pose": "RIHS01_d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
}
# REP-2011 field type ids
TYPE_IDS = {"int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
            "float32": 10, "float64": 11, "char": 13, "bool": 15, "byte": 16, "string": 17, "wstring": 18}
NESTED, ARRAY, BOUNDED_SEQUENCE, SEQUENCE = 1, 48, 96, 144
FIELD = re.compile(r"^\s*([\w/]+)(\[(<=)?(\d*)\])?\s+(\w+)(\s.*)?$")


def definitions() -> dict[str, str]:
    """Every definition by full type name: the standard ones and the Autoware package's."""
    found = dict(STANDARD)
    for path in sorted(AUTOWARE_MSG_DIR.glob("*.msg")):
        found[f"autoware_perception_msgs/msg/{path.stem}"] = path.read_text()
    return found


def fields(type_name: str, defs: dict[str, str]) -> list[tuple[str, str, str, int]]:
    """(name, base type (full name for a message), kind: '' | 'array' | 'bounded' | 'sequence', capacity)."""
    package = type_name.split("/")[0]
    out = []
    for line in defs[type_name].splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or "=" in line:  # a constant
            continue
        base, brackets, bounded, size, name, _ = FIELD.match(line).groups()
        if base not in TYPE_IDS:
            base = base if base.count("/") == 2 else f"{base.split('/')[0]}/msg/{base.split('/')[1]}" if "/" in base else f"{package}/msg/{base}"
        kind = "" if not brackets else "bounded" if bounded else "array" if size else "sequence"
        out.append((name, base, kind, int(size) if size else 0))
    return out


def rihs01(type_name: str, defs: dict[str, str] | None = None) -> str:
    """The REP-2011 type hash of a type from its definitions."""
    defs = definitions() if defs is None else defs
    described: dict[str, dict] = {}

    def describe(name: str) -> dict:
        if name not in described:
            items = []
            for field, base, kind, capacity in fields(name, defs):
                nested = base not in TYPE_IDS
                type_id = (NESTED if nested else TYPE_IDS[base]) + {"": 0, "array": ARRAY, "bounded": BOUNDED_SEQUENCE, "sequence": SEQUENCE}[kind]
                items.append({"name": field, "type": {"type_id": type_id, "capacity": capacity, "string_capacity": 0,
                                                      "nested_type_name": base if nested else ""}})
                if nested:
                    describe(base)
            described[name] = {"type_name": name, "fields": items}
        return described[name]

    top = describe(type_name)
    text = json.dumps({"type_description": top,
                       "referenced_type_descriptions": [d for n, d in sorted(described.items()) if n != type_name]})
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


def schema_text(type_name: str, defs: dict[str, str] | None = None) -> str:
    """The ros2msg schema of a type (its definition, then each dependency after `MSG: pkg/Type`)."""
    defs = definitions() if defs is None else defs
    order, todo = [], [type_name]
    while todo:
        name = todo.pop(0)
        if name in order:
            continue
        order.append(name)
        todo += [base for _, base, _, _ in fields(name, defs) if base not in TYPE_IDS]
    parts = [defs[type_name]]
    for name in order[1:]:
        package, _, short = name.split("/")
        parts.append("=" * 80 + f"\nMSG: {package}/{short}\n" + defs[name])
    return "\n".join(parts)


def codec(type_name: str):
    """(encode(dict) -> bytes, decode(bytes) -> message) of mcap-ros2-support for a type."""
    from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

    package, _, short = type_name.split("/")
    text = schema_text(type_name)
    return serialize_dynamic(f"{package}/{short}", text)[f"{package}/{short}"], generate_dynamic(f"{package}/{short}", text)[f"{package}/{short}"]


# rmw_zenoh (Jazzy / Kilted / Rolling releases on zenoh 1.x)

def topic_key(domain: int, topic: str, type_name: str) -> str:
    package, kind, short = type_name.split("/")
    return f"{domain}/{topic.strip('/')}/{package}::{kind}::dds_::{short}_/{rihs01(type_name)}"


def attachment(sequence: int, stamp_ns: int, gid: bytes) -> bytes:
    """zenoh-ext serialisation of (int64, int64, uint8[16]): the array has its LEB128 length first."""
    return struct.pack("<qqB", sequence, stamp_ns, len(gid)) + gid


def read_attachment(data: bytes) -> tuple[int, int, bytes]:
    sequence, stamp, n = struct.unpack_from("<qqB", data)
    return sequence, stamp, data[17:17 + n]


def liveliness_key(domain: int, zid: str, node_id: int, entity_id: int, kind: str, node: str,
                   topic: str | None = None, type_name: str | None = None, qos: str = "::,1:,:,:,,") -> str:
    """`@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`
    ('/' in names as '%'; the root enclave and namespace '/' are '%')."""
    key = f"@ros2_lv/{domain}/{zid}/{node_id}/{entity_id}/{kind}/%/%/{node}"
    if topic is not None:
        package, k, short = type_name.split("/")
        key += f"/{topic.replace('/', '%')}/{package}::{k}::dds_::{short}_/{rihs01(type_name)}/{qos}"
    return key
