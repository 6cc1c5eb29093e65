"""How far apart two predictors really are on one data set: the difference of their K=1 FDE, minFDE6 and
MR6 on the same targets, with a 95% interval from a block bootstrap, beside each one's own interval.

    .venv/bin/python tools/paired_bootstrap.py --data commonroad:../shared/data/commonroad-ngsim --split val \
        --baseline onnx:runs/before/lane_attention.onnx --predictor onnx:export/lane_attention.onnx \
        [--block-s 30] [--resamples 2000] [--baseline-velocities given|backward] [--velocities given|backward] \
        [--holdout-location NAME ...]

The targets and frames are `edge-pred eval`'s (stride 5, every agent, the shard cache, lanes looked up with
the models' max_lanes, which must agree), each side's frames with its own velocity rule (the rule its model
was trained on, say), scored where both sides score a target (it has a candidate lane on both). A vehicle is a target in many consecutive frames, so targets are
not independent: the bootstrap resamples whole blocks, the targets of one scene whose t0 falls in the same
--block-s seconds, with replacement, and recomputes every metric of both predictors on the same draw. The
interval of the difference is the evaluation's noise for this comparison (which targets happen to be in
the split), not a training seed's. `--holdout-location NAME` (repeatable) scores that location's files alone,
as `edge-pred eval` does: compare two models each trained without it with `--split all`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_pred.contract import DT_S  # noqa: E402
from edge_pred.data import LoadReport, scene_sources  # noqa: E402
from edge_pred.data.shards import ExtractSettings, cached_scene_frames, default_cache_dir  # noqa: E402
from edge_pred.export.manifest import VELOCITY_RULES  # noqa: E402
from edge_pred.data.windows import LabelledSample  # noqa: E402
from edge_pred.metrics import MISS_THRESHOLD_M, target_errors  # noqa: E402
from edge_pred.prediction import Prediction  # noqa: E402
from edge_pred.predictors import lane_horizon_for, make_predictor, max_lanes_for  # noqa: E402

STRIDE = 5  # edge-pred eval's default
METRICS = ("FDE (K=1)", "minFDE6", "MR6")


def per_target(prediction: Prediction, frame: LabelledSample, keep: np.ndarray, lane_map) -> np.ndarray:
    """(N, 3): K=1 FDE, minFDE6 and the miss of the best of 6 (0/1) of the kept targets of a frame."""
    feats = frame.features
    rows = Prediction(xy=prediction.xy[keep], sigma=prediction.sigma[keep], prob=prediction.prob[keep],
                      lane_index=prediction.lane_index[keep])
    errors = target_errors(rows, frame.future[keep], feats.origin[keep], feats.yaw[keep], lane_map)
    return np.stack([errors.fde, errors.minfde6, (errors.minfde6 > MISS_THRESHOLD_M).astype(float)], axis=1)


def frames_of(args: argparse.Namespace, predictor: str, velocities: str, max_lanes: int):
    """(lane map, frame) of every frame of the split, extracted with a side's velocity rule and its model's lane
    horizon."""
    settings = ExtractSettings(STRIDE, "all", max_lanes, velocities, lane_horizon_for(predictor))
    sources = scene_sources(args.data, args.split, only=tuple(args.holdout_location))
    for lane_map, frames in cached_scene_frames(sources, settings, default_cache_dir(), LoadReport(), predictor):
        for frame in frames:
            yield lane_map, frame


def collect(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per target scored on both sides (a target, with a candidate lane and finite predictions on both): the
    baseline's and the predictor's metric values (N, 3) and its block (N,)."""
    max_lanes = {max_lanes_for(p, None) for p in (args.baseline, args.predictor)}
    if len(max_lanes) != 1:
        raise SystemExit(f"the two predictors look up lanes differently (max_lanes {sorted(max_lanes)}): no common targets")
    lanes = max_lanes.pop()
    sides = [(make_predictor(p), frames_of(args, p, v, lanes))
             for p, v in ((args.baseline, args.baseline_velocities), (args.predictor, args.velocities))]
    values: tuple[list, list] = ([], [])
    blocks: list[str] = []
    block_steps = max(1, round(args.block_s / DT_S))
    for (lane_map, frame_a), (_, frame_b) in zip(*(frames for _, frames in sides), strict=True):
        if (frame_a.scene_id, frame_a.t0) != (frame_b.scene_id, frame_b.t0):
            raise SystemExit(f"the two sides' frames differ: {frame_a.scene_id}@{frame_a.t0} vs {frame_b.scene_id}@{frame_b.t0}")
        predictions = [predictor.predict(f.features) for (predictor, _), f in zip(sides, (frame_a, frame_b))]
        keep = frame_a.is_target & frame_b.is_target
        for prediction, frame in zip(predictions, (frame_a, frame_b)):
            finite = np.isfinite(prediction.xy).all(axis=(1, 2, 3)) & np.isfinite(prediction.prob).all(axis=1)
            keep &= frame.features.lane_mask.any(axis=1) & finite
        for side, prediction, frame in zip(values, predictions, (frame_a, frame_b)):
            side.append(per_target(prediction, frame, keep, lane_map))
        blocks += [f"{frame_a.scene_id}:{frame_a.t0 // block_steps}"] * int(keep.sum())
    a, b = (np.concatenate(side) for side in values)
    return a, b, np.unique(np.array(blocks), return_inverse=True)[1]


