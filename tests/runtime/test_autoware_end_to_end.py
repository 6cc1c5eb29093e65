"""serve in Autoware mode, driven by a ROS 2 client written from the rmw_zenoh and Autoware definitions only
(tests/runtime/ros2_client.py: its own key expressions, attachments, liveliness tokens and REP-2011 hashes,
mcap-ros2-support for the CDR), on loopback, with a real NGSIM scene and its lanelet map."""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge_pred.data.commonroad import load_commonroad
from edge_pred.runtime.zenoh_session import connect_config, open_session, wait_for_port
from tests.runtime import ros2_client as ros
from tests.runtime.conftest import serve_process, stop_serve

NGSIM = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "commonroad-ngsim"
SCENE = NGSIM / "Lankershim" / "USA_Lanker-2_16_T-1.xml"
STEPS = 40
DOMAIN = 7
TRACKED, PREDICTED = "autoware_perception_msgs/msg/TrackedObjects", "autoware_perception_msgs/msg/PredictedObjects"
TRACKED_TOPIC, PREDICTED_TOPIC = "/perception/object_recognition/tracking/objects", "/perception/object_recognition/objects"
T0_NS = 1_700_000_000_000_000_000
CLIENT_ZID_GID = bytes(range(16))


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "edge_pred.cli", *args]


def tracked_message(scene, t: int) -> dict:
    """The scene's objects observed at step t as a TrackedObjects (plain dicts, mcap-ros2-support's input)."""
    zero36 = [0.0] * 36
    vec = lambda x=0.0, y=0.0: {"x": float(x), "y": float(y), "z": 0.0}
    objects = []
    for a in np.flatnonzero(scene.valid[:, t]):
        yaw = float(scene.headings[a, t])
        vx, vy = scene.velocities[a, t]
        if not np.isfinite(vx):
            vx = vy = 0.0
        speed_along, speed_across = math.cos(yaw) * vx + math.sin(yaw) * vy, -math.sin(yaw) * vx + math.cos(yaw) * vy
        objects.append({
            "object_id": {"uuid": list(uuid_of(scene.agent_ids[a]))},
            "existence_probability": 1.0,
            "classification": [{"label": 1, "probability": 1.0}],
            "kinematics": {
                "pose_with_covariance": {"pose": {"position": {"x": float(scene.positions[a, t, 0]), "y": float(scene.positions[a, t, 1]), "z": 0.0},
                                                  "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}},
                                         "covariance": zero36},
                "twist_with_covariance": {"twist": {"linear": vec(speed_along, speed_across), "angular": vec()}, "covariance": zero36},
                "acceleration_with_covariance": {"accel": {"linear": vec(), "angular": vec()}, "covariance": zero36},
                "orientation_availability": 2, "is_stationary": False},
            "shape": {"type": 0, "footprint": {"points": []}, "dimensions": {"x": float(scene.sizes[a, 0]), "y": float(scene.sizes[a, 1]), "z": 1.5}},
        })
    stamp = T0_NS + t * 100_000_000
    return {"header": {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "map"}, "objects": objects}


def uuid_of(agent_id: str) -> bytes:
    return agent_id.encode().ljust(16, b"\0")[:16]


@pytest.fixture(scope="module")
def scene():
    if not SCENE.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"CI must have the shared NGSIM scenes under {NGSIM}")
        pytest.skip(f"the shared NGSIM scenes are not under {NGSIM}")
    return load_commonroad(SCENE)


def graph_tokens(session, deadline: float) -> list[str]:
    """The liveliness tokens of the domain, asked again until serve's publisher is among them or the deadline
    passes (serve declares its subscription first: on a loaded machine its publisher can follow a moment later)."""
    while True:
        tokens = [str(reply.ok.key_expr) for reply in session.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=5.0)]
        if any("/edge_pred" in t and t.split("/")[5] == "MP" for t in tokens) or time.monotonic() > deadline:
            return tokens
        time.sleep(0.1)


