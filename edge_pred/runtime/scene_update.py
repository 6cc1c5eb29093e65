"""Foxglove `foxglove.SceneUpdate` messages (JSON encoding) of what the model saw and said.

`/map`: one entity per lane (grey centerline strips), written at the start of every log file.
`/scene`: per prediction frame, one entity per object: its box (cube), one line strip per mode (the more
probable, the more opaque; orange for the constant-velocity fallback) and a text with id and mode
probabilities. Entities live 0.3 s, so an object that disappears leaves the view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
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


@dataclass
class SceneBatch:
    """What the scene needs of a PathBatch beside its paths (those it reads from the prediction frame's JSON):
    object_ids (R), fallback, prob (R, H), frame_rows (R,). Serve hands the MCAP writer these, not the paths'
    arrays, so that its queue's feeder thread pickles a few kB instead of the Gaussians."""

    object_ids: list[str]
    fallback: bool
    prob: np.ndarray
    frame_rows: np.ndarray


def scene_batch(batch: PathBatch) -> SceneBatch:
    """What the scene needs of batch, without its arrays of paths, Gaussians and lanes."""
    return SceneBatch(batch.object_ids, batch.fallback, batch.prob, batch.frame_rows)


def _path_points(prediction_json: bytes) -> list[orjson.Fragment]:
    """Every mode's `points` array in the prediction frame's JSON order, each the text orjson writes for
    [{"x": x, "y": y, "z": 0.0}, ...]: made from the mode's "xy" text in the JSON ([[x,y],...], T >= 1, which
    orjson wrote: from its key to the first "]]"; no number holds a bracket or comma, no id the key) by
    replacing its brackets and commas, instead of writing the paths' numbers again. Mode by mode: the same
    replacements on one text of all paths cost the writer twice as much (copies of a megabyte)."""
    points, start = [], prediction_json.find(b'"xy":[[')
    while start >= 0:
        end = prediction_json.find(b"]]", start)
        pairs = prediction_json[start + 7:end].replace(b",", b',"y":').replace(b'],"y":[', b',"z":0.0},{"x":')
        points.append(orjson.Fragment(b'[{"x":' + pairs + b',"z":0.0}]'))
        start = prediction_json.find(b'"xy":[[', end)
    return points


def _object_entities(batch: SceneBatch | PathBatch, points: dict[int, list[orjson.Fragment]],
                     boxes: dict[str, PerceptionObject], stamp_ns: int, frame_id: str) -> list[dict]:
    """The entities of a batch's objects, in the batch's order (points: frame row -> its modes' points)."""
    base = (1.0, 0.55, 0.0) if batch.fallback else (0.1, 0.5, 1.0)
    entities = []
    for object_id, probs, row in zip(batch.object_ids, batch.prob.tolist(), batch.frame_rows.tolist()):
        box = boxes[object_id]
        lines = [
            _strip(path, {"r": base[0], "g": base[1], "b": base[2], "a": 0.25 + 0.75 * prob}, 0.1 + 0.3 * prob)
            for prob, path in zip(probs, points[row])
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


def _points_by_row(batches: list[SceneBatch | PathBatch], prediction_json: bytes) -> dict[int, list[orjson.Fragment]]:
    """Frame row -> the points of its object's modes: the JSON holds the objects in frame order."""
    modes = {}
    for batch in batches:
        modes.update(dict.fromkeys(batch.frame_rows.tolist(), batch.prob.shape[1]))
    points, start, by_row = _path_points(prediction_json), 0, {}
    for row in sorted(modes):
        by_row[row] = points[start:start + modes[row]]
        start += modes[row]
    return by_row


def prediction_scene(perception: PerceptionFrame, stamp_ns: int, batches: list[SceneBatch | PathBatch],
                     prediction_json: bytes) -> bytes:
    """Boxes, predicted paths and probabilities of one prediction frame (stamp_ns), its objects those of the
    pipeline's batches, in frame order, their paths those of the frame's JSON (prediction_json)."""
    boxes = {o.object_id: o for o in perception.objects}
    points = _points_by_row(batches, prediction_json)
    by_row = {}
    for batch in batches:
        by_row.update(zip(batch.frame_rows.tolist(), _object_entities(batch, points, boxes, stamp_ns, perception.frame_id)))
    return orjson.dumps({"deletions": [], "entities": [by_row[row] for row in sorted(by_row)]})
