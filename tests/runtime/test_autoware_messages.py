"""The Autoware interface's types and CDR codec against independent implementations: REP-2011 and published
hashes, rosbags' CDR serialiser (byte for byte), mcap-ros2-support's decoder, and the field mapping."""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import struct

import numpy as np
import pytest

from edge_pred.errors import MalformedFrame
from edge_pred.runtime.autoware import messages as aw
from edge_pred.runtime.autoware.types import (
    PREDICTED_OBJECTS,
    TRACKED_OBJECTS,
    dds_type_name,
    message_definition,
    type_hash,
    type_store,
)
from edge_pred.runtime.messages import (
    MAX_ABS_COORDINATE_M,
    MAX_ABS_SPEED_MPS,
    PerceptionFrame,
    PerceptionObject,
    PredictedMode,
    PredictedObject,
    PredictionFrame,
)
from tests.runtime import ros2_client

T = type_store().types


def test_type_hashes_of_standard_types_match_the_published_values():
    for name, published in ros2_client.PUBLISHED_HASHES.items():
        assert type_hash(name) == published == ros2_client.rihs01(name)


def test_autoware_type_hashes_match_an_independent_rep2011_implementation_of_the_shared_definitions():
    for name in (TRACKED_OBJECTS, PREDICTED_OBJECTS, "autoware_perception_msgs/msg/PredictedPath"):
        assert type_hash(name) == ros2_client.rihs01(name)
        assert type_hash(name).startswith("RIHS01_") and len(type_hash(name)) == 7 + 64
    assert dds_type_name(TRACKED_OBJECTS) == "autoware_perception_msgs::msg::dds_::TrackedObjects_"


def test_the_schema_text_names_every_dependency_once():
    text = message_definition(PREDICTED_OBJECTS)
    assert text.count("MSG: autoware_perception_msgs/PredictedPath\n") == 1
    assert "MSG: geometry_msgs/Pose\n" in text and "MSG: unique_identifier_msgs/UUID\n" in text


def rosbags_tracked(rng, n: int, frame_id: str = "map"):
    """A rosbags TrackedObjects of n objects with varied classification lists, shapes and footprints."""
    cov = lambda: rng.normal(size=36)
    v3 = lambda a, b, c: T["geometry_msgs/msg/Vector3"](x=a, y=b, z=c)
    objects = []
    for i in range(n):
        yaw = rng.uniform(-math.pi, math.pi)
        labels = rng.integers(0, 12, size=rng.integers(0, 4))
        probs = rng.uniform(0.1, 1.0, size=len(labels)).astype(np.float32)
        points = [T["geometry_msgs/msg/Point32"](x=float(a), y=float(b), z=0.0) for a, b in rng.normal(size=(rng.integers(0, 5), 2))]
        objects.append(T["autoware_perception_msgs/msg/TrackedObject"](
            object_id=T["unique_identifier_msgs/msg/UUID"](uuid=rng.integers(0, 256, 16).astype(np.uint8)),
            existence_probability=float(rng.uniform()),
            classification=[T["autoware_perception_msgs/msg/ObjectClassification"](label=int(l), probability=float(p))
                            for l, p in zip(labels, probs)],
            kinematics=T["autoware_perception_msgs/msg/TrackedObjectKinematics"](
                pose_with_covariance=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=float(rng.uniform(-1e4, 1e4)), y=float(rng.uniform(-1e4, 1e4)), z=float(rng.normal())),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))),
                    covariance=cov()),
                twist_with_covariance=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=v3(*rng.normal(size=3) * 5), angular=v3(*rng.normal(size=3))), covariance=cov()),
                acceleration_with_covariance=T["geometry_msgs/msg/AccelWithCovariance"](
                    accel=T["geometry_msgs/msg/Accel"](linear=v3(*rng.normal(size=3)), angular=v3(*rng.normal(size=3))), covariance=cov()),
                orientation_availability=2, is_stationary=bool(i % 2)),
            shape=T["autoware_perception_msgs/msg/Shape"](type=aw.BOUNDING_BOX, footprint=T["geometry_msgs/msg/Polygon"](points=points),
                                                          dimensions=v3(float(rng.uniform(1, 10)), float(rng.uniform(1, 3)), 1.7)),
        ))
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=123_456_789), frame_id=frame_id)
    return T[TRACKED_OBJECTS](header=header, objects=objects)