@pytest.fixture(scope="module")
def autoware_run(tmp_path_factory, served_model, loopback_zenoh, scene):
    """serve --config runtime/serve-autoware.toml on the NGSIM map; the client publishes STEPS frames and keeps
    what it receives: (predicted samples (payload, attachment), the sent messages by stamp, the graph tokens)."""
    folder = tmp_path_factory.mktemp("autoware")
    zenoh_config, port = loopback_zenoh
    config = folder / "serve.toml"
    repo = Path(__file__).resolve().parents[2]
    text = (repo / "runtime" / "serve-autoware.toml").read_text().replace("domain_id = 0 ", f"domain_id = {DOMAIN} ")
    config.write_text(text.replace('path = "../export/lane_attention.onnx"', f'path = "{served_model}"')
                      .replace('path = "demo_map.json"', f'path = "{SCENE}"').replace('dir = "logs"', f'dir = "{folder / "logs"}"'))
    encode, _ = ros.codec(TRACKED)
    received: list[tuple[bytes, bytes | None]] = []
    sent: dict[int, dict] = {}
    with serve_process(cli("serve", "--config", str(config), "--zenoh-config", str(zenoh_config), "--budget-ms", "1000",
                           "--duration", "120")) as serve:
        wait_for_port(port, 60)
        session = open_session(connect_config(zenoh_config))
        zid = str(session.zid())
        node = session.liveliness().declare_token(ros.liveliness_key(DOMAIN, zid, 0, 0, "NN", "autoware_client"))
        sub_token = session.liveliness().declare_token(ros.liveliness_key(DOMAIN, zid, 0, 1, "MS", "autoware_client", PREDICTED_TOPIC, PREDICTED))
        pub_token = session.liveliness().declare_token(ros.liveliness_key(DOMAIN, zid, 0, 2, "MP", "autoware_client", TRACKED_TOPIC, TRACKED))
        subscriber = session.declare_subscriber(
            ros.topic_key(DOMAIN, PREDICTED_TOPIC, PREDICTED),
            lambda s: received.append((s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else None)))
        publisher = session.declare_publisher(ros.topic_key(DOMAIN, TRACKED_TOPIC, TRACKED))
        deadline = time.monotonic() + 60
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        assert publisher.matching_status.matching, "serve never subscribed to the TrackedObjects key"
        tokens = graph_tokens(session, deadline)
        for t in range(STEPS):
            message = tracked_message(scene, t)
            sent[T0_NS + t * 100_000_000] = message
            publisher.put(encode(message), attachment=ros.attachment(t + 1, time.time_ns(), CLIENT_ZID_GID))
            time.sleep(0.1)
        time.sleep(1.5)
        for entity in (subscriber, publisher, node, sub_token, pub_token):
            entity.undeclare()
        session.close()
        output = stop_serve(serve)
    (folder / "serve.out").write_text(output)
    assert serve.returncode == 0, output
    return received, sent, tokens, folder


def test_predicted_objects_answer_the_tracked_objects_of_a_real_scene(autoware_run):
    received, sent, _, folder = autoware_run
    _, decode = ros.codec(PREDICTED)
    # a loaded runner may supersede a few frames (stale, by rule); serve's own counts say which, if too many
    assert len(received) >= STEPS * 0.8, (len(received), (folder / "serve.out").read_text()[-3000:])
    sequences = []
    for payload, attachment in received:
        assert payload[:4] == b"\x00\x01\x00\x00"
        sequence, stamp_ns, gid = ros.read_attachment(attachment)
        sequences.append(sequence)
        assert abs(stamp_ns - time.time_ns()) < 600e9 and len(gid) == 16
        message = decode(payload)
        stamp = message.header.stamp.sec * 10**9 + message.header.stamp.nanosec
        source = sent[stamp]
        assert message.header.frame_id == "map"
        assert [bytes(o.object_id.uuid) for o in message.objects] == [bytes(o["object_id"]["uuid"]) for o in source["objects"]]
        for obj, src in zip(message.objects, source["objects"]):
            position = src["kinematics"]["pose_with_covariance"]["pose"]["position"]
            paths = obj.kinematics.predicted_paths
            assert paths and abs(sum(p.confidence for p in paths) - 1.0) < 1e-4
            assert obj.kinematics.initial_pose_with_covariance.pose.position.x == position["x"]
            speed = math.hypot(obj.kinematics.initial_twist_with_covariance.twist.linear.x,
                               obj.kinematics.initial_twist_with_covariance.twist.linear.y)
            for path in paths:
                assert len(path.path) == 30 and (path.time_step.sec, path.time_step.nanosec) == (0, 100_000_000)
            top = max(paths, key=lambda p: p.confidence).path[0].position
            first = math.hypot(top.x - position["x"], top.y - position["y"])
            if speed > 2.0:  # the most probable path's first pose is 0.1 s ahead, not the object's own pose (a young
                # track's constant-velocity fallback starts slower than the object: a Kalman filter of few positions)
                assert 0.01 < first < 2.0 * 0.1 * speed + 0.5
    assert sequences == sorted(sequences) and sequences[0] >= 1


