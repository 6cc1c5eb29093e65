"""sim -> serve -> MCAP -> replay on loopback, as separate processes, with the embedded model."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader

from edge_pred.cli import main
from edge_pred.export.manifest import file_sha256
from edge_pred.runtime.messages import decode_perception, decode_prediction
from edge_pred.runtime.recorder import METADATA_NAME
from edge_pred.runtime.zenoh_session import connect_config, open_session, wait_for_port
from tests.runtime.conftest import serve_process, stop_serve

STEPS = 40
KEYS = ("edge_pred/prediction/objects", "edge_pred/diagnostics")


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "edge_pred.cli", *args]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, served_model, loopback_zenoh):
    """One sim + serve run: the folder with the log, the model, what a zenoh listener received."""
    folder = tmp_path_factory.mktemp("e2e")
    model = served_model
    zenoh_config, port = loopback_zenoh
    received: dict[str, list[bytes]] = {key: [] for key in KEYS}  # list.append is atomic
    with serve_process(
        cli("serve", "--model", str(model), "--zenoh-config", str(zenoh_config), "--log-dir", str(folder / "logs"),
            "--budget-ms", "1000", "--duration", "120"),  # a loaded CI machine must not push every frame to the fallback
    ) as serve:
        wait_for_port(port, 60)
        session = open_session(connect_config(zenoh_config))
        subscribers = [
            session.declare_subscriber(key, lambda sample, key=key: received[key].append(sample.payload.to_bytes()))
            for key in KEYS
        ]
        time.sleep(0.5)
        sim = subprocess.run(cli("sim", "--zenoh-config", str(zenoh_config), "--steps", str(STEPS)),
                             capture_output=True, text=True, timeout=120)
        assert sim.returncode == 0, sim.stderr
        time.sleep(1.5)
        output = stop_serve(serve)
        for sub in subscribers:
            sub.undeclare()
        session.close()
    (folder / "serve.out").write_text(output)
    assert serve.returncode == 0, output
    return folder, model, received


def read_log(path):
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        by_topic: dict[str, list] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(message)
    return metadata, by_topic


def test_predictions_arrive_over_zenoh_for_every_object_of_every_predicted_frame(run_dir):
    folder, _, received = run_dir
    (log_path,) = (folder / "logs").glob("serve-*.mcap")
    _, by_topic = read_log(log_path)
    frames = {f.seq: f for f in (decode_perception(m.data, 10**7, 10**5) for m in by_topic["edge_pred/perception/objects"])}
    assert sorted(frames) == list(range(STEPS))
    diagnostics = [json.loads(p) for p in received["edge_pred/diagnostics"]]
    assert len(diagnostics) == STEPS and {d["status"] for d in diagnostics} <= {"predicted", "stale"}
    predictions = [decode_prediction(p) for p in received["edge_pred/prediction/objects"]]
    predicted_seqs = [p.source_seq for p in predictions]
    assert len(predicted_seqs) == sum(d["status"] == "predicted" for d in diagnostics) >= STEPS * 0.8
    for prediction in predictions:
        assert [o.object_id for o in prediction.objects] == [o.object_id for o in frames[prediction.source_seq].objects]
        assert all(abs(sum(m.prob for m in o.modes) - 1.0) < 1e-4 for o in prediction.objects)
    assert any(not o.fallback for p in predictions for o in p.objects)


def test_the_log_is_finished_with_every_channel_and_the_model_metadata(run_dir):
    folder, model, received = run_dir
    (log_path,) = (folder / "logs").glob("serve-*.mcap")
    assert log_path.read_bytes()[-8:] == b"\x89MCAP0\r\n"  # finished: summary, footer, closing magic
    metadata, by_topic = read_log(log_path)

    assert metadata[METADATA_NAME]["model_sha256"] == file_sha256(model)
    assert json.loads(metadata[METADATA_NAME]["config"])["budget"]["max_agents"] == 64
    assert set(by_topic) == {"edge_pred/perception/objects", "edge_pred/prediction/objects", "edge_pred/diagnostics", "/scene", "/map"}
    assert len(by_topic["edge_pred/diagnostics"]) == STEPS
    assert [m.data for m in by_topic["edge_pred/prediction/objects"]] == received["edge_pred/prediction/objects"]
    scene = json.loads(by_topic["/scene"][-1].data)
    assert scene["entities"] and scene["entities"][0]["lines"] and scene["entities"][0]["texts"]


def test_replay_reproduces_the_recorded_predictions_and_scores_them(run_dir, tmp_path):
    folder, _, received = run_dir
    (log_path,) = (folder / "logs").glob("serve-*.mcap")
    report_path, plots = tmp_path / "replay.json", tmp_path / "plots"
    assert main(["replay", str(log_path), "--json", str(report_path), "--plot", str(plots), "--plot-frames", "2"]) == 0
    report = json.loads(report_path.read_text())
    assert report["frames"] == STEPS
    assert report["recorded"] == len(received["edge_pred/prediction/objects"]) == report["predicted"]
    assert report["matched"] == report["recorded"] and report["max_abs_diff"] <= 1e-4
    assert report["k6"]["n"] > 0 and report["k6"]["minfde"] >= report["k6"]["minade"] > 0.0
    assert 0.0 <= report["k6"]["mr"] <= 1.0
    assert report["latency_ms"]["p99"] >= report["latency_ms"]["p50"] > 0.0
    assert 0.0 < report["overall_speed_x"] <= report["speed_x"]  # the whole replay includes its pipeline loop
    # the model's session.run is part of replay's CPU: the speed it alone allows bounds the CPU speed
    assert 0.0 < report["model_cpu_share"] < 1.0 and report["model_bound_speed_x"] >= report["cpu_speed_x"]
    assert len(list(plots.glob("scene_*.png"))) == 2 and (plots / "index.md").is_file()


def test_replay_with_another_model_is_an_a_b_comparison_on_the_same_log(run_dir, cv_model, tmp_path):
    folder, model, _ = run_dir
    if model == cv_model:
        pytest.skip("the run already used the fixture model; no second model to compare")
    (log_path,) = (folder / "logs").glob("serve-*.mcap")
    report_path = tmp_path / "ab.json"
    assert main(["replay", str(log_path), "--model", str(cv_model), "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["model_sha256"] != report["recorded_model_sha256"]
    assert report["predicted"] == report["recorded"] and report["matched"] < report["recorded"]
