"""The ROS 2 types of the Autoware interface: definitions, RIHS01 type hashes, DDS names, schema texts.

The Autoware definitions are the `.msg` files shipped in `msg/autoware_perception_msgs/msg/` (package data,
Apache-2.0: `msg/README.md`); their standard dependencies come from rosbags' ROS 2 Jazzy type store. rosbags
parses them and computes the type hash of REP-2011 (`RIHS01_<sha256 hex>` of the type description, the value
ROS 2 Iron and later put into rmw_zenoh's key expressions and liveliness tokens), and writes the message
definition with its dependencies in the `ros2msg` schema format that MCAP readers (Foxglove, `ros2 bag`)
expect. Nothing here is a pasted constant: change a `.msg` file and the hash follows.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

MSG_DIR = Path(__file__).resolve().parent / "msg"
AUTOWARE_PACKAGE = "autoware_perception_msgs"
TRACKED_OBJECTS = "autoware_perception_msgs/msg/TrackedObjects"
PREDICTED_OBJECTS = "autoware_perception_msgs/msg/PredictedObjects"
HUMBLE_TYPE_HASH = "TypeHashNotSupported"  # what ROS 2 Humble's rmw_zenoh puts where the type hash goes


@lru_cache(maxsize=1)
def type_store():
    """rosbags' ROS 2 Jazzy type store with the shipped Autoware definitions registered (one per process)."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for path in sorted((MSG_DIR / AUTOWARE_PACKAGE / "msg").glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{AUTOWARE_PACKAGE}/msg/{path.stem}"))
    store.register(types)
    return store


@lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The REP-2011 type hash of a type, e.g. `RIHS01_df66...` for `std_msgs/msg/String`."""
    return type_store().hash_rihs01(type_name)


def dds_type_name(type_name: str) -> str:
    """The name rmw_zenoh puts in key expressions: `pkg/msg/Type` -> `pkg::msg::dds_::Type_`."""
    package, kind, name = type_name.split("/")
    return f"{package}::{kind}::dds_::{name}_"


@lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The `ros2msg` schema text: the type's fields, then each dependency after a line of 80 '=' and
    `MSG: pkg/Type` (as rosbag2 writes MCAP schemas)."""
    text, _ = type_store().generate_msgdef(type_name, ros_version=2)
    return text