@pytest.mark.parametrize("frame_id", ["map", "", "a_longer_frame_id"])
def test_tracked_objects_from_rosbags_decode_to_the_mapped_fields(frame_id):
    msg = rosbags_tracked(np.random.default_rng(len(frame_id)), 12, frame_id)
    frame = aw.decode_tracked_objects(type_store().serialize_cdr(msg, TRACKED_OBJECTS), 10**7, 1000, seq=5)
    assert (frame.stamp_ns, frame.seq, frame.frame_id, frame.rejected_count) == (1_700_000_000_123_456_789, 5, frame_id, 0)
    assert len(frame.objects) == len(frame.carried) == 12
    for src, obj, carried in zip(msg.objects, frame.objects, frame.carried):
        k = src.kinematics
        assert obj.object_id == bytes(src.object_id.uuid).hex() and carried.uuid == bytes(src.object_id.uuid)
        label = max(src.classification, key=lambda c: c.probability).label if src.classification else 0
        assert obj.object_class == aw.class_of_label(label)
        q = k.pose_with_covariance.pose.orientation
        yaw = 2 * math.atan2(q.z, q.w)
        assert math.isclose(math.remainder(obj.heading - yaw, 2 * math.pi), 0.0, abs_tol=1e-9)
        t = k.twist_with_covariance.twist.linear
        assert obj.vx == pytest.approx(math.cos(yaw) * t.x - math.sin(yaw) * t.y, abs=1e-9)
        assert obj.vy == pytest.approx(math.sin(yaw) * t.x + math.cos(yaw) * t.y, abs=1e-9)
        assert (obj.x, obj.y, carried.z) == (k.pose_with_covariance.pose.position.x, k.pose_with_covariance.pose.position.y,
                                              k.pose_with_covariance.pose.position.z)
        assert (obj.length, obj.width) == (src.shape.dimensions.x, src.shape.dimensions.y)


def predicted_from(frame: PerceptionFrame, rng, modes: int = 3) -> PredictionFrame:
    objects = []
    for o in frame.objects:
        probs = rng.dirichlet(np.ones(modes))
        xy = np.array([o.x, o.y]) + np.cumsum(rng.normal(size=(modes, 30, 2)), axis=1)
        objects.append(PredictedObject(o.object_id, False, [PredictedMode(round(float(p), 6), None, xy[m], np.zeros((30, 3)))
                                                            for m, p in enumerate(probs)]))
    return PredictionFrame(frame.stamp_ns, frame.seq, "sha", 0.1, 1.0, objects)


def test_predicted_objects_are_byte_identical_to_rosbags_serialising_the_same_message():
    rng = np.random.default_rng(1)
    msg = rosbags_tracked(rng, 9)
    frame = aw.decode_tracked_objects(type_store().serialize_cdr(msg, TRACKED_OBJECTS), 10**7, 1000, seq=0)
    payload = aw.encode_predicted_objects(predicted_from(frame, rng), frame)
    decoded = type_store().deserialize_cdr(payload, PREDICTED_OBJECTS)
    assert type_store().serialize_cdr(decoded, PREDICTED_OBJECTS) == payload
    assert decoded.header == msg.header
    for src, out in zip(msg.objects, decoded.objects):
        assert bytes(out.object_id.uuid) == bytes(src.object_id.uuid) and out.shape.type == src.shape.type
        assert out.classification == src.classification or [(c.label, c.probability) for c in out.classification] == \
            [(c.label, c.probability) for c in src.classification]
        np.testing.assert_array_equal(out.kinematics.initial_pose_with_covariance.covariance, src.kinematics.pose_with_covariance.covariance)
        assert out.kinematics.initial_twist_with_covariance.twist == src.kinematics.twist_with_covariance.twist
        assert out.kinematics.initial_acceleration_with_covariance.accel == src.kinematics.acceleration_with_covariance.accel
        assert len(out.shape.footprint.points) == len(src.shape.footprint.points)


