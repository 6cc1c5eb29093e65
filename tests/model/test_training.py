"""Training on real NGSIM frames: the loss falls, runs are reproducible, checkpoints round-trip, DDP on gloo."""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from edge_pred.cli import train_arguments
from edge_pred.contract import FEATURE_CONTRACT_VERSION
from edge_pred.errors import CheckpointError
from edge_pred.model.batch import collate
from edge_pred.model.checkpoint import load_checkpoint, load_training_state, save_checkpoint
from edge_pred.model.lane_attention import LaneAttention, LaneAttentionConfig
from edge_pred.model.losses import lane_attention_loss
from edge_pred.model.predictor import TorchPredictor
from edge_pred.train import train


def _loss(model, batch):
    out = model.forward_train(**batch.inputs, target_lane=batch.target_lane, targets=batch.targets)
    return lane_attention_loss(out, batch.inputs["lane_mask"][batch.targets], batch.target_lane, batch.future)


@pytest.mark.parametrize("variant", ["lstm-posvel", "full-speed"])
def test_a_short_training_run_lowers_the_loss(variant, lankershim_frames):
    torch.manual_seed(0)
    batch = collate(lankershim_frames[:2])
    model = LaneAttention(LaneAttentionConfig.for_variant(variant, hidden=32))
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        parts = _loss(model, batch)
        optimizer.zero_grad()
        parts.total.backward()
        optimizer.step()
        losses.append(float(parts.total.detach()))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.8 * losses[0]


def test_checkpoint_round_trip_gives_the_same_predictions(tmp_path, busy_frame):
    torch.manual_seed(3)
    config = LaneAttentionConfig.for_variant("full-speed", hidden=16)
    model = LaneAttention(config).eval()
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, config, {"seed": 3, "val": {"k6": {"minfde": 1.0}}})
    loaded, loaded_config, meta = load_checkpoint(path)
    assert loaded_config == config and meta["seed"] == 3
    assert meta["feature_contract_version"] == FEATURE_CONTRACT_VERSION
    inputs = {k: torch.from_numpy(v) for k, v in busy_frame.features.model_inputs().items()}
    with torch.no_grad():
        for a, b in zip(model(**inputs), loaded(**inputs)):
            assert torch.equal(a, b)
    prediction = TorchPredictor(path).predict(busy_frame.features)
    assert prediction.xy.shape[:2] == (busy_frame.features.num_agents, 6)
    np.testing.assert_allclose(prediction.prob.sum(axis=1), 1.0, atol=1e-5)


def test_a_checkpoint_of_another_feature_contract_is_refused(tmp_path):
    config = LaneAttentionConfig.for_variant("lane", hidden=8)
    path = tmp_path / "old.pt"
    save_checkpoint(path, LaneAttention(config), config, {"feature_contract_version": FEATURE_CONTRACT_VERSION + 1})
    with pytest.raises(CheckpointError, match="feature contract"):
        load_checkpoint(path)


