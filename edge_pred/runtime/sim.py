"""`edge-pred sim`: publish a scene as perception frames at 10 Hz over zenoh, so serve runs with no vehicle.

The default scene is `synthetic:0` scene 0, whose lanes are the demo map `runtime/demo_map.json` (so the
default sim and the default serve agree); `--data commonroad:FILE` publishes a real NGSIM scene (then give
serve the same file with `--map FILE`). Each step's observed objects become one frame stamped
start + step x 100 ms; with `--loops N` the scene repeats with ids suffixed `~k` for the k-th repeat.
`--write-map FILE` writes the scene's lanes in the edge_pred.LaneMap/1 format and exits.
`--interface autoware` publishes the same frames as Autoware TrackedObjects over rmw_zenoh (CDR, the topic's
key expression with its type hash, an attachment per sample, a node and publisher liveliness token), on
`--topic` (default /perception/object_recognition/tracking/objects) in `--domain-id`.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Iterator

log = logging.getLogger(__name__)

DEFAULT_DATA = "synthetic:0"


def load_scene(spec: str, index: int):
    """Scene `index` of a data spec (all splits)."""
    from edge_pred.data import scene_sources

    sources = scene_sources(spec, "all")
    if not 0 <= index < len(sources):
        raise ValueError(f"{spec} has {len(sources)} scene(s); --scene-index {index} is out of range")
    return sources[index].load()


def scene_frames(scene, start_ns: int, loops: int = 1, drop_velocity: bool = False) -> Iterator:
    """One PerceptionFrame per step of the scene (objects observed at that step), `loops` times over."""
    from edge_pred.runtime.messages import PerceptionFrame, PerceptionObject
    from edge_pred.runtime.tracks import STEP_NS

    seq = 0
    for loop in range(loops):
        suffix = f"~{loop}" if loop else ""
        for t in range(scene.num_steps):
            objects = []
            for a in range(scene.num_agents):
                if not scene.valid[a, t]:
                    continue
                vx, vy = (math.nan, math.nan) if drop_velocity else map(float, scene.velocities[a, t])
                objects.append(PerceptionObject(
                    object_id=scene.agent_ids[a] + suffix, object_class=scene.classes[a],
                    x=float(scene.positions[a, t, 0]), y=float(scene.positions[a, t, 1]),
                    heading=float(scene.headings[a, t]), vx=vx, vy=vy,
                    length=float(scene.sizes[a, 0]), width=float(scene.sizes[a, 1]),
                ))
            yield PerceptionFrame(stamp_ns=start_ns + seq * STEP_NS, seq=seq, frame_id="map", objects=objects)
            seq += 1


def open_publisher(session, args: argparse.Namespace):
    """(publisher with put(payload) and matching_status, the frame encoder, the topic) of args.interface."""
    if args.interface == "autoware":
        from edge_pred.runtime.autoware.endpoints import RosNode
        from edge_pred.runtime.autoware.messages import encode_tracked_objects
        from edge_pred.runtime.autoware.types import TRACKED_OBJECTS

        topic = args.topic or "/perception/object_recognition/tracking/objects"
        node = RosNode(session, args.domain_id, "/", "edge_pred_sim")
        return node.publisher(topic, TRACKED_OBJECTS, 1), encode_tracked_objects, topic
    from edge_pred.runtime.messages import encode_perception

    topic = args.topic or "edge_pred/perception/objects"
    return session.declare_publisher(topic), encode_perception, topic


def run(args: argparse.Namespace) -> int:
    from edge_pred.defaults import shipped_path
    from edge_pred.runtime.mapfile import save_map
    from edge_pred.runtime.zenoh_session import connect_config, open_session, wait_for_subscriber

    scene = load_scene(args.data, args.scene_index)
    if args.write_map:
        save_map(scene.lane_map, args.write_map)
        log.info("wrote %d lanes of %s to %s", len(scene.lane_map), scene.scene_id, args.write_map)
        return 0
    session = open_session(connect_config(args.zenoh_config or shipped_path("runtime/zenoh.json5")))
    try:
        publisher, encode, topic = open_publisher(session, args)
        if not wait_for_subscriber(publisher, args.wait_s):
            log.error("no subscriber on %s after %.0f s; is serve running?", topic, args.wait_s)
            return 1
        period = 1.0 / args.rate_hz
        start = time.monotonic()
        sent = 0
        for frame in scene_frames(scene, time.time_ns(), args.loops, args.no_velocity):
            if args.steps is not None and sent >= args.steps:
                break
            time.sleep(max(0.0, start + sent * period - time.monotonic()))
            publisher.put(encode(frame))
            sent += 1
        log.info("published %d frames of %s (%d agents)", sent, scene.scene_id, scene.num_agents)
    finally:
        session.close()
    return 0
