"""CDR of Autoware's TrackedObjects (in) and PredictedObjects (out), and their mapping to the pipeline's types.

Payloads are plain CDR (XCDR1), little endian, with the 4-byte encapsulation header `00 01 00 00`, as
rmw_zenoh sends them and rosbag2 / MCAP (`cdr` encoding) store them; alignment is counted from the end of
the header. The layouts are those of the shipped `.msg` definitions (`types.py`). The codec is written
here, over `struct`, numpy and kernels that walk the TrackedObjects and write the PredictedObjects
(`edge_pred.kernels.cdr`), because rosbags' generic serialiser costs 5.5 ms to decode and 58 ms (plus 59 ms to build the message
objects) to encode at 64 objects, about 40 times the JSON path; the tests hold it to rosbags' serialiser
byte for byte and to mcap-ros2-support's decoder.

TrackedObject -> PerceptionObject (decode; every rule below is counted and reasoned like a JSON frame's):
- `object_id`: the UUID's 16 bytes as 32 lower-case hex digits;
- `object_class`: the label of the most probable `classification` (the first on a tie), by CLASS_OF_LABEL:
  CAR / TRUCK / BUS / TRAILER -> "vehicle", MOTORCYCLE / BICYCLE -> "cyclist", PEDESTRIAN -> "pedestrian",
  the others by their own name ("unknown" without any); the pipeline sends classes the model was not
  trained for to the fallback;
- `x`, `y`: `kinematics.pose_with_covariance.pose.position` (the map frame: `header.frame_id`);
- `heading`: the yaw of the orientation quaternion, atan2(2(wz + xy), w^2 + x^2 - y^2 - z^2) (any scale);
- `vx`, `vy`: `twist_with_covariance.twist.linear` x, y, which Autoware gives in the object's own frame,
  rotated by the yaw into the map frame; a NaN twist is an unknown velocity (the tracks derive it from the
  history, as for a JSON object without vx / vy);
- `length`, `width`: `shape.dimensions` x, y (a CYLINDER: its diameter for both; a POLYGON whose
  dimensions are zero: the extent of its footprint; else 4.5 x 1.8 m, a JSON object's default);
- the frame: `stamp_ns` from `header.stamp`, `frame_id` from the header, `seq` = serve's arrival index
  (a ROS message carries no sequence number of its own).
An object is rejected alone (its reason kept, the frame's other objects used) when its position is not
finite or beyond 1e7 m, its quaternion is not finite or zero, its twist is infinite or over 200 m/s, its
size not within (0, 100] m, or its UUID is already in the frame; objects after the first `max_objects`
are rejected unread. A payload that is not such CDR (truncated, a wrong header, counts beyond what the
payload holds) is refused whole with MalformedFrame.

Prediction -> PredictedObject (encode), in the order of the TrackedObjects:
- `object_id`, `existence_probability`, `classification`, `shape`: the tracked object's, unchanged;
- `kinematics.initial_pose_with_covariance`, `initial_twist_with_covariance`,
  `initial_acceleration_with_covariance`: the tracked object's, unchanged;
- `kinematics.predicted_paths`: one PredictedPath per mode, in the modes' order (by probability): `path`
  = the mode's PRED_STEPS positions (t + 0.1 s ... t + 3.0 s, z = the object's z) with the orientation of
  the path's direction (the yaw of each step's displacement, the previous yaw where a step is shorter than
  MIN_STEP_M, the object's own yaw before the first such step), `time_step` = 0.1 s, `confidence` = the
  mode's probability. A fallback object's path is its constant-velocity path. What a PredictedPath cannot
  hold (the per-step Gaussians, lane ids, the fallback flag) stays in serve's MCAP log;
- `header`: the TrackedObjects' stamp and frame_id.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import accumulate

import numpy as np

from edge_pred.contract import DT_S
from edge_pred.errors import MalformedFrame
from edge_pred.kernels.cdr import (
    CLASSIFICATION_OVERFLOW,
    PAST_END,
    POINTS_OVERFLOW,
    TRUNCATED,
    carried_words,
    map_frame_kinematics,
    record_layout,
    scan_tracked_objects,
    write_predicted_objects,
)
from edge_pred.runtime.messages import (
    MAX_ABS_COORDINATE_M,
    MAX_ABS_SPEED_MPS,
    PerceptionFrame,
    PerceptionObject,
    PredictionFrame,
)

ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR, little endian, no options
KINEMATICS_DOUBLES = 7 + 36 + 6 + 36 + 6 + 36  # pose, twist, acceleration, each with its float64[36] covariance
KINEMATICS_BYTES = 8 * KINEMATICS_DOUBLES
TWIST_OFFSET = 8 * (7 + 36)  # the twist's linear x within the kinematics block
MIN_TRACKED_BYTES = 16 + 4 + 4 + KINEMATICS_BYTES + 2 + 1 + 4 + 24  # a TrackedObject without padding or lists
MIN_STEP_M = 0.01
MAX_SIZE_M = 100.0
DEFAULT_SIZE_M = (4.5, 1.8)
DEFAULT_HEIGHT_M = 1.5
BOUNDING_BOX, CYLINDER, POLYGON = 0, 1, 2
AVAILABLE = 2  # TrackedObjectKinematics.orientation_availability
LABELS = ("unknown", "car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian", "animal", "hazard",
          "over_drivable", "under_drivable")  # ObjectClassification's constants, by value
CLASS_OF_LABEL = {1: "vehicle", 2: "vehicle", 3: "vehicle", 4: "vehicle", 5: "cyclist", 6: "cyclist", 7: "pedestrian"}
LABEL_OF_CLASS = {"vehicle": 1, "cyclist": 6, "pedestrian": 7}  # for sim: a scene's classes as labels
ZEROS = bytes(8)
TIME_STEP_NS = round(DT_S * 1e9)  # PredictedPath.time_step: 0 s and this
_U32, _F32, _STAMP, _DIMS, _CLASS = (struct.Struct(f) for f in ("<I", "<f", "<iI", "<3d", "<Bxxxf"))


def class_of_label(label: int) -> str:
    """The pipeline's class name of an ObjectClassification label (CLASS_OF_LABEL, else the label's name)."""
    return CLASS_OF_LABEL.get(label) or (LABELS[label] if 0 <= label < len(LABELS) else f"label_{label}")


CLASS_NAMES = tuple(class_of_label(label) for label in range(256))  # of every uint8 label


@dataclass
class CarriedObject:
    """What a PredictedObject takes over from its TrackedObject, as CDR ready to copy. head: the UUID,
    existence probability, classification and the 127 float64 of pose / twist / acceleration with their
    covariances, laid out for an object that starts 8-aligned; tail: the shape, laid out to follow the
    predicted paths (which end 4 mod 8); z: the pose's z."""

    head: bytes
    tail: bytes
    z: float

    @property
    def uuid(self) -> bytes:
        return self.head[:16]


