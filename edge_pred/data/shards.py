"""Extracted frames cached on disk, one shard per source file, so that training streams them with flat memory.

A shard is one `.npz` holding every frame of one scene: the frames' FeatureBatches joined by `concat_batches`,
their labels, and per frame its agent rows and its own lane and neighbour widths, so that `read_shard` gives
back the same arrays as `extract_frames` (the lane candidates themselves are not kept: `LabelledSample.candidates` is
None on a frame read back). The shard's name is a hash of the source (path, size, modification time), the
extraction settings, FEATURE_CONTRACT_VERSION and the source of the extraction code: a changed file, setting
or loader gets a new shard, never a stale one.

The settings include which velocities the frames are made from (`--velocities`): `given`, the loader's (for
INTERACTION a smoothed track's derivative, closest to the forward difference: not causal), or `backward`, the
causal backward differences of the positions (`edge_pred.data.av1.backward_difference_velocities`, the rule of
serve's track table when a frame has no vx/vy) put in their place before any feature is extracted, for every
data kind alike.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from edge_pred.contract import FEATURE_CONTRACT_VERSION, LANE_HORIZON_S
from edge_pred.data import LoadReport, SceneSource
from edge_pred.data.windows import LabelledSample
from edge_pred.export.manifest import VELOCITY_RULES
from edge_pred.features import FeatureBatch, concat_batches
from edge_pred.maps import LaneMap
from edge_pred.scene import Scene

log = logging.getLogger(__name__)

SHARD_FORMAT = 2  # bump when the layout below changes
EXTRACTION_MODULES = ("data/*.py", "scene.py", "maps.py", "features.py", "contract.py", "errors.py",
                      "kernels/compile.py", "kernels/lanes.py", "kernels/agents.py")
_BATCH_ARRAYS = ("hist_pos", "hist_vel", "hist_len", "lanes", "lane_mask", "nbr_idx", "nbr_rel", "nbr_mask", "origin", "yaw")
_LABEL_ARRAYS = ("future", "future_world", "is_target", "target_lane", "non_straight")


def default_cache_dir() -> Path:
    """Where extracted frames are cached: $XDG_CACHE_HOME/edge-pred/frames (~/.cache when unset)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "edge-pred" / "frames"


@dataclass(frozen=True)
class ExtractSettings:
    """What `extract_frames` was called with: part of every shard's key."""

    stride: int
    agents: str
    max_lanes: int
    velocities: str = "given"  # one of VELOCITY_RULES
    lane_horizon_s: float = LANE_HORIZON_S

    def __post_init__(self) -> None:
        if self.velocities not in VELOCITY_RULES:
            raise ValueError(f"unknown velocities {self.velocities!r}; use one of {', '.join(VELOCITY_RULES)}")
        if not self.lane_horizon_s > 0:
            raise ValueError(f"lane_horizon_s must be > 0 s, got {self.lane_horizon_s!r}")


@dataclass
class ShardInfo:
    """One shard on disk: its path, the frames' target counts (F,) and the scene's lane map source."""

    path: Path
    source: SceneSource
    targets: np.ndarray

    @property
    def num_frames(self) -> int:
        return len(self.targets)


@lru_cache(maxsize=1)
def extraction_code_digest() -> str:
    """sha256 of the source of every module that loading and frame extraction run (EXTRACTION_MODULES): a
    changed loader, lane lookup or label rule gets new shards even when FEATURE_CONTRACT_VERSION stays."""
    package = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for pattern in EXTRACTION_MODULES:
        for path in sorted(package.glob(pattern)):
            digest.update(path.read_bytes())
    return digest.hexdigest()