def test_predicted_paths_hold_the_modes_poses_with_their_headings_and_confidences():
    rng = np.random.default_rng(2)
    frame = aw.decode_tracked_objects(type_store().serialize_cdr(rosbags_tracked(rng, 4), TRACKED_OBJECTS), 10**7, 1000, seq=0)
    prediction = predicted_from(frame, rng)
    decoded = type_store().deserialize_cdr(aw.encode_predicted_objects(prediction, frame), PREDICTED_OBJECTS)
    for obj, src, out in zip(frame.objects, prediction.objects, decoded.objects):
        assert [p.confidence for p in out.kinematics.predicted_paths] == pytest.approx([m.prob for m in src.modes], abs=1e-7)
        for mode, path in zip(src.modes, out.kinematics.predicted_paths):
            assert (len(path.path), path.time_step.sec, path.time_step.nanosec) == (30, 0, 100_000_000)
            xy = np.array([[p.position.x, p.position.y] for p in path.path])
            np.testing.assert_array_equal(xy, mode.xy)
            yaw = np.array([2 * math.atan2(p.orientation.z, p.orientation.w) for p in path.path])
            d = np.diff(np.vstack([[obj.x, obj.y], xy]), axis=0)
            np.testing.assert_allclose(np.cos(yaw), d[:, 0] / np.hypot(*d.T), atol=1e-9)
            np.testing.assert_allclose(np.sin(yaw), d[:, 1] / np.hypot(*d.T), atol=1e-9)


def test_a_standing_object_keeps_its_own_heading_along_its_path():
    frame = aw.decode_tracked_objects(type_store().serialize_cdr(rosbags_tracked(np.random.default_rng(4), 1), TRACKED_OBJECTS),
                                      10**7, 1000, seq=0)
    obj = frame.objects[0]
    xy = np.tile([[obj.x, obj.y]], (30, 1))
    xy[20:] += [[0.0, 1.0]]  # it sets off northwards at step 20
    mode = PredictedMode(1.0, None, xy, np.zeros((30, 3)))
    prediction = PredictionFrame(frame.stamp_ns, 0, "sha", 0.1, 1.0, [PredictedObject(obj.object_id, False, [mode])])
    decoded = type_store().deserialize_cdr(aw.encode_predicted_objects(prediction, frame), PREDICTED_OBJECTS)
    yaw = np.array([2 * math.atan2(p.orientation.z, p.orientation.w) for p in decoded.objects[0].kinematics.predicted_paths[0].path])
    np.testing.assert_allclose(yaw[:20], obj.heading)
    np.testing.assert_allclose(yaw[20:], math.pi / 2)


def libm(name: str, arguments: int) -> np.vectorize:
    """The C library's function, element by element (NaN bits included), as the kernels call it: numpy's float64
    loops call it too on an AVX2 host, but may use other implementations a few ulp apart elsewhere (SVML on
    AVX-512), so the byte-for-byte references use libm itself."""
    function = getattr(ctypes.CDLL(ctypes.util.find_library("m")), name)
    function.restype, function.argtypes = ctypes.c_double, [ctypes.c_double] * arguments
    return np.vectorize(function, otypes=[np.float64])


libm_atan2, libm_sin, libm_cos = libm("atan2", 2), libm("sin", 1), libm("cos", 1)


def reference_headings(xy: np.ndarray, start: np.ndarray, start_yaw: np.ndarray) -> np.ndarray:
    """The module docstring's heading rule in numpy (libm's atan2), as the encoder had it before its kernel (ed6148b)."""
    previous = np.concatenate([start[..., None, :], xy[..., :-1, :]], axis=-2)
    d = xy - previous
    raw = libm_atan2(d[..., 1], d[..., 0])
    moving = np.hypot(d[..., 0], d[..., 1]) >= aw.MIN_STEP_M
    last = np.maximum.accumulate(np.where(moving, np.arange(xy.shape[-2]), -1), axis=-1)
    held = np.take_along_axis(raw, np.maximum(last, 0), axis=-1)
    return np.where(last >= 0, held, start_yaw[..., None])


HALF_TURN_TOLERANCE = 5e-16  # |orientation z, w - libm's sin, cos of half the atan2|: 2.3e-16 measured, 2 ulp of 1 here