@dataclass
class CarriedParts:
    """A decoded frame's `carried`, one item (its CarriedObject) per object, kept as the encoder copies them:
    words (uint32: `kernels.cdr.carried_words`' heads and tails), parts (N, 4 int64: where each object's head
    and tail start in words, and their numbers of words) and z (N,: each pose's z)."""

    words: np.ndarray
    parts: np.ndarray
    z: np.ndarray

    def __len__(self) -> int:
        return len(self.parts)

    def __getitem__(self, i: int) -> CarriedObject:
        head_at, head_words, tail_at, tail_words = self.parts[i].tolist()
        return CarriedObject(self.words[head_at:head_at + head_words].tobytes(),
                             self.words[tail_at:tail_at + tail_words].tobytes(), float(self.z[i]))

    def __iter__(self) -> Iterator[CarriedObject]:
        return (self[i] for i in range(len(self)))

    def rows(self, rows: list[int]) -> CarriedParts:
        """The parts of these objects only, in this order."""
        return CarriedParts(self.words, self.parts[rows].reshape(-1, 4), self.z[rows])


def _align(pos: int, n: int) -> int:
    return pos + (-(pos - 4)) % n


def _need(raw: bytes, pos: int, size: int, what: str) -> None:
    if pos + size > len(raw):
        raise MalformedFrame(f"truncated CDR: {what} needs {size} bytes at offset {pos}, the payload has {len(raw)}")


