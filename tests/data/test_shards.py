"""The frame shard cache: the same arrays as a fresh extraction, keys that change with their inputs, batches
that cover every frame once, the causal velocity rule (--velocities backward) in shards of their own."""

from __future__ import annotations

import shutil

import dataclasses

import numpy as np
import pytest

from edge_pred.contract import MODEL_INPUTS
from edge_pred.data import LoadReport, scene_sources
from edge_pred.data.shards import (
    VELOCITY_RULES,
    ExtractSettings,
    ShardReader,
    build_shards,
    epoch_batches,
    read_shard,
    shard_key,
    with_velocities,
)
from edge_pred.data.windows import extract_frames
from edge_pred.scene import Scene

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
        assert a.features.first_lane.shape == b.features.first_lane.shape and (a.t0, a.scene_id) == (b.t0, b.scene_id)
        assert all(a.features.candidate_lane_ids(r) == b.features.candidate_lane_ids(r) for r in range(a.features.num_agents))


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


def _known_scene() -> Scene:
    """Two agents, 6 steps at 10 Hz: agent 0 at x = 2 t (20 m/s), y = 0.5 t^2 (t in steps); agent 1 the same but
    unobserved at step 3 (a gap of two steps behind step 4)."""
    t = np.arange(6, dtype=float)
    positions = np.stack([np.stack([2.0 * t, 0.5 * t**2], axis=-1)] * 2)
    valid = np.ones((2, 6), dtype=bool)
    valid[1, 3] = False
    positions[1, 3] = np.nan
    given = np.full((2, 6, 2), 7.0)
    return Scene("known", ["0", "1"], ["car", "car"], positions, np.zeros((2, 6)), given, valid, np.ones((2, 2)), None)


def test_backward_velocities_are_the_backward_differences_of_the_positions_and_given_stays_given():
    scene = _known_scene()
    assert with_velocities(scene, "given") is scene
    back = with_velocities(scene, "backward")
    assert np.array_equal(scene.velocities, np.full((2, 6, 2), 7.0))  # the scene itself is left as it was
    assert back.positions is scene.positions and back.headings is scene.headings and back.valid is scene.valid
    # (p[t] - p[t-1]) / 0.1 s: vx = 20 m/s, vy = 5 (2t - 1) m/s; NaN at a track's first step
    expected = np.stack([np.full(6, 20.0), 5.0 * (2 * np.arange(6) - 1)], axis=-1)
    expected[0] = np.nan
    np.testing.assert_allclose(back.velocities[0], expected)
    # across the gap: (p[4] - p[2]) / 0.2 s; NaN at the unobserved step
    np.testing.assert_allclose(back.velocities[1, 4], [20.0, 5.0 * (16 - 4) / 2])
    assert np.isnan(back.velocities[1, 3]).all()
    np.testing.assert_allclose(back.velocities[1, [1, 2, 5]], expected[[1, 2, 5]])
    with pytest.raises(ValueError, match="velocities"):
        with_velocities(scene, "forward")
    with pytest.raises(ValueError, match="velocities"):
        ExtractSettings(10, "all", 8, "forward")


def test_backward_velocity_frames_have_shards_of_their_own(source, tmp_path):
    backward = dataclasses.replace(SETTINGS, velocities="backward")
    assert SETTINGS.velocities == "given" and shard_key(source, backward) != shard_key(source, SETTINGS)
    cache = tmp_path / "cache"
    given_shard = build_shards([source], SETTINGS, cache, LoadReport(), "test")[0]
    backward_shard = build_shards([source], backward, cache, LoadReport(), "test")[0]
    assert given_shard.path != backward_shard.path
    scene = source.load()
    fresh = {rule: list(extract_frames(with_velocities(scene, rule), 10, "all", 8)) for rule in ("given", "backward")}
    for rule, shard in (("given", given_shard), ("backward", backward_shard)):
        cached = read_shard(shard.path)
        assert len(cached) == len(fresh[rule]) > 3
        for a, b in zip(fresh[rule], cached):
            assert np.array_equal(a.features.hist_vel, b.features.hist_vel), rule
            assert np.array_equal(a.features.hist_pos, b.features.hist_pos) and np.array_equal(a.future, b.future)
    # the velocities differ (and so may the candidate lanes, looked up farther ahead at a higher speed); the
    # histories, neighbours and what is scored do not
    for g, b in zip(read_shard(given_shard.path), read_shard(backward_shard.path)):
        assert not np.array_equal(g.features.hist_vel, b.features.hist_vel)
        for name in ("hist_pos", "hist_len", "nbr_rel", "origin", "yaw"):
            assert np.array_equal(getattr(g.features, name), getattr(b.features, name)), name
        assert np.array_equal(g.future, b.future) and np.array_equal(g.is_target, b.is_target)


def test_train_and_eval_take_the_same_velocities_flag_and_the_eval_report_names_a_rule_not_given():
    from edge_pred.cli import build_parser
    from edge_pred.evaluate import data_label

    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    for name in ("train", "eval"):
        flag = next(a for a in commands[name]._actions if a.dest == "velocities")
        assert tuple(flag.choices) == VELOCITY_RULES  # the cli's choices are the extraction's rules
    train = ["train", "--data", "synthetic:0", "--out", "x"]
    for command in (["eval", "--data", "synthetic:0"], train):
        assert parser.parse_args(command).velocities == "given"
        args = parser.parse_args([*command, "--velocities", "backward"])
        assert args.velocities == "backward"
    assert data_label(parser.parse_args(["eval", "--data", "synthetic:0"])) == "synthetic:0"
    assert data_label(parser.parse_args(["eval", "--data", "synthetic:0", "--velocities", "backward"])) == (
        "synthetic:0 (velocities: backward)")