def reference_encoding(prediction: PredictionFrame, frame: PerceptionFrame, batches) -> tuple[bytes, np.ndarray]:
    """PredictedObjects in numpy and struct, one object and one path at a time (the encoder before its kernel),
    the orientations libm's sin and cos of half the atan2; and a mask of the payload's bytes that are the poses'
    orientation z and w."""
    index = {o.object_id: i for i, o in enumerate(frame.objects)}
    paths = {}
    for batch in batches:
        for r, row in enumerate(np.asarray(batch.frame_rows).tolist()):
            obj, carried = frame.objects[row], frame.carried[row]
            object_id = obj.object_id
            xy = np.asarray(batch.xy[r], dtype=np.float64)
            modes, steps = xy.shape[:2]
            half = 0.5 * reference_headings(xy, np.tile([obj.x, obj.y], (modes, 1)), np.full(modes, obj.heading))
            parts = [struct.pack("<I", modes)]
            orientation = np.zeros((steps, 7), dtype=np.bool_)
            orientation[:, 5:] = True
            masks = [np.zeros(4, dtype=np.bool_)]
            for h in range(modes):
                poses = np.stack([xy[h, :, 0], xy[h, :, 1], np.full(steps, carried.z), np.zeros(steps), np.zeros(steps),
                                  libm_sin(half[h]), libm_cos(half[h])], axis=-1)
                parts += [struct.pack("<I", steps), poses.astype("<f8").tobytes(),
                          struct.pack("<iIf", 0, 100_000_000, np.asarray(batch.prob, dtype=np.float64)[r, h])]
                masks += [np.zeros(4, dtype=np.bool_), np.repeat(orientation.ravel(), 8), np.zeros(12, dtype=np.bool_)]
            paths[object_id] = b"".join(parts), np.concatenate(masks)
    text = frame.frame_id.encode()
    out = [aw.ENCAPSULATION, struct.pack("<iII", *divmod(frame.stamp_ns, 1_000_000_000), len(text) + 1) + text + b"\0"]
    out.append(bytes(-(len(out[1])) % 4) + struct.pack("<I", len(prediction.objects)))
    pos = sum(map(len, out))
    masks = [np.zeros(pos, dtype=np.bool_)]
    for k, obj in enumerate(prediction.objects):
        carried = frame.carried[index[obj.object_id]]
        head = carried.head
        if k == 0 and (pos - 4) % 8:
            head = head[:-aw.KINEMATICS_BYTES] + bytes(4) + head[-aw.KINEMATICS_BYTES:]
        path, mask = paths[obj.object_id]
        out += [head, path, carried.tail]
        masks += [np.zeros(len(head), dtype=np.bool_), mask, np.zeros(len(carried.tail), dtype=np.bool_)]
    return b"".join(out), np.concatenate(masks)


def assert_is_the_reference(payload: bytes, reference: tuple[bytes, np.ndarray]) -> None:
    """payload is reference_encoding's byte for byte but for the orientations' z and w: those within
    HALF_TURN_TOLERANCE of the reference's, with its signs (the encoder's half-angle unit vector, not atan2)."""
    expected, orientation = reference
    got, want = np.frombuffer(payload, dtype=np.uint8), np.frombuffer(expected, dtype=np.uint8)
    assert len(got) == len(want)
    np.testing.assert_array_equal(got[~orientation], want[~orientation])
    got_zw, want_zw = got[orientation].view("<f8"), want[orientation].view("<f8")
    np.testing.assert_allclose(got_zw, want_zw, rtol=0.0, atol=HALF_TURN_TOLERANCE)
    np.testing.assert_array_equal(np.signbit(got_zw), np.signbit(want_zw))


def test_the_kernels_encoding_is_the_reference_short_steps_no_modes_and_several_batches_included():
    from edge_pred.runtime.pipeline.records import PathBatch

    rng = np.random.default_rng(5)
    codec = aw.AutowareCodec()  # its buffer reused: no byte left from the previous payload
    for frame_id in ("map", "odom"):  # the first object starts 4 mod 8 (its kinematics padded), then 8-aligned
        msg = rosbags_tracked(rng, 9)
        msg.header.frame_id = frame_id
        frame = aw.decode_tracked_objects(type_store().serialize_cdr(msg, TRACKED_OBJECTS), 10**7, 1000, seq=0)
        prediction = predicted_from(frame, rng, modes=6)
        for start, obj in zip(frame.objects, prediction.objects[:3]):  # standing, creeping under MIN_STEP_M, off
            for m in obj.modes:
                m.xy[:] = [start.x, start.y]
                m.xy[10:20] += np.cumsum(rng.uniform(-0.004, 0.004, size=(10, 2)), axis=0)
                m.xy[25:] += rng.normal(size=2)
        prediction.objects[3].modes = []
        modes_of = {8: 6, 0: 6, 2: 6, 1: 1, 5: 1, 3: 0, 4: 2, 6: 2, 7: 2}  # four batches: 6, 1, 0 and 2 modes
        batched = PredictionFrame(prediction.stamp_ns, 0, "sha", 0.1, 1.0, [
            PredictedObject(o.object_id, False, o.modes[:modes_of[i]]) for i, o in enumerate(prediction.objects)])
        batches = []
        for rows in ((8, 0, 2), (1, 5), (3,), (4, 6, 7)):
            objs = [batched.objects[i] for i in rows]
            xy = np.stack([[m.xy for m in o.modes] for o in objs]) if objs[0].modes else np.zeros((len(rows), 0, 0, 2))
            batches.append(PathBatch([o.object_id for o in objs], False, np.array([[m.prob for m in o.modes] for o in objs]),
                                     *_lane_index(objs), xy, np.zeros(0), np.array(rows)))
        single = [aw._ObjectBatch(obj, row) for row, obj in enumerate(prediction.objects)]
        assert_is_the_reference(aw.encode_predicted_objects(prediction, frame), reference_encoding(prediction, frame, single))
        assert_is_the_reference(aw.encode_predicted_objects(batched, frame, batches), reference_encoding(batched, frame, batches))
        assert_is_the_reference(codec.encode(batched, frame, batches), reference_encoding(batched, frame, batches))
        type_store().deserialize_cdr(aw.encode_predicted_objects(batched, frame, batches), PREDICTED_OBJECTS)