def test_serve_announces_its_node_subscription_and_publisher_as_rmw_zenoh_does(autoware_run):
    _, _, tokens, _ = autoware_run
    serve = [t for t in tokens if "/edge_pred" in t]
    nodes = [t for t in serve if t.split("/")[5] == "NN"]
    assert len(nodes) == 1 and nodes[0].endswith("/%/%/edge_pred")
    assert any(t.split("/")[5] == "MS" and f"/%/%/edge_pred/{TRACKED_TOPIC.replace('/', '%')}/autoware_perception_msgs::msg::dds_::TrackedObjects_/"
               f"{ros.rihs01(TRACKED)}/::,1:,:,:,," in t for t in serve)
    assert any(t.split("/")[5] == "MP" and f"/{PREDICTED_TOPIC.replace('/', '%')}/autoware_perception_msgs::msg::dds_::PredictedObjects_/"
               f"{ros.rihs01(PREDICTED)}/" in t for t in serve)
    assert all(t.split("/")[1] == str(DOMAIN) for t in tokens)


def test_the_log_is_a_ros2_bag_whose_every_message_decodes(autoware_run):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    received, _, _, folder = autoware_run
    (log_path,) = (folder / "logs").glob("serve-*.mcap")
    with open(log_path, "rb") as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = summary.schemas
    for topic, type_name in ((TRACKED_TOPIC, TRACKED), (PREDICTED_TOPIC, PREDICTED)):
        channel = channels[topic]
        assert (channel.message_encoding, schemas[channel.schema_id].encoding, schemas[channel.schema_id].name) == ("cdr", "ros2msg", type_name)
        assert "reliability: 1" in channel.metadata["offered_qos_profiles"] and "depth: 1" in channel.metadata["offered_qos_profiles"]
    decoded = {TRACKED_TOPIC: 0, PREDICTED_TOPIC: 0}
    with open(log_path, "rb") as stream:
        for _, channel, _, ros_msg in make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=list(decoded)):
            decoded[channel.topic] += 1
            assert ros_msg.header.frame_id == "map"
    assert decoded == {TRACKED_TOPIC: STEPS, PREDICTED_TOPIC: len(received)}
    import json

    with open(log_path, "rb") as stream:
        frames = [json.loads(m.data) for _, c, m in make_reader(stream).iter_messages() if c.message_encoding == "json"
                  and c.topic == "edge_pred/prediction/objects"]
    assert len(frames) == len(received)
    assert all(len(mode["sigma"]) == 30 for frame in frames for obj in frame["objects"] for mode in obj["modes"])


def test_replay_of_the_autoware_log_reproduces_its_predictions(autoware_run, tmp_path):
    import json

    from edge_pred.cli import main

    received, _, _, folder = autoware_run
    (log_path,) = (folder / "logs").glob("serve-*.mcap")
    report_path = tmp_path / "replay.json"
    assert main(["replay", str(log_path), "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["frames"] == STEPS and report["recorded"] == len(received) == report["predicted"]
    assert report["matched"] == report["recorded"] and report["max_abs_diff"] <= 1e-4
    recovered = tmp_path / "recovered.mcap"
    assert main(["log", "recover", str(log_path), "-o", str(recovered)]) == 0
    assert main(["replay", str(recovered), "--json", str(report_path)]) == 0
    assert json.loads(report_path.read_text())["matched"] == len(received)
