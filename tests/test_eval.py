"""`edge-pred eval` end to end on real NGSIM files (linked into a temporary data folder)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from edge_pred import evaluate
from edge_pred.cli import eval_arguments
from edge_pred.contract import LANE_HORIZON_S
from edge_pred.data import is_val_name
from edge_pred.data.commonroad import load_commonroad
from edge_pred.data.windows import extract_frames

VAL_FILE = "Peachtree/USA_Peach-3_1_T-1.xml"  # 5 complete tracks, in the val split
TRAIN_FILE = "Peachtree/USA_Peach-3_2_T-1.xml"  # 8 complete tracks, in the train split
BAD_FILE = "truncated_6.xml"  # a name in the val split
DESIGN_KEYS = {
    "k1": {"ade", "fde", "mr"},
    "k3": {"minade", "minfde", "mr"},
    "k6": {"minade", "minfde", "mr", "dac", "brier_minfde"},
}


def main(argv: list[str]) -> int:
    """`edge-pred eval ARGS` through the eval module's own parser (independent of other sub-commands)."""
    parser = argparse.ArgumentParser(prog="edge-pred eval")
    eval_arguments(parser)
    return evaluate.run(parser.parse_args(argv))


@pytest.fixture
def data_dir(ngsim_dir: Path, tmp_path: Path) -> Path:
    """A data folder with one val and one train NGSIM file and a truncated XML file."""
    folder = tmp_path / "data"
    folder.mkdir()
    for name in (VAL_FILE, TRAIN_FILE):
        (folder / Path(name).name).symlink_to(ngsim_dir / name)
    text = (ngsim_dir / VAL_FILE).read_text()
    (folder / BAD_FILE).write_text(text[: len(text) // 2])
    assert is_val_name(BAD_FILE) and is_val_name(Path(VAL_FILE).name) and not is_val_name(Path(TRAIN_FILE).name)
    return folder


def _eval(data_dir: Path, tmp_path: Path, predictor: str, capsys) -> tuple[dict, str]:
    out = tmp_path / "report.json"
    code = main(["--data", f"commonroad:{data_dir}", "--split", "val", "--predictor", predictor, "--json", str(out)])
    assert code == 0
    return json.loads(out.read_text()), capsys.readouterr().out


def test_eval_writes_every_report_key_and_counts_the_bad_file(data_dir, tmp_path, capsys):
    report, stdout = _eval(data_dir, tmp_path, "cv", capsys)
    assert {"n", "n_ns", "predictor", "data", "all", "ns"} <= set(report)
    for subset in ("all", "ns"):
        assert {k: set(v) for k, v in report[subset].items()} == DESIGN_KEYS
    frames = list(extract_frames(load_commonroad(data_dir / Path(VAL_FILE).name)))
    assert report["n"] == sum(int(f.is_target.sum()) for f in frames) > 0
    assert report["n_ns"] == sum(int((f.is_target & f.non_straight).sum()) for f in frames)
    assert report["predictor"] == "cv" and report["data"] == f"commonroad:{data_dir}"
    assert len(report["skipped"]["files"]) == 1 and BAD_FILE in report["skipped"]["files"][0]
    assert report["skipped"]["no_lane"] == 0 and report["skipped"]["nonfinite"] == 0
    all_k1 = report["all"]["k1"]
    assert 0.0 < all_k1["ade"] < all_k1["fde"] < 20.0
    assert report["all"]["k6"]["minfde"] == pytest.approx(all_k1["fde"])  # one mode only
    assert 0.5 < report["all"]["k6"]["dac"] <= 1.0
    assert f"| all | {report['n']} |" in stdout and f"| NS | {report['n_ns']} |" in stdout


def test_cv_fan_fits_on_the_train_file_and_beats_cv_at_six_modes(data_dir, tmp_path, capsys):
    cv, _ = _eval(data_dir, tmp_path, "cv", capsys)
    fan, _ = _eval(data_dir, tmp_path, "cv-fan", capsys)
    assert fan["n"] == cv["n"]
    assert fan["all"]["k6"]["minfde"] < cv["all"]["k6"]["minfde"]
    assert fan["all"]["k6"]["brier_minfde"] > fan["all"]["k6"]["minfde"]  # no mode is certain


def test_lane_follow_runs_through_eval_with_lane_modes(data_dir, tmp_path, capsys):
    report, _ = _eval(data_dir, tmp_path, "lane-follow", capsys)
    assert report["n"] > 0 and report["all"]["k6"]["dac"] > 0.9  # paths along lanes stay on the road
    assert report["all"]["k6"]["minfde"] <= report["all"]["k3"]["minfde"] <= report["all"]["k1"]["fde"]


def test_eval_of_a_folder_of_only_bad_files_reports_and_fails_cleanly(tmp_path, capsys):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / BAD_FILE).write_text("<commonRoad><lanelet id='1'>")
    out = tmp_path / "r.json"
    code = main(["--data", f"commonroad:{folder}", "--split", "val", "--json", str(out)])
    report = json.loads(out.read_text())
    assert code == 1
    assert report["n"] == 0 and report["all"]["k1"]["ade"] is None
    assert len(report["skipped"]["files"]) == 1


def test_eval_names_the_problem_with_a_missing_folder_or_unknown_predictor(tmp_path, caplog):
    assert main(["--data", f"commonroad:{tmp_path / 'nowhere'}"]) == 2
    assert "nowhere" in caplog.text
    assert main(["--data", f"commonroad:{tmp_path}", "--predictor", "magic"]) == 2
    assert "unknown predictor 'magic'" in caplog.text


def test_eval_runs_a_checkpoint_through_the_same_path(data_dir, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    from edge_pred.model.checkpoint import save_checkpoint
    from edge_pred.model.lane_attention import LaneAttention, LaneAttentionConfig

    torch.manual_seed(0)
    config = LaneAttentionConfig(hidden=16, lane_dim=16)
    path = tmp_path / "untrained.pt"
    save_checkpoint(path, LaneAttention(config), config, {"note": "untrained, for the eval path only"})
    cv, _ = _eval(data_dir, tmp_path, "cv", capsys)
    report, _ = _eval(data_dir, tmp_path, f"checkpoint:{path}", capsys)
    assert report["n"] == cv["n"] and report["n_ns"] == cv["n_ns"]
    assert report["predictor"] == f"checkpoint:{path}"
    k6 = report["all"]["k6"]
    assert k6["minfde"] <= report["all"]["k1"]["fde"] and 0.0 <= k6["dac"] <= 1.0


def test_eval_of_an_onnx_model_looks_lanes_up_with_the_max_lanes_of_its_manifest(data_dir, tmp_path, monkeypatch, caplog):
    from edge_pred.export.manifest import MANIFEST_NAME
    from edge_pred.runtime.predictor import OnnxPredictor
    from tests.runtime.conftest import cv_graph, write_model_with_manifest

    widths: list[int] = []
    predict = OnnxPredictor.predict
    monkeypatch.setattr(OnnxPredictor, "predict", lambda self, features: widths.append(features.lanes.shape[1]) or predict(self, features))

    def lane_widths(max_lanes: int, *extra: str) -> list[int]:
        folder = tmp_path / f"model-{max_lanes}-{len(extra)}"
        model = write_model_with_manifest(cv_graph(), folder)
        manifest = json.loads((folder / MANIFEST_NAME).read_text())
        (folder / MANIFEST_NAME).write_text(json.dumps({**manifest, "max_lanes": max_lanes}))
        widths.clear()
        assert main(["--data", f"commonroad:{data_dir}", "--predictor", f"onnx:{model}", "--cache-dir", str(tmp_path / "cache"),
                     "--json", str(folder / "report.json"), *extra]) == 0
        return list(widths)

    assert max(lane_widths(8)) > 2  # these frames have agents with more than two candidate lanes
    assert max(lane_widths(2)) == 2  # the model was trained with two: eval looks up two, as serve does
    assert max(lane_widths(2, "--max-lanes", "3")) == 3 and "was trained with 2 candidate lanes" in caplog.text


def test_eval_of_an_onnx_model_looks_lanes_up_over_the_lane_horizon_of_its_manifest(data_dir, tmp_path, monkeypatch):
    from edge_pred.export.manifest import MANIFEST_NAME
    from edge_pred.maps import LaneMap
    from tests.runtime.conftest import cv_graph, write_model_with_manifest

    asked: set[float] = set()
    lookup = LaneMap.candidate_lanes_at_last_poses  # (positions, velocities, headings, rows, max_lanes, horizon_s)
    monkeypatch.setattr(LaneMap, "candidate_lanes_at_last_poses",
                        lambda self, *args: asked.add(args[5]) or lookup(self, *args))  # fmt: skip
    for horizon in (None, 6.0):
        folder = tmp_path / f"model-{horizon}"
        model = write_model_with_manifest(cv_graph(), folder)
        manifest = json.loads((folder / MANIFEST_NAME).read_text())
        manifest.pop("lane_horizon_s", None)
        (folder / MANIFEST_NAME).write_text(json.dumps({**manifest, **({"lane_horizon_s": horizon} if horizon else {})}))
        asked.clear()
        assert main(["--data", f"commonroad:{data_dir}", "--predictor", f"onnx:{model}", "--cache-dir", str(tmp_path / "cache"),
                     "--json", str(folder / "report.json")]) == 0
        assert asked == {horizon or LANE_HORIZON_S}