def _count(raw: bytes, pos: int, element_bytes: int, what: str) -> tuple[int, int]:
    """A sequence length at pos (aligned to 4); MalformedFrame when its elements cannot fit in the payload."""
    pos = _align(pos, 4)
    _need(raw, pos, 4, f"the length of {what}")
    (n,) = _U32.unpack_from(raw, pos)
    if n * element_bytes > len(raw) - pos - 4:
        raise MalformedFrame(f"{what}: {n} elements do not fit in the {len(raw)}-byte payload")
    return n, pos + 4


def _string(raw: bytes, pos: int, what: str) -> tuple[str, int]:
    n, pos = _count(raw, pos, 1, what)
    if n == 0 or raw[pos + n - 1] != 0:
        raise MalformedFrame(f"{what} is not a NUL-terminated CDR string")
    return raw[pos:pos + n - 1].decode("utf-8", "replace"), pos + n


def _size(shape_type: int, dims: tuple[float, float], footprint: bytes) -> tuple[float, float]:
    """(length, width) by the rule of the module docstring; MalformedFrame when out of range."""
    dx, dy = dims
    if shape_type == CYLINDER:
        dy = dx
    if shape_type == POLYGON and not (dx > 0.0 and dy > 0.0) and footprint:
        points = np.frombuffer(footprint, dtype="<f4").reshape(-1, 3)
        dx, dy = (float(points[:, i].max() - points[:, i].min()) for i in (0, 1))
    if dx == 0.0 and dy == 0.0:
        return DEFAULT_SIZE_M
    if not (0.0 < dx <= MAX_SIZE_M and 0.0 < dy <= MAX_SIZE_M):
        raise MalformedFrame(f"shape size {dx} x {dy} m out of range")
    return dx, dy


def _reason(pose: tuple, twist: tuple) -> str:
    """Why a pose / twist is unusable (the checks of the module docstring, in order)."""
    x, y, _, qx, qy, qz, qw = pose
    if not (math.isfinite(x) and math.isfinite(y)) or max(abs(x), abs(y)) > MAX_ABS_COORDINATE_M:
        return f"position ({x}, {y}) out of range"
    if not all(map(math.isfinite, (qx, qy, qz, qw))):
        return "orientation is not finite"
    if qx * qx + qy * qy + qz * qz + qw * qw < 1e-12:
        return "orientation is a zero quaternion"
    return f"twist ({twist[0]}, {twist[1]}) out of range"


@dataclass
class _Scan:
    """The TrackedObjects of a payload, one item per object: the label of its most probable classification,
    its UUID, its shape type, where its kinematics start (numpy int64), its pose (N, 7: position, orientation
    quaternion x, y, z, w), twist (N, 2: linear x, y) and dimensions (N, 2: x, y) float64, views of numbers
    (N, 11: the three side by side), what it carries (CarriedParts), layout (N, 9: scan_tracked_objects'
    rows) and the payload (raw)."""

    labels: list[int]
    uuids: list[bytes]
    types: list[int]
    kinematics: np.ndarray
    pose: np.ndarray
    twist: np.ndarray
    dims: np.ndarray
    numbers: np.ndarray
    carried: CarriedParts
    layout: np.ndarray
    raw: bytes

    def footprint(self, i: int) -> bytes:
        """Object i's footprint points (float32 x, y, z each), as bytes (read only for the objects that need it)."""
        return self.raw[self.layout[i, 3]:self.layout[i, 4]]


