"""`edge-pred replay --plot` on a real NGSIM log (sim -> serve on loopback zenoh): every kind of picture at
its stated size, an index whose links exist, figures that add up to the replay report, and a replay that
still runs and reports without matplotlib; and on the same log, a replay that batches frames for the model
gives the frame-by-frame replay's payloads."""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from edge_pred.cli import main
from edge_pred.runtime.messages import decode_prediction
from edge_pred.runtime.zenoh_session import wait_for_port
from tests.runtime.conftest import serve_process, stop_serve

SCENE_FILE = "Lankershim/USA_Lanker-1_2_T-1.xml"  # 42 vehicles, 5.6 s: frames 19-25 are scored


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "edge_pred.cli", *args]


@pytest.fixture(scope="module")
def ngsim_log(tmp_path_factory, ngsim_dir, served_model, loopback_zenoh) -> Path:
    """One pass of a real Lankershim scene through sim -> serve; the log file."""
    folder = tmp_path_factory.mktemp("ngsim_log")
    scene = ngsim_dir / SCENE_FILE
    zenoh_config, port = loopback_zenoh
    with serve_process(
        cli("serve", "--model", str(served_model), "--map", str(scene), "--zenoh-config", str(zenoh_config),
            "--log-dir", str(folder), "--budget-ms", "1000", "--duration", "120"),  # a loaded machine keeps the model
    ) as serve:
        wait_for_port(port, 60)
        sim = subprocess.run(cli("sim", "--data", f"commonroad:{scene}", "--zenoh-config", str(zenoh_config), "--wait-s", "60"),
                             capture_output=True, text=True, timeout=180)
        assert sim.returncode == 0, sim.stderr
        time.sleep(1.5)
        output = stop_serve(serve)
    assert serve.returncode == 0, output
    (log_path,) = folder.glob("serve-*.mcap")
    return log_path


def most_predicted_object(log_path: Path) -> str:
    """The id the model predicted in the most frames of the log."""
    from edge_pred.runtime.replay import read_log

    counts = Counter(o.object_id for payload in read_log([log_path]).predictions.values()
                     for o in decode_prediction(payload).objects if not o.fallback)
    return counts.most_common(1)[0][0]


def png_size(path: Path) -> tuple[int, int]:
    header = path.read_bytes()[:24]
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", header[16:24])


@pytest.fixture(scope="module")
def plotted(ngsim_log, tmp_path_factory):
    pytest.importorskip("matplotlib")
    folder = tmp_path_factory.mktemp("plots")
    object_id = most_predicted_object(ngsim_log)
    args = ["replay", str(ngsim_log), "--json", str(folder / "replay.json"), "--plot", str(folder / "plots"),
            "--plot-frames", "2", "--plot-object", object_id, "--plot-object", "no-such-object"]
    assert main(args) == 0
    return folder / "plots", object_id, json.loads((folder / "replay.json").read_text())


def test_every_kind_of_picture_is_drawn_at_its_stated_size(plotted):
    from PIL import Image

    from edge_pred.runtime.plots import accuracy, close_up, scene, timing

    folder, object_id, _ = plotted
    scenes = sorted(folder.glob("scene_*.png"))
    assert len(scenes) == 2
    expected = {**{p: scene.SIZE_PX for p in scenes}, folder / f"object_{close_up.file_name(object_id)}.png": close_up.SIZE_PX,
                folder / "timing.png": timing.SIZE_PX, folder / "accuracy.png": accuracy.SIZE_PX}
    assert set(folder.glob("*.png")) == set(expected)
    for path, size in expected.items():
        assert png_size(path) == size, path.name
        pixels = np.asarray(Image.open(path).convert("L"))
        assert path.stat().st_size > 10_000 and pixels.std() > 10, f"{path.name} is (nearly) blank"