def test_the_orientations_are_libms_half_atan2_near_pi_on_the_axes_for_short_far_and_infinite_steps():
    """Where the half-angle unit vector and libm's sin / cos of half the atan2 differ most: steps westwards and
    eastwards off the axis by 1e-20 to 1e-3 rad to either side (the cosine near +-pi), along the axes, barely
    over MIN_STEP_M, a million metres out, and an infinite coordinate and a NaN (atan2 taken, or no heading)."""
    rng = np.random.default_rng(7)
    frame = aw.decode_tracked_objects(type_store().serialize_cdr(rosbags_tracked(rng, 1), TRACKED_OBJECTS), 10**7, 1000, seq=0)
    t = np.arange(30)
    off_axis = np.where(t % 2, 1.0, -1.0) * np.geomspace(1e-20, 1e-3, 30)  # the y of steps 0.5 m along x
    xy = np.zeros((6, 30, 2))
    xy[0] = np.stack([-0.5 * t, off_axis], axis=-1)  # westwards: dy = +-2e-20 ... 2e-3, and exactly 0 where y repeats
    xy[0, 20:25, 1] = xy[0, 19, 1]
    xy[1] = np.stack([0.5 * t, off_axis], axis=-1)  # eastwards
    xy[2] = np.stack([off_axis, np.where(t < 15, 0.5 * t, 7.0 - 0.5 * (t - 15))], axis=-1)  # north, then south
    turns = rng.uniform(-math.pi, math.pi, 30)
    xy[3] = np.cumsum(aw.MIN_STEP_M * (1 + 1e-9) * np.stack([np.cos(turns), np.sin(turns)], axis=-1), axis=0)
    xy[4] = [1.2e6, -3.4e6] + np.cumsum(rng.normal(size=(30, 2)) * rng.choice([0.0, 1.0], size=(30, 2)), axis=0)
    xy[5] = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    xy[5, 10], xy[5, 20] = (math.inf, 1.0), (math.nan, 0.0)
    mode = [PredictedMode(1 / 6, None, xy[h], np.zeros((30, 3))) for h in range(6)]
    prediction = PredictionFrame(frame.stamp_ns, 0, "sha", 0.1, 1.0, [PredictedObject(frame.objects[0].object_id, False, mode)])
    single = [aw._ObjectBatch(prediction.objects[0], 0)]
    assert_is_the_reference(aw.encode_predicted_objects(prediction, frame), reference_encoding(prediction, frame, single))


def _lane_index(objs) -> tuple[np.ndarray, list[str]]:
    """PathBatch's lane_index (R, H) and lane_names of the objects' modes (all with as many modes)."""
    names = sorted({m.lane_id for o in objs for m in o.modes if m.lane_id is not None})
    index = [[names.index(m.lane_id) if m.lane_id is not None else -1 for m in o.modes] for o in objs]
    return np.array(index, dtype=np.int64).reshape(len(objs), -1), names


def test_the_batched_encoding_equals_the_encoding_object_by_object():
    from edge_pred.runtime.pipeline.records import PathBatch

    rng = np.random.default_rng(3)
    frame = aw.decode_tracked_objects(type_store().serialize_cdr(rosbags_tracked(rng, 6), TRACKED_OBJECTS), 10**7, 1000, seq=0)
    prediction = predicted_from(frame, rng)
    batches = []
    for rows in ((4, 0, 2), (1, 3, 5)):
        objs = [prediction.objects[i] for i in rows]
        batches.append(PathBatch([o.object_id for o in objs], False, np.array([[m.prob for m in o.modes] for o in objs]),
                                 *_lane_index(objs), np.stack([[m.xy for m in o.modes] for o in objs]), np.zeros(0), np.array(rows)))
    assert aw.encode_predicted_objects(prediction, frame, batches) == aw.encode_predicted_objects(prediction, frame)