def _scan(raw: bytes, pos: int, n: int) -> _Scan:
    """Walk n TrackedObjects from pos (`kernels.cdr.scan_tracked_objects`); MalformedFrame when they do not fit.

    Every object starts 4-aligned (after the objects' length or after the previous object's dimensions), so
    its parts sit at fixed distances apart but for the kinematics (8-aligned after the classification) and
    the dimensions (8-aligned after the footprint)."""
    size = len(raw)
    layout, numbers, status, value = scan_tracked_objects(np.frombuffer(raw, dtype=np.uint8), pos, n, KINEMATICS_BYTES,
                                                          TWIST_OFFSET)
    if status == CLASSIFICATION_OVERFLOW:
        raise MalformedFrame(f"classification: {value} elements do not fit in the {size}-byte payload")
    if status == POINTS_OVERFLOW:
        raise MalformedFrame(f"shape.footprint.points: {value} elements do not fit in the {size}-byte payload")
    if status == TRUNCATED:
        raise MalformedFrame(f"truncated CDR: the {n} objects do not fit in the {size}-byte payload")
    if status == PAST_END:
        raise MalformedFrame(f"truncated CDR: {n} objects need {value} bytes, the payload has {size}")
    words, parts = np.empty(size // 4 + 2 * n, dtype=np.uint32), np.empty((n, 4), dtype=np.int64)
    used = carried_words(np.frombuffer(raw, dtype=np.uint32, count=size // 4), layout, KINEMATICS_BYTES, words, parts)
    start, labels, types = layout[:, [0, 6, 7]].T.tolist()
    return _Scan(labels, [raw[a:a + 16] for a in start], types, layout[:, 2], numbers[:, :7], numbers[:, 7:9],
                 numbers[:, 9:], numbers, CarriedParts(words[:used], parts, numbers[:, 2].copy()), layout, raw)


def _checked_objects(scan: _Scan, ok: np.ndarray, kinematics: np.ndarray
                     ) -> tuple[list[PerceptionObject], list[str], list[int]]:
    """The scanned objects one by one, each usable one (ok: (N,) pose and twist usable; kinematics (N, 5) x, y,
    yaw, vx, vy) that is not a UUID seen before in the frame and has a size in range (`_size`) kept: the
    objects, the rejected ones' reasons and the kept rows."""
    objects: list[PerceptionObject] = []
    rejected: list[str] = []
    kept: list[int] = []
    seen: set[bytes] = set()
    pose, twist = scan.pose, scan.twist
    rows = zip(ok.tolist(), scan.labels, scan.uuids, scan.types, scan.dims.tolist(), kinematics.tolist())
    for i, (good, label, uuid, shape_type, size, (xi, yi, yaw_i, vxi, vyi)) in enumerate(rows):
        try:
            if not good:
                raise MalformedFrame(_reason(tuple(pose[i]), tuple(twist[i])))
            if uuid in seen:
                raise MalformedFrame("duplicate UUID in the frame")
            if shape_type == BOUNDING_BOX and 0.0 < size[0] <= MAX_SIZE_M and 0.0 < size[1] <= MAX_SIZE_M:
                length, width = size
            else:
                length, width = _size(shape_type, size, scan.footprint(i))
        except MalformedFrame as exc:
            rejected.append(f"object {uuid.hex()}: {exc.reason}")
            continue
        seen.add(uuid)
        objects.append(PerceptionObject(uuid.hex(), CLASS_NAMES[label], xi, yi, yaw_i, vxi, vyi, length, width))
        kept.append(i)
    return objects, rejected, kept


def decode_tracked_objects(raw: bytes, max_bytes: int, max_objects: int, seq: int) -> PerceptionFrame:
    """A TrackedObjects payload as a PerceptionFrame (its `carried`: CarriedParts, one per accepted object)."""
    if len(raw) > max_bytes:
        raise MalformedFrame(f"payload of {len(raw)} bytes is over the {max_bytes}-byte cap")
    raw = raw if isinstance(raw, bytes) else bytes(raw)
    if len(raw) < 12 or raw[:2] != ENCAPSULATION[:2]:
        raise MalformedFrame(f"not little-endian CDR (encapsulation header {raw[:4].hex() or 'missing'}, expected 00010000)")
    sec, nanosec = _STAMP.unpack_from(raw, 4)
    if sec < 0 or nanosec >= 1_000_000_000:
        raise MalformedFrame(f"header.stamp {sec} s {nanosec} ns out of range")
    frame_id, pos = _string(raw, 12, "header.frame_id")
    count, pos = _count(raw, pos, MIN_TRACKED_BYTES, "objects")
    n = min(count, max_objects)
    scan = _scan(raw, pos, n)
    dims = scan.dims
    kinematics, ok = np.empty((n, 5)), np.empty(n, dtype=np.bool_)
    boxes = map_frame_kinematics(scan.numbers, scan.layout, kinematics, ok, MAX_ABS_COORDINATE_M, MAX_ABS_SPEED_MPS,
                                 MAX_SIZE_M)  # and every object usable
    uuids = scan.uuids
    if boxes and len(set(uuids)) == n:  # every object as it comes (what a tracker sends)
        objects = list(map(PerceptionObject, [uuid.hex() for uuid in uuids], [CLASS_NAMES[label] for label in scan.labels],
                           *kinematics.T.tolist(), *dims.T.tolist()))
        carried, rejected = scan.carried, []
    else:
        objects, rejected, kept = _checked_objects(scan, ok, kinematics)
        carried, kinematics = scan.carried.rows(kept), kinematics[kept]
    rejected_count = len(rejected)
    if count > max_objects:
        rejected.append(f"{count - max_objects} object(s) after the first {max_objects}: over the {max_objects}-object cap")
        rejected_count += count - max_objects
    frame = PerceptionFrame(sec * 1_000_000_000 + nanosec, seq, frame_id[:64], objects, rejected, rejected_count, carried)
    frame.kinematics = kinematics
    return frame


class _Writer:
    """CDR pieces and the position after them (alignment counts from the end of the header)."""

    def __init__(self) -> None:
        self.parts = [ENCAPSULATION]
        self.pos = 4

    def put(self, data: bytes) -> None:
        self.parts.append(data)
        self.pos += len(data)

    def align(self, n: int) -> None:
        pad = (-(self.pos - 4)) % n
        if pad:
            self.put(ZEROS[:pad])

    def u32(self, value: int) -> None:
        self.align(4)
        self.put(_U32.pack(value))

    def header(self, stamp_ns: int, frame_id: str) -> None:
        text = frame_id.encode()
        self.put(_STAMP.pack(*divmod(stamp_ns, 1_000_000_000)) + _U32.pack(len(text) + 1) + text + b"\0")

    def finish(self) -> bytes:
        return b"".join(self.parts)


def _paths_sequence_bytes(batch) -> int:
    """The bytes of each of a batch's `predicted_paths` sequences: its length, then per path its length, the
    poses (7 float64 each), time_step (8 bytes) and confidence (4), without padding (8-aligned poses)."""
    modes, steps = batch.xy.shape[1:3]
    return 4 + modes * (4 + 56 * steps + 12)


class PayloadBuffer:
    """A byte buffer reused from payload to payload, grown to the largest asked of it: a fresh 0.7 MB one per
    frame (64 objects) costs its page faults, about as much as the encoding. One encoding at a time."""

    def __init__(self) -> None:
        self._bytes = np.empty(0, dtype=np.uint8)

    def take(self, size: int) -> np.ndarray:
        """The first size bytes (their contents left from earlier payloads)."""
        if len(self._bytes) < size:
            self._bytes = np.empty(max(size, 2 * len(self._bytes)), dtype=np.uint8)
        return self._bytes[:size]


def _predicted_header(stamp_ns: int, frame_id: str, count: int) -> bytes:
    """The PredictedObjects payload up to its first object: the encapsulation, the header (stamp, frame_id) and
    the objects' count (4-aligned), as _Writer writes them."""
    text = frame_id.encode()
    head = ENCAPSULATION + _STAMP.pack(*divmod(stamp_ns, 1_000_000_000)) + _U32.pack(len(text) + 1) + text + b"\0"
    return head + ZEROS[:(-(len(head) - 4)) % 4] + _U32.pack(count)


def encode_predicted_objects(prediction: PredictionFrame, frame: PerceptionFrame, batches: list | None = None,
                             buffer: PayloadBuffer | None = None) -> bytes:
    """The PredictedObjects payload of a prediction of `frame` (decoded by decode_tracked_objects: its objects
    and their carried fields), its objects in the order of their frame rows. batches: the pipeline's
    PathBatch list (frame_rows (R,), prob (R, H), xy (R, H, T, 2)) holding every predicted object, so that
    prediction.objects are never made; None: from prediction.objects (in frame order), each a batch of one.
    One kernel call lays the records out (`record_layout`), one per batch writes its objects' whole records
    (carried head, paths, carried tail) into one buffer (buffer's, else a new one)."""
    if batches is None:
        index = {o.object_id: i for i, o in enumerate(frame.objects)}
        batches = [_ObjectBatch(obj, index[obj.object_id]) for obj in prediction.objects]
    batch_rows = [np.asarray(batch.frame_rows, dtype=np.int64) for batch in batches]
    rows = np.concatenate(batch_rows) if batches else np.zeros(0, dtype=np.int64)  # batch after batch
    batch_ends = np.fromiter(accumulate(map(len, batch_rows)), dtype=np.int64, count=len(batch_rows))
    batch_paths_bytes = np.array([_paths_sequence_bytes(batch) for batch in batches], dtype=np.int64)
    count = len(rows)
    slots, at, placed_rows = np.empty((3, count), dtype=np.int64)
    parts = np.empty((count, 4), dtype=np.int64)
    header = _predicted_header(frame.stamp_ns, frame.frame_id, count)
    size = record_layout(rows, batch_ends, batch_paths_bytes, frame.carried.parts, len(header), slots, parts, at,
                         placed_rows)
    payload = (buffer or PayloadBuffer()).take(size)
    payload[:len(header)] = np.frombuffer(header, dtype=np.uint8)
    start, first = frame.object_kinematics(), 0
    for batch, end in zip(batches, batch_ends.tolist()):
        if end > first:
            xy = np.ascontiguousarray(batch.xy, dtype=np.float64)
            prob = np.ascontiguousarray(np.asarray(batch.prob, dtype=np.float64).reshape(xy.shape[:2]))
            write_predicted_objects(payload.view(np.uint32), frame.carried.words, slots[first:end], at, parts,
                                    KINEMATICS_BYTES // 4, xy, prob, start, placed_rows, frame.carried.z, MIN_STEP_M,
                                    TIME_STEP_NS)
        first = end
    return payload.tobytes()


class _ObjectBatch:
    """One predicted object (frame row `row`) as a batch of one (its modes' probabilities and xy stacked)."""

    def __init__(self, obj, row: int) -> None:
        self.frame_rows = np.array([row], dtype=np.int64)
        self.prob = np.array([[m.prob for m in obj.modes]], dtype=np.float64)
        self.xy = np.stack([m.xy for m in obj.modes])[None] if obj.modes else np.zeros((1, 0, 0, 2))


def uuid_of(object_id: str) -> bytes:
    """16 UUID bytes for an object id: its own bytes when it is 32 hex digits, else a digest of it (sim)."""
    if len(object_id) == 32:
        try:
            return bytes.fromhex(object_id)
        except ValueError:
            pass
    return hashlib.blake2b(object_id.encode(), digest_size=16).digest()


def encode_tracked_objects(frame: PerceptionFrame, z: float = 0.0) -> bytes:
    """The TrackedObjects payload of a perception frame (sim): each object with one classification of
    probability 1, its pose with the heading's quaternion, its map-frame velocity as the object-frame twist
    (NaN stays NaN), zero covariances and acceleration, orientation available, not stationary, a bounding
    box of its length and width."""
    w = _Writer()
    w.header(frame.stamp_ns, frame.frame_id)
    w.u32(len(frame.objects))
    for obj in frame.objects:
        c, s = math.cos(obj.heading), math.sin(obj.heading)
        kinematics = np.zeros(KINEMATICS_DOUBLES, dtype="<f8")
        kinematics[:7] = (obj.x, obj.y, z, 0.0, 0.0, math.sin(0.5 * obj.heading), math.cos(0.5 * obj.heading))
        kinematics[43:45] = (c * obj.vx + s * obj.vy, -s * obj.vx + c * obj.vy)
        w.put(uuid_of(obj.object_id))
        w.align(4)
        w.put(_F32.pack(1.0) + _U32.pack(1) + _CLASS.pack(LABEL_OF_CLASS.get(obj.object_class, 0), 1.0))
        w.align(8)
        w.put(kinematics.tobytes() + bytes((AVAILABLE, 0, BOUNDING_BOX)))
        w.u32(0)  # footprint points
        w.align(8)
        w.put(_DIMS.pack(obj.length, obj.width, DEFAULT_HEIGHT_M))
    return w.finish()


class AutowareCodec:
    """The pipeline's codec of the `autoware` interface (pipeline.InterfaceCodec): a frame's seq is serve's
    arrival index of its TrackedObjects; its payloads are written in one PayloadBuffer (a pipeline encodes
    one frame at a time)."""

    def __init__(self) -> None:
        self._buffer = PayloadBuffer()

    def decode(self, received, limits) -> PerceptionFrame:
        return decode_tracked_objects(received.raw, limits.max_frame_bytes, limits.max_objects, received.rx_index)

    def encode(self, prediction: PredictionFrame, frame: PerceptionFrame, batches: list) -> bytes:
        return encode_predicted_objects(prediction, frame, batches, self._buffer)
