"""The runtime's messages (DESIGN.md "Perception frame" / "Prediction frame"), strict decode, compact encode.

Decode rules for a perception frame:
- the payload is refused before parsing when it is over `max_bytes`;
- it must be a UTF-8 JSON object with `schema` == PERCEPTION_SCHEMA, an integer `stamp_ns` >= 0, an integer
  `seq` and a list `objects`; otherwise the whole frame is refused with `MalformedFrame(reason)`;
- unknown fields are ignored at every level;
- an object without a string `id`, with a non-finite or out-of-range `x`, `y`, `heading`, `vx`, `vy`,
  `length` or `width` (sizes must be positive), or with an id already seen in the same frame, is rejected
  alone (its reason kept in `PerceptionFrame.rejected`); the frame's other objects are still used;
- the list items after the first `max_objects` are rejected unread, with one reason for all of them, so
  that a frame's decode cost is bounded whatever its length; `rejected_count` counts every rejected item.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import orjson

from edge_pred.errors import MalformedFrame

PERCEPTION_SCHEMA = "edge_pred.PerceptionFrame/1"
PREDICTION_SCHEMA = "edge_pred.PredictionFrame/1"
DIAGNOSTICS_SCHEMA = "edge_pred.Diagnostics/1"
MAX_ABS_COORDINATE_M = 1.0e7
MAX_ABS_SPEED_MPS = 200.0
MAX_ID_CHARS = 128
XY_DECIMALS = 3  # published positions and sigmas are rounded to the millimetre (by the pipeline)


@dataclass(slots=True)
class PerceptionObject:
    """One tracked object of a perception frame, map frame; vx / vy NaN when the sender left them out."""

    object_id: str
    object_class: str
    x: float
    y: float
    heading: float
    vx: float
    vy: float
    length: float
    width: float


@dataclass
class PerceptionFrame:
    stamp_ns: int
    seq: int
    frame_id: str
    objects: list[PerceptionObject]
    rejected: list[str] = field(default_factory=list)  # one reason per rejected object, one for all over the cap
    rejected_count: int = 0  # rejected list items, those over the cap included
    # per object (in objects' order), what the interface's output carries over from its input (the Autoware
    # interface: each TrackedObject's UUID, classification, kinematics, shape); None for JSON frames
    carried: Sequence | None = None
    # (len(objects), 5) float64: each object's x, y, heading, vx, vy, set by the decoder that made the frame (whose
    # objects are then not to be changed); None in a frame built from objects, and in a copy (dataclasses.replace)
    kinematics: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def object_kinematics(self) -> np.ndarray:
        """(len(objects), 5) float64: each object's x, y, heading, vx, vy (the decoder's array, else read from the
        objects)."""
        return kinematics_of(self.objects) if self.kinematics is None else self.kinematics

    def object_ids(self) -> list[str]:
        """Each object's id, in objects' order."""
        return [o.object_id for o in self.objects]

    def object_classes(self) -> list[str]:
        """Each object's class, in objects' order."""
        return [o.object_class for o in self.objects]


class DecodedFrame(PerceptionFrame):
    """A frame as `decode_perception` made it: its objects' ids, classes, kinematics and sizes as columns, which the
    hot path reads (`object_ids`, `object_classes`, `object_kinematics`), its objects made from them when first read
    (replay, the plots and the tests read them; serve's stages never do). A copy (dataclasses.replace) is a frame of
    the objects it is given."""

    ids: list[str] | None = None  # the columns (None in a copy: its objects are given)
    classes: list[str]
    numbers: list[float]  # each object's x, y, heading, vx, vy, one after the other (kinematics' values)
    sizes: list[float]  # each object's length, width, one after the other

    @cached_property
    def objects(self) -> list[PerceptionObject]:
        n, s = self.numbers, self.sizes
        return list(map(PerceptionObject, self.ids, self.classes, n[::5], n[1::5], n[2::5], n[3::5], n[4::5], s[::2], s[1::2]))

    def object_ids(self) -> list[str]:
        return super().object_ids() if self.ids is None else self.ids

    def object_classes(self) -> list[str]:
        return super().object_classes() if self.ids is None else self.classes


def kinematics_of(objects: list[PerceptionObject]) -> np.ndarray:
    """(len(objects), 5) float64: each object's x, y, heading, vx, vy."""
    return np.array([(o.x, o.y, o.heading, o.vx, o.vy) for o in objects], dtype=np.float64).reshape(-1, 5)


def _number(obj: dict, key: str, limit: float, default: float | None = None, positive: bool = False) -> float:
    value = obj.get(key, default)
    if value is None:
        raise MalformedFrame(f"missing {key}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MalformedFrame(f"{key} is not a number")
    value = float(value)
    if not math.isfinite(value) or abs(value) > limit or (positive and value <= 0.0):
        raise MalformedFrame(f"{key}={value} out of range")
    return value


# a sent object's fields, in the order of PerceptionObject's
_SENT_FIELDS = operator.itemgetter("id", "class", "x", "y", "heading", "vx", "vy", "length", "width")


def _decode_objects(items: list, frame: DecodedFrame) -> None:
    """The kept objects of the list into the frame's columns (ids, classes, kinematics (N, 5), sizes), its rejected
    items' reasons (in list order) into its rejected: item by item, the ids seen before in the frame rejected. An
    item with every field, each in the form and range a sender writes, is read in one itemgetter call; any other by
    `_decode_object` (the same object where both take it), and every later item too once one lacks a field (a frame
    without velocities pays for one KeyError, not one per item)."""
    ids: list[str] = []
    classes: list[str] = []
    sizes: list[float] = []
    rejected = frame.rejected
    numbers: list[float] = []  # the kept objects' x, y, heading, vx, vy, one after the other
    seen: set[str] = set()
    sent = True  # the items so far had every field
    for item in items:
        if sent:
            try:
                fields = _SENT_FIELDS(item)
            except (KeyError, TypeError):  # a field left out, an item that is not a JSON object
                sent = type(item) is not dict
            else:
                object_id, object_class, x, y, heading, vx, vy, length, width = fields
                if (type(object_id) is str and 0 < len(object_id) <= MAX_ID_CHARS and object_id not in seen
                        and type(object_class) is str and len(object_class) <= 32
                        and type(x) is type(y) is type(heading) is type(vx) is type(vy) is float
                        and type(length) is type(width) is float
                        and -MAX_ABS_COORDINATE_M <= x <= MAX_ABS_COORDINATE_M
                        and -MAX_ABS_COORDINATE_M <= y <= MAX_ABS_COORDINATE_M and -100.0 <= heading <= 100.0
                        and -MAX_ABS_SPEED_MPS <= vx <= MAX_ABS_SPEED_MPS and -MAX_ABS_SPEED_MPS <= vy <= MAX_ABS_SPEED_MPS
                        and 0.0 < length <= 100.0 and 0.0 < width <= 100.0):
                    seen.add(object_id)
                    ids.append(object_id)
                    classes.append(object_class)
                    numbers += (x, y, heading, vx, vy)
                    sizes += (length, width)
                    continue
        try:
            obj = _decode_object(item, numbers)
        except MalformedFrame as exc:
            rejected.append(exc.reason)
            continue
        if obj.object_id in seen:
            rejected.append(f"object {obj.object_id}: duplicate id in the frame")
            del numbers[-5:]
        else:
            seen.add(obj.object_id)
            ids.append(obj.object_id)
            classes.append(obj.object_class)
            sizes += (obj.length, obj.width)
    frame.ids, frame.classes, frame.numbers, frame.sizes = ids, classes, numbers, sizes
    frame.kinematics = np.array(numbers, dtype=np.float64).reshape(-1, 5)


def _decode_object(obj: object, numbers: list[float]) -> PerceptionObject:
    """The object, by the fast path where every field is a float in range (what a sender writes), else by
    `_checked_object`, which accepts the same values (and integers) and names what is wrong; its x, y,
    heading, vx, vy appended to numbers (the kinematics, read here while they are at hand)."""
    if type(obj) is dict:
        get = obj.get
        object_id, x, y, heading = get("id"), get("x"), get("y"), get("heading")
        vx, vy, length, width = get("vx"), get("vy"), get("length", 4.5), get("width", 1.8)
        if (type(object_id) is str and 0 < len(object_id) <= MAX_ID_CHARS
                and type(x) is type(y) is type(heading) is type(length) is type(width) is float
                and -MAX_ABS_COORDINATE_M <= x <= MAX_ABS_COORDINATE_M and -MAX_ABS_COORDINATE_M <= y <= MAX_ABS_COORDINATE_M
                and -100.0 <= heading <= 100.0 and 0.0 < length <= 100.0 and 0.0 < width <= 100.0):
            object_class = get("class", "vehicle")
            if type(object_class) is not str or len(object_class) > 32:
                object_class = str(object_class)[:32]
            if (type(vx) is type(vy) is float
                    and -MAX_ABS_SPEED_MPS <= vx <= MAX_ABS_SPEED_MPS and -MAX_ABS_SPEED_MPS <= vy <= MAX_ABS_SPEED_MPS):
                numbers += (x, y, heading, vx, vy)
                return PerceptionObject(object_id, object_class, x, y, heading, vx, vy, length, width)
            if vx is None and vy is None and "vx" not in obj and "vy" not in obj:
                numbers += (x, y, heading, math.nan, math.nan)
                return PerceptionObject(object_id, object_class, x, y, heading, math.nan, math.nan, length, width)
    checked = _checked_object(obj)
    numbers += (checked.x, checked.y, checked.heading, checked.vx, checked.vy)
    return checked


def _checked_object(obj: object) -> PerceptionObject:
    if not isinstance(obj, dict):
        raise MalformedFrame("object is not a JSON object")
    object_id = obj.get("id")
    if not isinstance(object_id, str) or not object_id or len(object_id) > MAX_ID_CHARS:
        raise MalformedFrame("id is not a non-empty string of at most 128 characters")
    try:
        has_velocity = "vx" in obj or "vy" in obj
        return PerceptionObject(
            object_id=object_id,
            object_class=str(obj.get("class", "vehicle"))[:32],
            x=_number(obj, "x", MAX_ABS_COORDINATE_M),
            y=_number(obj, "y", MAX_ABS_COORDINATE_M),
            heading=_number(obj, "heading", 100.0),
            vx=_number(obj, "vx", MAX_ABS_SPEED_MPS) if has_velocity else math.nan,
            vy=_number(obj, "vy", MAX_ABS_SPEED_MPS) if has_velocity else math.nan,
            length=_number(obj, "length", 100.0, 4.5, positive=True),
            width=_number(obj, "width", 100.0, 1.8, positive=True),
        )
    except MalformedFrame as exc:
        raise MalformedFrame(f"object {object_id}: {exc.reason}") from None


def _integer(top: dict, key: str) -> int:
    value = top.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise MalformedFrame(f"{key} is not an integer")
    return value


def decode_perception(raw: bytes, max_bytes: int, max_objects: int) -> PerceptionFrame:
    """A perception frame from its payload, by the rules of this module's docstring."""
    if len(raw) > max_bytes:
        raise MalformedFrame(f"payload of {len(raw)} bytes is over the {max_bytes}-byte cap")
    try:
        top = orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        raise MalformedFrame(f"not UTF-8 JSON ({str(exc)[:80]})") from None
    if not isinstance(top, dict):
        raise MalformedFrame("not a JSON object")
    if top.get("schema") != PERCEPTION_SCHEMA:
        raise MalformedFrame(f"schema is {str(top.get('schema'))[:60]!r}, expected {PERCEPTION_SCHEMA}")
    stamp_ns, seq = _integer(top, "stamp_ns"), _integer(top, "seq")
    if not 0 <= stamp_ns < 2**63:
        raise MalformedFrame(f"stamp_ns={stamp_ns} out of range")
    items = top.get("objects")
    if not isinstance(items, list):
        raise MalformedFrame("objects is not a list")
    frame = DecodedFrame.__new__(DecodedFrame)  # its objects to come from its columns (DecodedFrame)
    frame.stamp_ns, frame.seq, frame.frame_id, frame.rejected, frame.carried = (
        stamp_ns, seq, str(top.get("frame_id", "map"))[:64], [], None)
    over = len(items) - min(len(items), max_objects)
    _decode_objects(items[:max_objects] if over else items, frame)
    frame.rejected_count = len(frame.rejected) + over
    if over:
        frame.rejected.append(f"{over} object(s) after the first {max_objects}: over the {max_objects}-object cap")
    return frame


def encode_perception(frame: PerceptionFrame) -> bytes:
    """The JSON payload of a perception frame (velocity left out where it is NaN)."""
    objects = []
    for o in frame.objects:
        item = {"id": o.object_id, "class": o.object_class, "x": o.x, "y": o.y, "heading": o.heading,
                "length": o.length, "width": o.width}
        if math.isfinite(o.vx) and math.isfinite(o.vy):
            item.update(vx=o.vx, vy=o.vy)
        objects.append(item)
    return orjson.dumps({"schema": PERCEPTION_SCHEMA, "stamp_ns": frame.stamp_ns, "seq": frame.seq,
                         "frame_id": frame.frame_id, "objects": objects})


PROB_DECIMALS = 6  # published probabilities are rounded to this many decimals (by the pipeline)


@dataclass
class PredictedMode:
    """One mode as published. xy: (PRED_STEPS, 2) float64 map frame; sigma: (PRED_STEPS, 3) float64 (sigma_x,
    sigma_y, rho)."""

    prob: float
    lane_id: str | None
    xy: np.ndarray
    sigma: np.ndarray


@dataclass
class PredictedObject:
    object_id: str
    fallback: bool
    modes: list[PredictedMode]


@dataclass
class PredictionFrame:
    stamp_ns: int
    source_seq: int
    model_sha256: str
    dt_s: float
    latency_ms: float
    objects: list[PredictedObject]


def object_json(object_id: str, fallback: bool, modes: list[PredictedMode]) -> dict:
    """A predicted object as the prediction frame's JSON has it (orjson writes the arrays)."""
    return {"id": object_id, "fallback": fallback,
            "modes": [{"prob": m.prob, "lane_id": m.lane_id, "xy": m.xy, "sigma": m.sigma} for m in modes]}


def encode_prediction(frame: PredictionFrame) -> bytes:
    """The JSON payload of a prediction frame (modes as given: the pipeline rounds xy and sigma to XY_DECIMALS
    and prob to PROB_DECIMALS, and orjson prints each float64 in its shortest form, e.g. 12.345). The
    pipeline's codec (`json_codec`) writes the same bytes from its arrays."""
    objects = [object_json(o.object_id, o.fallback, o.modes) for o in frame.objects]
    return orjson.dumps(
        {"schema": PREDICTION_SCHEMA, "stamp_ns": frame.stamp_ns, "source_seq": frame.source_seq,
         "model_sha256": frame.model_sha256, "dt_s": frame.dt_s, "latency_ms": round(frame.latency_ms, 3),
         "objects": objects},
        option=orjson.OPT_SERIALIZE_NUMPY,
    )


def decode_prediction(raw: bytes) -> PredictionFrame:
    """A prediction frame from its payload (the runtime's own output: replay and tests read it back)."""
    try:
        top = orjson.loads(raw)
        if top.get("schema") != PREDICTION_SCHEMA:
            raise MalformedFrame(f"schema is {top.get('schema')!r}, expected {PREDICTION_SCHEMA}")
        objects = [
            PredictedObject(
                object_id=o["id"],
                fallback=bool(o["fallback"]),
                modes=[PredictedMode(float(m["prob"]), m["lane_id"], np.asarray(m["xy"], dtype=np.float64),
                                     np.asarray(m["sigma"], dtype=np.float64)) for m in o["modes"]],
            )
            for o in top["objects"]
        ]
        return PredictionFrame(int(top["stamp_ns"]), int(top["source_seq"]), str(top["model_sha256"]),
                               float(top["dt_s"]), float(top["latency_ms"]), objects)
    except (orjson.JSONDecodeError, KeyError, TypeError, AttributeError, ValueError) as exc:
        raise MalformedFrame(f"not a prediction frame ({exc})") from None