def shard_key(source: SceneSource, settings: ExtractSettings) -> str:
    """A hash of what determines a shard's content (see the module docstring)."""
    path = Path(source.name)
    stat = path.stat() if path.exists() else None
    fingerprint = [str(path.resolve()) if stat else source.name, stat.st_size if stat else 0,
                   stat.st_mtime_ns if stat else 0]
    key = json.dumps([SHARD_FORMAT, FEATURE_CONTRACT_VERSION, extraction_code_digest(), fingerprint, settings.stride,
                      settings.agents, settings.max_lanes, settings.velocities, settings.lane_horizon_s])
    return hashlib.sha256(key.encode()).hexdigest()[:24]


def write_shard(path: Path, frames: list[LabelledSample]) -> None:
    """The frames of one scene into one shard, written atomically (a temporary file renamed into place;
    processes that build the same shard at once, as torchrun's, never read a partial one)."""
    joined = concat_batches([f.features for f in frames])
    arrays = {name: getattr(joined, name) for name in _BATCH_ARRAYS}
    arrays.update({name: np.concatenate([getattr(f, name) for f in frames]) for name in _LABEL_ARRAYS})
    arrays["agent_start"] = np.cumsum([0] + [f.features.num_agents for f in frames])
    arrays["lane_width"] = np.array([f.features.lanes.shape[1] for f in frames])
    arrays["nbr_width"] = np.array([f.features.nbr_idx.shape[1] for f in frames])
    arrays["t0"] = np.array([f.t0 for f in frames])
    used = np.unique(joined.first_lane[joined.first_lane >= 0])  # the lanes named, indexed anew among themselves
    arrays["first_lane"] = np.where(joined.first_lane >= 0, np.searchsorted(used, joined.first_lane), -1)
    lane_names = [joined.lane_names[i] for i in used.tolist()]
    arrays["meta"] = np.array(json.dumps({"scene_id": frames[0].scene_id, "lane_names": lane_names}))
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def read_shard(path: Path) -> list[LabelledSample]:
    """The frames of a shard, array for array as `extract_frames` made them (candidates None)."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    meta = json.loads(str(arrays["meta"]))
    lane_names = meta["lane_names"]  # one list for every frame of the shard
    starts = arrays["agent_start"]
    frames = []
    for k in range(len(starts) - 1):
        rows = slice(int(starts[k]), int(starts[k + 1]))
        lanes, nbrs = int(arrays["lane_width"][k]), int(arrays["nbr_width"][k])
        feats = {name: arrays[name][rows] for name in _BATCH_ARRAYS}
        feats["lanes"], feats["lane_mask"] = feats["lanes"][:, :lanes], feats["lane_mask"][:, :lanes]
        first_lane = arrays["first_lane"][rows, :lanes]
        feats["nbr_idx"] = feats["nbr_idx"][:, :nbrs] - starts[k]
        feats["nbr_rel"], feats["nbr_mask"] = feats["nbr_rel"][:, :nbrs], feats["nbr_mask"][:, :nbrs]
        frames.append(
            LabelledSample(
                scene_id=meta["scene_id"],
                t0=int(arrays["t0"][k]),
                features=FeatureBatch(**feats, first_lane=first_lane, lane_names=lane_names),
                candidates=None,
                **{name: arrays[name][rows] for name in _LABEL_ARRAYS},
            )
        )
    return frames


def with_velocities(scene: Scene, rule: str) -> Scene:
    """scene with the velocities of a rule of VELOCITY_RULES (module docstring): itself for `given`."""
    if rule == "given":
        return scene
    if rule == "backward":
        from edge_pred.data.av1 import backward_difference_velocities

        return dataclasses.replace(scene, velocities=backward_difference_velocities(scene.positions, scene.valid))
    raise ValueError(f"unknown velocities {rule!r}; use one of {', '.join(VELOCITY_RULES)}")


def _extract(source: SceneSource, settings: ExtractSettings, report: LoadReport) -> list[LabelledSample]:
    """Every frame of one source with the settings' velocities (none when it cannot be loaded or has no target:
    counted in `report`)."""
    from edge_pred.data import load_scenes
    from edge_pred.data.windows import extract_frames

    for loaded in load_scenes([source], report):
        scene = with_velocities(loaded, settings.velocities)
        try:
            frames = list(extract_frames(scene, settings.stride, settings.agents, settings.max_lanes, settings.lane_horizon_s))
        except ValueError as exc:
            report.skip(f"{source.name}: no frames ({exc})")
            return []
        if not frames:
            report.skip(f"{source.name}: no frame with a target")
        return frames
    return []


def build_shards(
    sources: list[SceneSource], settings: ExtractSettings, cache_dir: Path, report: LoadReport, desc: str
) -> list[ShardInfo]:
    """A shard per source, extracted now unless the cache has it; sources without a frame are left out."""
    import sys

    from tqdm import tqdm

    cache_dir.mkdir(parents=True, exist_ok=True)
    shards, extracted = [], 0
    for source in tqdm(sources, desc=desc, unit="file", file=sys.stderr):
        path = cache_dir / f"{shard_key(source, settings)}.npz"
        index = path.with_suffix(".targets.npy")
        if not (path.exists() and index.exists()):
            frames = _extract(source, settings, report)
            if not frames:
                continue
            write_shard(path, frames)
            tmp = index.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, np.array([int(f.is_target.sum()) for f in frames]))
            tmp.replace(index)  # last: an index on disk means its shard is complete
            extracted += 1
        shards.append(ShardInfo(path, source, np.load(index)))
    log.info("%s: %d shard(s) in %s (%d extracted now)", desc, len(shards), cache_dir, extracted)
    return shards


def cached_scene_frames(
    sources: list[SceneSource], settings: ExtractSettings, cache_dir: Path, report: LoadReport, desc: str
) -> Iterator[tuple[LaneMap, list[LabelledSample]]]:
    """(lane map, frames) of each source with a frame, one scene at a time, through the shard cache; a progress
    bar on stderr for the extraction (`desc: frames`) and one for the scenes as they are consumed (`desc`)."""
    import sys

    from tqdm import tqdm

    shards = build_shards(sources, settings, cache_dir, report, f"{desc}: frames")
    for shard in tqdm(shards, desc=desc, unit="scene", file=sys.stderr):
        yield shard.source.load().lane_map, read_shard(shard.path)


def epoch_batches(
    shards: list[ShardInfo], batch_targets: int, seed: int, epoch: int, window: int = 8
) -> list[list[tuple[int, int]]]:
    """One epoch's batches as (shard, frame) pairs: the shards in a seeded random order, `window` shards at a time
    shuffled together and grouped into whole frames of about `batch_targets` targets each. Reading a batch
    then needs at most the shards of one window in memory."""
    rng = np.random.default_rng([seed, epoch])
    order = rng.permutation(len(shards))
    batches: list[list[tuple[int, int]]] = []
    for w in range(0, len(order), window):
        pairs = [(int(s), f) for s in order[w : w + window] for f in range(shards[s].num_frames)]
        count = 0
        batches.append([])
        for k in rng.permutation(len(pairs)):
            if count >= batch_targets:
                batches.append([])
                count = 0
            shard, frame = pairs[k]
            batches[-1].append((shard, frame))
            count += int(shards[shard].targets[frame])
    return [b for b in batches if b]


class ShardReader:
    """Frames by (shard, frame), keeping the most recently read `keep` shards in memory."""

    def __init__(self, shards: list[ShardInfo], keep: int = 8) -> None:
        self.shards, self.keep = shards, keep
        self._loaded: dict[int, list[LabelledSample]] = {}

    def frames(self, pairs: list[tuple[int, int]]) -> list[LabelledSample]:
        return [self._shard(s)[f] for s, f in pairs]

    def _shard(self, index: int) -> list[LabelledSample]:
        if index not in self._loaded:
            if len(self._loaded) >= self.keep:
                self._loaded.pop(next(iter(self._loaded)))
            self._loaded[index] = read_shard(self.shards[index].path)
        return self._loaded[index]
