"""Foxglove `foxglove.SceneUpdate` messages (JSON encoding) of what the model saw and said.

`/map`: one entity per lane (grey centerline strips), written at the start of every log file.
`/scene`: per prediction frame, one entity per object: its box (cube), one line strip per mode (the more
probable, the more opaque; orange for the constant-velocity fallback) and a text with id and mode
probabilities. Entities live 0.3 s, so an object that disappears leaves the view.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import orjson

from edge_pred.runtime.messages import PerceptionFrame, PerceptionObject

if TYPE_CHECKING:  # the MCAP writer process imports this module and needs no lane lookup (numba) loaded
    from edge_pred.maps import LaneMap
    from edge_pred.runtime.pipeline.records import PathBatch

SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
ENTITY_LIFETIME_NS = 300_000_000


def _obj(**props: dict) -> dict:
    return {"type": "object", "properties": props}


def _num() -> dict:
    return {"type": "number"}


def _list(item: dict) -> dict:
    return {"type": "array", "items": item}


def scene_json_schema() -> bytes:
    """The JSON schema of the subset of foxglove.SceneUpdate that this module writes."""
    vec3 = _obj(x=_num(), y=_num(), z=_num())
    pose = _obj(position=vec3, orientation=_obj(x=_num(), y=_num(), z=_num(), w=_num()))
    color = _obj(r=_num(), g=_num(), b=_num(), a=_num())
    time = _obj(sec={"type": "integer"}, nsec={"type": "integer"})
    line = _obj(type={"type": "integer"}, pose=pose, thickness=_num(), scale_invariant={"type": "boolean"},
                points=_list(vec3), color=color, colors=_list(color), indices=_list({"type": "integer"}))
    cube = _obj(pose=pose, size=vec3, color=color)
    text = _obj(pose=pose, billboard={"type": "boolean"}, font_size=_num(), scale_invariant={"type": "boolean"},
                color=color, text={"type": "string"})
    entity = _obj(timestamp=time, frame_id={"type": "string"}, id={"type": "string"}, lifetime=time,
                  frame_locked={"type": "boolean"}, metadata=_list(_obj(key={"type": "string"}, value={"type": "string"})),
                  arrows=_list({}), cubes=_list(cube), spheres=_list({}), cylinders=_list({}), lines=_list(line),
                  triangles=_list({}), texts=_list(text), models=_list({}))
    schema = {"title": SCENE_SCHEMA_NAME, "description": "An update to the entities displayed in a 3D scene",
              **_obj(deletions=_list(_obj(timestamp=time, type={"type": "integer"}, id={"type": "string"})),
                     entities=_list(entity))}
    return orjson.dumps(schema)


def _time(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> dict:
    return {"position": {"x": x, "y": y, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _strip(points: list[dict] | orjson.Fragment, color: dict, thickness: float) -> dict:
    """A line strip through points: {"x", "y", "z"} dicts, or the text orjson writes for them."""
    return {"type": 0, "pose": _pose(), "thickness": thickness, "scale_invariant": False, "points": points,
            "color": color, "colors": [], "indices": []}


def _entity(entity_id: str, stamp_ns: int, frame_id: str, lifetime_ns: int, **primitives: list) -> dict:
    entity = {"timestamp": _time(stamp_ns), "frame_id": frame_id, "id": entity_id, "lifetime": _time(lifetime_ns),
              "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
              "lines": [], "triangles": [], "texts": [], "models": []}
    entity.update(primitives)
    return entity


def lane_centerlines(lane_map: LaneMap) -> dict[str, np.ndarray]:
    """lane id -> (N, 2) centerline: all that the map view needs (small, picklable)."""
    return {lane_id: lane.centerline for lane_id, lane in lane_map.lanes.items()}


def map_scene(centerlines: dict[str, np.ndarray], stamp_ns: int, frame_id: str = "map") -> bytes:
    """All lane centerlines, kept until replaced (lifetime 0)."""
    grey = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 1.0}
    entities = [
        _entity(f"lane/{lane_id}", stamp_ns, frame_id, 0,
                lines=[_strip([{"x": x, "y": y, "z": 0.0} for x, y in line.tolist()], grey, 0.15)])
        for lane_id, line in centerlines.items()
    ]
    return orjson.dumps({"deletions": [], "entities": entities})


def _path_points(xy: np.ndarray) -> list[orjson.Fragment]:
    """(S, T, 2) paths, T >= 1 -> S `points` arrays, each the text orjson writes for [{"x": x, "y": y, "z": 0.0}, ...]:
    made from one orjson text of all S paths by replacing its brackets and commas (its numbers hold neither),
    instead of building a dict per point (most of the scene's cost)."""
    text = orjson.dumps(xy, option=orjson.OPT_SERIALIZE_NUMPY)  # [[[x,y],[x,y]],[[x,y],...]]
    text = text[3:-3].replace(b"]],[[", b"\x01").replace(b"],[", b"\x02").replace(b",", b',"y":')
    text = text.replace(b"\x02", b',"z":0.0},{"x":').replace(b"\x01", b',"z":0.0}]\x01[{"x":')
    return [orjson.Fragment(points) for points in (b'[{"x":' + text + b',"z":0.0}]').split(b"\x01")]


def _object_entities(batch: PathBatch, boxes: dict[str, PerceptionObject], stamp_ns: int, frame_id: str) -> list[dict]:
    """The entities of a batch's objects, in the batch's order."""
    rows, modes = batch.prob.shape
    points = _path_points(batch.xy.reshape(rows * modes, -1, 2)) if rows * modes else []
    base = (1.0, 0.55, 0.0) if batch.fallback else (0.1, 0.5, 1.0)
    entities = []
    for row, (object_id, probs) in enumerate(zip(batch.object_ids, batch.prob.tolist())):
        box = boxes[object_id]
        lines = [
            _strip(path, {"r": base[0], "g": base[1], "b": base[2], "a": 0.25 + 0.75 * prob}, 0.1 + 0.3 * prob)
            for prob, path in zip(probs, points[row * modes:(row + 1) * modes])
        ]
        label = f"{object_id}{' cv' if batch.fallback else ''} " + " ".join(f"{prob:.2f}" for prob in probs)
        entities.append(_entity(
            f"object/{object_id}", stamp_ns, frame_id, ENTITY_LIFETIME_NS,
            cubes=[{"pose": _pose(box.x, box.y, box.heading), "size": {"x": box.length, "y": box.width, "z": 1.5},
                    "color": {"r": base[0], "g": base[1], "b": base[2], "a": 0.6}}],
            lines=lines,
            texts=[{"pose": _pose(box.x, box.y + 1.5), "billboard": True, "font_size": 12.0, "scale_invariant": True,
                    "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}, "text": label}],
        ))
    return entities


def prediction_scene(perception: PerceptionFrame, stamp_ns: int, batches: list[PathBatch]) -> bytes:
    """Boxes, predicted paths and probabilities of one prediction frame (stamp_ns), its objects those of the
    pipeline's batches, in frame order."""
    boxes = {o.object_id: o for o in perception.objects}
    by_row = {}
    for batch in batches:
        by_row.update(zip(batch.frame_rows.tolist(), _object_entities(batch, boxes, stamp_ns, perception.frame_id)))
    return orjson.dumps({"deletions": [], "entities": [by_row[row] for row in sorted(by_row)]})