def test_sims_tracked_objects_decode_in_mcap_ros2_support_and_back_to_the_same_objects():
    objects = [PerceptionObject("17", "vehicle", 100.5, -20.25, 0.7, 5.0, 1.0, 4.6, 1.9),
               PerceptionObject("p1", "pedestrian", 3.0, 4.0, -2.0, math.nan, math.nan, 0.6, 0.6)]
    payload = aw.encode_tracked_objects(PerceptionFrame(1_700_000_000_500_000_000, 3, "map", objects))
    _, decode = ros2_client.codec(TRACKED_OBJECTS)
    msg = decode(payload)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1_700_000_000, 500_000_000, "map")
    assert [c.label for o in msg.objects for c in o.classification] == [1, 7]
    assert bytes(msg.objects[0].object_id.uuid) == aw.uuid_of("17")
    back = aw.decode_tracked_objects(payload, 10**6, 100, seq=3)
    for a, b in zip(objects, back.objects):
        assert (b.object_class, b.length, b.width) == (a.object_class, a.length, a.width)
        assert (b.x, b.y) == (a.x, a.y) and b.heading == pytest.approx(a.heading, abs=1e-12)
    assert (back.objects[0].vx, back.objects[0].vy) == pytest.approx((5.0, 1.0), abs=1e-12)
    assert math.isnan(back.objects[1].vx) and math.isnan(back.objects[1].vy)  # an unknown velocity stays unknown


def one_object_payload(**changes) -> bytes:
    """Two objects, the first with the given kinematics doubles changed (k<index>: value)."""
    objects = [PerceptionObject("a", "vehicle", 1.0, 2.0, 0.5, 1.0, 0.0, 4.5, 1.8),
               PerceptionObject("b", "vehicle", 5.0, 5.0, 0.0, 0.0, 0.0, 4.5, 1.8)]
    payload = bytearray(aw.encode_tracked_objects(PerceptionFrame(0, 0, "map", objects)))
    layout = aw._scan(bytes(payload), 24, 2)  # objects start after the header ("map") and their count
    for index, value in changes.items():
        at = int(layout.kinematics[0]) + 8 * int(index[1:])
        payload[at:at + 8] = np.float64(value).tobytes()
    return bytes(payload)


@pytest.mark.parametrize(("changes", "reason"), [
    ({"k0": math.nan}, "position (nan, 2.0) out of range"),
    ({"k1": 2e7}, "out of range"),
    ({"k5": 0.0, "k6": 0.0}, "zero quaternion"),
    ({"k6": math.inf}, "orientation is not finite"),
    ({"k43": 500.0}, "twist (500.0, "),
])
def test_an_unusable_object_is_rejected_alone(changes, reason):
    frame = aw.decode_tracked_objects(one_object_payload(**changes), 10**6, 100, seq=0)
    assert [o.object_id for o in frame.objects] == [aw.uuid_of("b").hex()] and frame.rejected_count == 1
    assert reason in frame.rejected[0]


def test_a_duplicated_uuid_is_rejected_and_objects_over_the_cap_are_counted():
    objects = [PerceptionObject(str(i % 3), "vehicle", float(i), 0.0, 0.0, 0.0, 0.0, 4.5, 1.8) for i in range(6)]
    frame = aw.decode_tracked_objects(aw.encode_tracked_objects(PerceptionFrame(0, 0, "map", objects)), 10**6, 4, seq=0)
    assert len(frame.objects) == 3 and frame.rejected_count == 1 + 2
    assert "duplicate UUID" in frame.rejected[0] and "over the 4-object cap" in frame.rejected[-1]


def test_truncated_or_foreign_payloads_are_refused_whole():
    payload = aw.encode_tracked_objects(PerceptionFrame(0, 0, "map", [PerceptionObject("a", "vehicle", 1.0, 2.0, 0.0, 1.0, 0.0, 4.5, 1.8)]))
    for cut in (0, 3, 11, 20, 40, len(payload) - 1):
        with pytest.raises(MalformedFrame):
            aw.decode_tracked_objects(payload[:cut], 10**6, 100, seq=0)
    with pytest.raises(MalformedFrame, match="not little-endian CDR"):
        aw.decode_tracked_objects(b"\x00\x00\x00\x00" + payload[4:], 10**6, 100, seq=0)
    huge = bytearray(payload)
    huge[20:24] = (10**8).to_bytes(4, "little")  # the object count after "map\0"
    with pytest.raises(MalformedFrame, match="do not fit"):
        aw.decode_tracked_objects(bytes(huge), 10**6, 100, seq=0)
    with pytest.raises(MalformedFrame, match="over the 100-byte cap"):
        aw.decode_tracked_objects(payload, 100, 100, seq=0)