def bootstrap_means(values: np.ndarray, block: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    """(resamples, 3) metric means over draws of whole blocks with replacement (targets weighted by count)."""
    count = block.max() + 1
    sums = np.zeros((count, values.shape[1]))
    np.add.at(sums, block, values)
    sizes = np.bincount(block, minlength=count)
    draws = np.random.default_rng(seed).multinomial(count, np.full(count, 1.0 / count), size=resamples)
    return (draws @ sums) / (draws @ sizes)[:, None]


def interval(samples: np.ndarray, signed: bool = False) -> str:
    low, high = np.percentile(samples, [2.5, 97.5])
    return f"[{low:+.3f}, {high:+.3f}]" if signed else f"[{low:.3f}, {high:.3f}]"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="val", choices=("train", "val", "all"))
    parser.add_argument("--baseline", required=True, help="predictor A (as edge-pred eval's --predictor)")
    parser.add_argument("--predictor", required=True, help="predictor B, compared with A")
    parser.add_argument("--velocities", default="given", choices=VELOCITY_RULES, help="the predictor's frames' velocities")
    parser.add_argument("--baseline-velocities", default="given", choices=VELOCITY_RULES, help="the baseline's")
    parser.add_argument("--block-s", type=float, default=30.0, help="seconds of t0 per bootstrap block")
    parser.add_argument("--holdout-location", action="append", default=[], metavar="NAME", help="only this location's files")
    parser.add_argument("--resamples", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    a, b, block = collect(args)
    draws_a, draws_b = (bootstrap_means(v, block, args.resamples, args.seed) for v in (a, b))
    where = ", ".join([args.split, *args.holdout_location])
    print(f"A = {args.baseline} (velocities {args.baseline_velocities}), B = {args.predictor} (velocities "
          f"{args.velocities}) on {args.data} ({where}): "
          f"{len(a)} targets in {block.max() + 1} blocks of {args.block_s:g} s, {args.resamples} resamples")
    print("| metric | A | A's 95% interval | B | B's 95% interval | B - A | its 95% interval |\n|---|---|---|---|---|---|---|")
    for k, name in enumerate(METRICS):
        mean_a, mean_b = a[:, k].mean(), b[:, k].mean()
        print(f"| {name} | {mean_a:.3f} | {interval(draws_a[:, k])} | {mean_b:.3f} | "
              f"{interval(draws_b[:, k])} | {mean_b - mean_a:+.3f} | {interval(draws_b[:, k] - draws_a[:, k], signed=True)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