def test_the_index_links_every_picture_and_holds_the_replay_figures(plotted):
    folder, object_id, report = plotted
    index = (folder / "index.md").read_text()
    links = re.findall(r"\]\(([^)]+)\)", index)
    assert sorted(links) == sorted(p.name for p in folder.glob("*.png"))
    assert all((folder / link).is_file() for link in links)
    three = lambda v: f"{v:.3f}".rstrip("0").rstrip(".")
    assert f"| k6 minADE / minFDE (m) | {three(report['k6']['minade'])} / {three(report['k6']['minfde'])} |" in index
    assert f"| replayed predictions matching the recorded ones | {report['matched']} of {report['recorded']}," in index
    assert "### object no-such-object\n\nNot predicted in this log." in index
    assert f"### object {object_id}\n" in index


def replay_in_process(log_path: Path, batch_frames: int = 1):
    """The log replayed in-process as `edge-pred replay` does: (recorded, run, counters, the frames' diagnostics)."""
    from edge_pred.runtime.config import config_from_json
    from edge_pred.runtime.mapfile import load_map
    from edge_pred.runtime.pipeline.budget import RecordedBudget
    from edge_pred.runtime.pipeline.build import make_pipeline
    from edge_pred.runtime.predictor import OnnxPredictor
    from edge_pred.runtime.replay import CollectingSink, read_log, replay_frames

    class ReportingSink(CollectingSink):
        def __init__(self) -> None:
            self.reports = []

        def report(self, diagnostics) -> None:
            self.reports.append(diagnostics)

    recorded = read_log([log_path])
    config = config_from_json(json.loads(recorded.metadata["config"]))
    over = {rx for rx, d in recorded.diagnostics.items() if d.get("over_budget")}
    sink = ReportingSink()
    pipe = make_pipeline(config, load_map(config.map.path), OnnxPredictor(config.model.path), RecordedBudget(over), sink)
    run = replay_frames(recorded, pipe, batch_frames)
    return recorded, run, asdict(pipe.counters), sink.reports


@pytest.fixture(scope="module")
def replayed(ngsim_log):
    """The log replayed in-process frame by frame: (recorded, run, report)."""
    from edge_pred.runtime.replay import build_report

    started = time.perf_counter()
    recorded, run, counters, _ = replay_in_process(ngsim_log)
    return recorded, run, build_report(recorded, run, "", counters, started)


TIMING_FIELDS = ("stages_ms", "total_ms", "cpu_ms", "model_cpu_ms")


def test_a_batched_replay_publishes_the_payloads_and_diagnostics_of_the_frame_by_frame_one(ngsim_log):
    """Eight frames to the model at a time, on the model's own thread: every frame's published objects, statuses,
    counters and fallback reasons as frame by frame, in order; each frame's share of the model calls inside its
    own CPU time; the interpreter's switch interval as it was."""
    from edge_pred.runtime.replay import _objects_text

    recorded, single, single_counters, single_reports = replay_in_process(ngsim_log, 1)
    interval = sys.getswitchinterval()
    _, batched, batched_counters, batched_reports = replay_in_process(ngsim_log, 8)
    assert sys.getswitchinterval() == interval
    assert len(batched.frames) == len(single.frames) == len(recorded.predictions) > 8
    assert [f.rx_index for f in batched.frames] == [f.rx_index for f in single.frames]
    assert [_objects_text(f.payload) for f in batched.frames] == [_objects_text(f.payload) for f in single.frames]
    without_timing = lambda d: {k: v for k, v in asdict(d).items() if k not in TIMING_FIELDS}
    assert [without_timing(d) for d in batched_reports] == [without_timing(d) for d in single_reports]
    assert batched_counters == single_counters
    modelled = [d for d in batched_reports if d.model_agents]
    assert len(modelled) > 8 and all(0.0 < d.model_cpu_ms < d.cpu_ms for d in modelled)
    assert all(d.model_cpu_ms <= d.stages_ms["inference"] + 1.0 for d in modelled)  # CPU inside the stage's wall time