def _train_args(tiny_ngsim, out, *extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    train_arguments(parser)
    return parser.parse_args(
        ["--data", f"commonroad:{tiny_ngsim}", "--variant", "full", "--hidden", "16", "--epochs", "2", "--low-lr-epochs", "1",
         "--batch-size", "256", "--stride", "10", "--val-stride", "10", "--out", str(out),
         "--cache-dir", str(out.parent / "frame-cache"), *extra]
    )


def test_training_is_reproducible_and_resumes_where_it_stopped(tiny_ngsim, tmp_path):
    # the first run stops after epoch 1 of the same schedule (lr / 10 only in the last epoch of 2)
    first = train(_train_args(tiny_ngsim, tmp_path / "a", "--epochs", "1", "--low-lr-epochs", "0"))
    resumed = train(_train_args(tiny_ngsim, tmp_path / "a", "--resume", str(tmp_path / "a" / "last.pt")))
    straight = train(_train_args(tiny_ngsim, tmp_path / "b"))
    _, _, meta = load_checkpoint(resumed)
    assert meta["epochs"] == 2 and load_training_state(resumed.parent / "last.pt")["epoch"] == 1
    assert meta["val"]["k6"]["minfde"] > 0 and meta["seed"] == 0 and meta["world_size"] == 1
    assert meta["velocities"] == "given"
    a = torch.load(resumed, weights_only=True)["state_dict"]
    b = torch.load(straight, weights_only=True)["state_dict"]
    assert first.exists() and all(torch.equal(a[k], b[k]) for k in a)


def test_lane_width_decoded_lanes_and_decoder_are_training_settings_kept_in_the_checkpoint(tiny_ngsim, tmp_path):
    args = _train_args(tiny_ngsim, tmp_path, "--variant", "full-speed", "--lane-dim", "16", "--decode-lanes", "2", "--decoder", "mlp",
                       "--epochs", "1", "--low-lr-epochs", "0")  # fmt: skip
    model, config, meta = load_checkpoint(train(args))
    assert config.lane_dim == 16 and config.decode_lanes == 2 and config.speed_hypotheses == 6
    assert config.decoder == "mlp" and not hasattr(model.decoder, "lstm")
    assert [c.out_channels for c in model.lanes.convs if isinstance(c, torch.nn.Conv1d)] == [4, 8]
    assert meta["val"]["k6"]["minfde"] > 0


def test_extra_data_trains_at_its_own_stride(tiny_ngsim, tmp_path):
    from edge_pred.data import LoadReport, scene_sources
    from edge_pred.data.shards import ExtractSettings, build_shards

    args = _train_args(tiny_ngsim, tmp_path / "run", "--extra-data", f"commonroad:{tiny_ngsim}", "--extra-stride", "5",
                       "--epochs", "1", "--low-lr-epochs", "0")
    _, _, meta = load_checkpoint(train(args))
    sources = scene_sources(f"commonroad:{tiny_ngsim}", "train")
    targets = {stride: sum(int(s.targets.sum()) for s in build_shards(
        sources, ExtractSettings(stride, "all", 8), tmp_path / "frame-cache", LoadReport(), "test")) for stride in (10, 5)}
    assert meta["extra_stride"] == 5 and meta["stride"] == 10
    assert meta["train_targets"] == targets[10] + targets[5] and targets[5] > targets[10]


def test_causal_velocities_are_a_training_setting_kept_in_the_meta(tiny_ngsim, tmp_path):
    from edge_pred.data import LoadReport, scene_sources
    from edge_pred.data.shards import ExtractSettings, build_shards

    args = _train_args(tiny_ngsim, tmp_path / "run", "--velocities", "backward", "--epochs", "1", "--low-lr-epochs", "0")
    _, _, meta = load_checkpoint(train(args))
    assert meta["velocities"] == "backward" and meta["val"]["k6"]["minfde"] > 0
    # its cache holds the backward-velocity shards of train and val (both at stride 10) and nothing else
    backward = ExtractSettings(10, "all", 8, "backward")
    cache = tmp_path / "frame-cache"
    shards = [s for split in ("train", "val") for s in build_shards(
        scene_sources(f"commonroad:{tiny_ngsim}", split), backward, cache, LoadReport(), "test")]
    assert shards and sorted(p.name for p in cache.glob("*.npz")) == sorted(s.path.name for s in shards)


def test_the_lane_horizon_is_a_training_setting_kept_in_the_meta(tiny_ngsim, tmp_path):
    from edge_pred.data import LoadReport, scene_sources
    from edge_pred.data.shards import ExtractSettings, build_shards

    args = _train_args(tiny_ngsim, tmp_path / "run", "--lane-horizon", "6", "--epochs", "1", "--low-lr-epochs", "0")
    _, _, meta = load_checkpoint(train(args))
    assert meta["lane_horizon_s"] == 6.0 and meta["val"]["k6"]["minfde"] > 0
    six = ExtractSettings(10, "all", 8, "given", 6.0)
    cache = tmp_path / "frame-cache"
    shards = [s for split in ("train", "val") for s in build_shards(
        scene_sources(f"commonroad:{tiny_ngsim}", split), six, cache, LoadReport(), "test")]
    assert shards and sorted(p.name for p in cache.glob("*.npz")) == sorted(s.path.name for s in shards)
    with pytest.raises(SystemExit):
        _train_args(tiny_ngsim, tmp_path / "bad", "--lane-horizon", "0")


def test_the_papers_lane_width_keeps_the_papers_convolutions():
    model = LaneAttention(LaneAttentionConfig.for_variant("full"))
    assert [c.out_channels for c in model.lanes.convs if isinstance(c, torch.nn.Conv1d)] == [32, 64]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_distributed_training_on_two_gloo_processes(tiny_ngsim, tmp_path):
    out = tmp_path / "ddp"
    command = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
        "--master_port", str(_free_port()), "-m", "edge_pred.train",
        "--data", f"commonroad:{tiny_ngsim}", "--variant", "full", "--hidden", "16", "--epochs", "1",
        "--low-lr-epochs", "0", "--batch-size", "4", "--stride", "10", "--val-stride", "10", "--threads", "1",
        "--out", str(out), "--cache-dir", str(tmp_path / "frame-cache"),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    _, _, meta = load_checkpoint(out / "model.pt")
    assert meta["world_size"] == 2 and meta["epochs"] == 1 and meta["val"]["k6"]["minfde"] > 0


def _holdout_args(ngsim_dir, interaction_dir, location: str, tmp_path) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    train_arguments(parser)
    return parser.parse_args(["--data", f"interaction:{interaction_dir}", "--extra-data", f"commonroad:{ngsim_dir}",
                              "--holdout-location", location, "--out", str(tmp_path)])  # fmt: skip


def test_a_location_held_out_needs_to_be_in_one_spec_only(ngsim_dir, interaction_dir, tmp_path):
    from edge_pred.train import check_holdout_locations, load_shards

    intersection = _holdout_args(ngsim_dir, interaction_dir, "DR_USA_Intersection_MA", tmp_path)
    check_holdout_locations(intersection)
    intersection.cache_dir = tmp_path / "cache"
    every = load_shards(intersection, f"commonroad:{ngsim_dir}", "val", 50)  # NGSIM has no such location
    road = _holdout_args(ngsim_dir, interaction_dir, "Lankershim", tmp_path)
    road.cache_dir = tmp_path / "cache"
    kept = load_shards(road, f"commonroad:{ngsim_dir}", "val", 50)
    assert {s.source.location for s in every} - {s.source.location for s in kept} == {"Lankershim"}


def test_a_location_no_spec_has_is_refused_before_training(ngsim_dir, interaction_dir, tmp_path):
    from edge_pred.train import run

    assert run(_holdout_args(ngsim_dir, interaction_dir, "Nowhere", tmp_path)) == 2
    assert not (tmp_path / "model.pt").exists()