def _reference_scan(raw: bytes, pos: int, n: int) -> tuple:
    """The object-by-object walk (struct) that `kernels.cdr.scan_tracked_objects` replaced, and the doubles it
    then gathered: (labels, heads, tails, types, footprints, kinematics starts, the pose, twist and dimensions'
    float64 bytes)."""
    size, unpack = len(raw), aw._U32.unpack_from
    labels, heads, tails, types, footprints, kin_at, dims_at = [], [], [], [], [], [], []
    try:
        for _ in range(n):
            (n_class,) = unpack(raw, pos + 20)
            if 8 * n_class > size - pos:
                raise MalformedFrame(f"classification: {n_class} elements do not fit in the {size}-byte payload")
            end_class = pos + 24 + 8 * n_class
            k = end_class + (-(end_class - 4)) % 8
            label, best = (raw[pos + 24], 0.0) if n_class == 1 else (0, -math.inf)
            for c in range(n_class if n_class > 1 else 0):
                lab, prob = aw._CLASS.unpack_from(raw, pos + 24 + 8 * c)
                if prob > best:
                    label, best = lab, prob
            labels.append(label)
            heads.append(raw[pos:end_class] + raw[k:k + aw.KINEMATICS_BYTES])
            kin_at.append(k)
            (n_points,) = unpack(raw, k + aw.KINEMATICS_BYTES + 4)
            if 12 * n_points > size - pos:
                raise MalformedFrame(f"shape.footprint.points: {n_points} elements do not fit in the {size}-byte payload")
            points_at = k + aw.KINEMATICS_BYTES + 8
            end_points = points_at + 12 * n_points
            pos = end_points + 4 * (n_points % 2)
            dims_at.append(pos)
            shape_type = raw[k + aw.KINEMATICS_BYTES + 2]
            tails.append(bytes((shape_type, 0, 0, 0)) + raw[points_at - 4:end_points] + aw.ZEROS[:4 * (1 - n_points % 2)]
                         + raw[pos:pos + 24])
            types.append(shape_type)
            footprints.append(raw[points_at:end_points])
            pos += 24
    except (struct.error, IndexError):
        raise MalformedFrame(f"truncated CDR: the {n} objects do not fit in the {size}-byte payload") from None
    if pos > size:
        raise MalformedFrame(f"truncated CDR: {n} objects need {pos} bytes, the payload has {size}")
    doubles = lambda at, offset, count: np.array([struct.unpack_from(f"<{count}d", raw, a + offset) for a in at]).reshape(-1, count)
    numbers = (doubles(kin_at, 0, 7), doubles(kin_at, aw.TWIST_OFFSET, 2), doubles(dims_at, 0, 2))
    return labels, heads, tails, types, footprints, kin_at, *(a.tobytes() for a in numbers)


def _scanned(scan, raw: bytes, pos: int, n: int) -> tuple:
    """scan's answer, or the reason it refused the payload with."""
    try:
        out = scan(raw, pos, n)
    except MalformedFrame as exc:
        return ("refused", exc.reason)
    if isinstance(out, aw._Scan):
        out = (out.labels, [c.head for c in out.carried], [c.tail for c in out.carried], out.types,
               [out.footprint(i) for i in range(len(out.labels))],
               out.kinematics.tolist(),
               *(np.ascontiguousarray(a).tobytes() for a in (out.pose, out.twist, out.dims)))
    return out