def test_the_per_frame_scores_are_the_replay_reports_k6_over_the_log(replayed):
    from edge_pred.runtime.plots.scores import bin_scores, score_targets
    from edge_pred.runtime.plots.timeline import log_seconds

    recorded, run, report = replayed
    scores = score_targets(run)
    assert len(scores.minfde6) == report.k6["n"] > 0
    assert scores.minfde6.mean() == pytest.approx(report.k6["minfde"], abs=1e-9)
    assert scores.miss.mean() == pytest.approx(report.k6["mr"], abs=1e-9)
    seconds = log_seconds(recorded)
    per_frame = bin_scores(scores, np.array([seconds[f.rx_index] for f in run.frames]), None)
    assert per_frame.count.sum() == report.k6["n"] and len(per_frame.count) == len(run.frames)
    weighted = np.nansum(per_frame.minfde6 * per_frame.count) / per_frame.count.sum()
    assert weighted == pytest.approx(report.k6["minfde"], abs=1e-9)
    per_ten_s = bin_scores(scores, np.array([seconds[f.rx_index] for f in run.frames]), 10.0)
    assert list(per_ten_s.count) == [report.k6["n"]]  # a 5.6 s log is one 10 s bin


def test_the_timing_rows_are_serves_diagnostics_of_every_received_frame(replayed):
    from edge_pred.runtime.pipeline.records import STAGES
    from edge_pred.runtime.plots.timeline import OTHER, frame_times, latency_buckets

    recorded, run, report = replayed
    times = frame_times(recorded, run)
    assert times.source == "serve" and len(times.t_s) == report.frames
    assert times.stage_names == (*STAGES, OTHER)
    first = recorded.diagnostics[min(recorded.diagnostics)]
    assert times.stages_ms[0, : len(STAGES)].tolist() == [first["stages_ms"][s] for s in STAGES]
    assert np.allclose(times.stages_ms.sum(axis=1), np.maximum(times.latency_ms, times.stages_ms[:, :-1].sum(axis=1)))
    assert (times.model + times.fallback.sum(axis=1) == times.objects)[times.predicted].all()
    buckets = latency_buckets(times)
    assert sum(b.frames for b in buckets) == int(times.predicted.sum()) and len(buckets) <= 6
    assert all(b.p50_ms <= b.p99_ms for b in buckets)


def test_without_matplotlib_the_replay_runs_reports_and_says_how_to_install_it(ngsim_log, tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
    report = tmp_path / "replay.json"
    assert main(["replay", str(ngsim_log), "--json", str(report), "--plot", str(tmp_path / "plots")]) == 0
    assert json.loads(report.read_text())["predicted"] > 0
    assert not list(tmp_path.glob("plots/*.png"))
    assert "pip install 'edge-pred[plots]'" in caplog.text


def test_the_close_up_shows_the_objects_worst_model_frame_and_the_scenes_have_model_predictions_and_truth(replayed):
    from edge_pred.runtime.plots import close_up, scene
    from edge_pred.runtime.plots.scores import mode_errors
    _, run, _ = replayed
    object_id = Counter(o.object_id for f in run.frames for o in f.prediction.objects if not o.fallback).most_common(1)[0][0]
    errors = {}  # frame index -> minFDE6 of the object where the model predicted it and the truth is known
    for i, f in enumerate(run.frames):
        for o in f.prediction.objects:
            future = run.future(o.object_id, f.step)
            if o.object_id == object_id and not o.fallback and future is not None:
                errors[i] = mode_errors(o, future)[:6, -1].min()
    chosen = [i for i, _, _ in close_up.pick_frames(run, object_id)]
    assert len(chosen) == min(close_up.OBJECT_FRAMES, len(errors)) and chosen == sorted(chosen)
    assert max(errors, key=errors.get) in chosen and set(chosen) <= set(errors)
    assert close_up.pick_frames(run, "no-such-object") == []
    for i in scene.pick_frames(run, 3):
        f = run.frames[i]
        assert any(not o.fallback for o in f.prediction.objects)
        assert any(run.future(o.object_id, f.step) is not None for o in f.prediction.objects)
