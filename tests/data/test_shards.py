"""The frame shard cache: the same arrays as a fresh extraction, keys that change with their inputs, batches
that cover every frame once."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from edge_pred.contract import MODEL_INPUTS
from edge_pred.data import LoadReport, scene_sources
from edge_pred.data.shards import ExtractSettings, ShardReader, build_shards, epoch_batches, read_shard, shard_key
from edge_pred.data.windows import extract_frames

FILE = "Lankershim/USA_Lanker-2_10_T-1.xml"
SETTINGS = ExtractSettings(stride=10, agents="all", max_lanes=8)


@pytest.fixture
def source(ngsim_dir, tmp_path):
    path = tmp_path / "USA_Lanker-2_10_T-1.xml"
    shutil.copyfile(ngsim_dir / FILE, path)
    return scene_sources(f"commonroad:{path}")[0]


def test_a_shard_gives_back_the_frames_of_a_fresh_extraction(source, tmp_path):
    shard = build_shards([source], SETTINGS, tmp_path / "cache", LoadReport(), "test")[0]
    fresh = list(extract_frames(source.load(), SETTINGS.stride, SETTINGS.agents, SETTINGS.max_lanes))
    cached = read_shard(shard.path)
    assert len(cached) == len(fresh) > 3
    assert shard.targets.tolist() == [int(f.is_target.sum()) for f in fresh]
    for a, b in zip(fresh, cached):
        for name in (*MODEL_INPUTS, "origin", "yaw"):
            x, y = getattr(a.features, name), getattr(b.features, name)
            assert x.dtype == y.dtype and np.array_equal(x, y), name
        for name in ("future", "future_world", "is_target", "target_lane", "non_straight"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.features.lane_ids == b.features.lane_ids and (a.t0, a.scene_id) == (b.t0, b.scene_id)


def test_the_cache_is_read_back_and_rebuilt_when_the_file_or_a_setting_changes(source, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    first = build_shards([source], SETTINGS, cache, LoadReport(), "test")[0]
    monkeypatch.setattr("edge_pred.data.shards._extract", lambda *a: pytest.fail("extracted again"))
    assert build_shards([source], SETTINGS, cache, LoadReport(), "test")[0].path == first.path
    other = ExtractSettings(stride=5, agents="all", max_lanes=8)
    assert shard_key(source, other) != shard_key(source, SETTINGS)
    path = tmp_path / "USA_Lanker-2_10_T-1.xml"
    path.write_text(path.read_text() + "\n")
    assert shard_key(source, SETTINGS) != first.path.stem
    edited = shard_key(source, SETTINGS)
    monkeypatch.setattr("edge_pred.data.shards.extraction_code_digest", lambda: "another loader")
    assert shard_key(source, SETTINGS) != edited


def test_an_epoch_reads_every_frame_once_in_batches_of_about_the_asked_size(ngsim_dir, tmp_path):
    sources = scene_sources(f"commonroad:{ngsim_dir / 'Lankershim'}", "train")[:4]
    shards = build_shards(sources, SETTINGS, tmp_path / "cache", LoadReport(), "test")
    batches = epoch_batches(shards, batch_targets=200, seed=0, epoch=0, window=2)
    pairs = [p for b in batches for p in b]
    assert sorted(pairs) == sorted((s, f) for s in range(len(shards)) for f in range(shards[s].num_frames))
    sizes = [sum(int(shards[s].targets[f]) for s, f in b) for b in batches]
    assert max(sizes) < 200 + max(int(s.targets.max()) for s in shards)
    assert epoch_batches(shards, 200, 0, 0, 2) == batches != epoch_batches(shards, 200, 0, 1, 2)
    reader = ShardReader(shards, keep=2)
    frames = reader.frames(batches[0])
    assert len(frames) == len(batches[0]) and len(reader._loaded) <= 2