def test_the_scan_kernel_walks_any_payload_as_the_struct_walk_did():
    """Classification lists of 0 to 3 (ties and float32 probabilities), footprints of 0 to 4 points, the
    payload cut anywhere, bytes flipped, counts claimed beyond the objects: the same parts or the same reason."""
    rng = np.random.default_rng(7)
    checked = refused = 0
    for trial in range(40):
        msg = rosbags_tracked(rng, int(rng.integers(1, 6)))
        if trial % 4 == 0:  # a tie between two classifications: the first wins
            msg.objects[0].classification = [T["autoware_perception_msgs/msg/ObjectClassification"](label=l, probability=0.5)
                                                 for l in (3, 7)]
        raw = bytearray(type_store().serialize_cdr(msg, TRACKED_OBJECTS))
        pos, n = 24, len(msg.objects)  # after the header ("map") and the objects' count
        payloads = [bytes(raw[:cut]) for cut in rng.integers(pos, len(raw) + 1, size=6)] + [bytes(raw)]
        for _ in range(6):
            flipped = bytearray(raw)
            flipped[int(rng.integers(pos, len(raw)))] ^= int(rng.integers(1, 256))
            payloads.append(bytes(flipped))
        for payload in payloads:
            for count in (n, n + 1):
                expected = _scanned(_reference_scan, payload, pos, count)
                assert _scanned(aw._scan, payload, pos, count) == expected
                checked += 1
                refused += expected[0] == "refused"
    assert checked == 40 * 13 * 2 and 100 < refused < checked - 100


def reference_kinematics(numbers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The decoder's mapping of the scanned pose and twist in numpy (libm's trigonometry), as it had it before its
    kernel (f436cf3)."""
    pose, twist = numbers[:, :7], numbers[:, 7:9]
    x, y, qx, qy, qz, qw = pose[:, 0], pose[:, 1], pose[:, 3], pose[:, 4], pose[:, 5], pose[:, 6]
    with np.errstate(invalid="ignore", over="ignore"):
        yaw = libm_atan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
        c, s = libm_cos(yaw), libm_sin(yaw)
        vx, vy = c * twist[:, 0] - s * twist[:, 1], s * twist[:, 0] + c * twist[:, 1]
        unknown = np.isnan(twist).any(axis=1)
        ok = ((np.abs(pose[:, :2]) <= MAX_ABS_COORDINATE_M).all(axis=1) & np.isfinite(pose[:, 3:]).all(axis=1)
              & ((pose[:, 3:] ** 2).sum(axis=1) >= 1e-12) & (unknown | (np.hypot(vx, vy) <= MAX_ABS_SPEED_MPS)))
    vx[unknown], vy[unknown] = np.nan, np.nan
    return np.stack([x, y, yaw, vx, vy], axis=1), ok


def test_the_kinematics_kernel_maps_poses_and_twists_as_numpy_did_bit_for_bit():
    """Random poses and twists, a third of their values special (NaN, infinities, zeros, the limits); the
    kernel's answer for a frame: whether every object is usable and a bounding box of a size in range."""
    from edge_pred.kernels.cdr import map_frame_kinematics

    rng = np.random.default_rng(11)
    numbers = rng.normal(size=(4000, 11)) * 10.0 ** rng.integers(-7, 9, size=(4000, 11))
    specials = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e7, -1e7, 1e7 * (1 + 1e-15), 199.9, 200.0, 1e-7, 1e300])
    special = rng.random(numbers.shape) < 0.3
    numbers[special] = rng.choice(specials, size=int(special.sum()))
    layout = np.zeros((len(numbers), 9), dtype=np.int64)

    def mapped(numbers: np.ndarray, layout: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        kinematics, usable = np.empty((len(numbers), 5)), np.empty(len(numbers), dtype=np.bool_)
        plain = map_frame_kinematics(numbers, layout, kinematics, usable, MAX_ABS_COORDINATE_M, MAX_ABS_SPEED_MPS,
                                     aw.MAX_SIZE_M)
        return kinematics, usable, plain

    kinematics, usable, plain = mapped(numbers, layout)
    expected_kinematics, expected_usable = reference_kinematics(numbers)
    np.testing.assert_array_equal(usable, expected_usable)
    assert 0 < usable.sum() < len(usable) and not plain
    np.testing.assert_array_equal(kinematics.view(np.int64), expected_kinematics.view(np.int64))
    boxes = numbers[usable][:20].copy()
    boxes[:, 9:] = rng.uniform(0.5, 20.0, size=(20, 2))
    assert mapped(boxes, layout[:20])[2]
    for row, column, value in ((3, 9, 0.0), (5, 10, aw.MAX_SIZE_M * (1 + 1e-15)), (7, 9, np.nan), (19, 10, -1.0)):
        changed = boxes.copy()
        changed[row, column] = value
        assert not mapped(changed, layout[:20])[2]
    cylinder = layout[:20].copy()
    cylinder[4, 7] = aw.CYLINDER
    assert not mapped(boxes, cylinder)[2]
