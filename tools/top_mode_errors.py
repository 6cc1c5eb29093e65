"""Where a predictor's most probable mode goes wrong: its FDE, length error and lane choice by how far the
vehicle actually drove in the 3 s, beside the share of overshooting paths.

    .venv/bin/python tools/top_mode_errors.py --data interaction:../shared/data/interaction --split val \
        --predictor onnx:export/lane_attention.onnx [--holdout-location NAME] [--velocities given|backward]

Prints one Markdown row per bucket of driven distance (the targets and frames of `edge-pred eval`, stride 5):
targets, top-mode FDE, mean (predicted - driven) path length, the share of top-mode paths longer than
1.2 x the driven path + 0.5 m (overshoot), and the share whose lane is the ground-truth lane (model only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_pred.data import LoadReport, scene_sources  # noqa: E402
from edge_pred.data.shards import ExtractSettings, cached_scene_frames, default_cache_dir  # noqa: E402
from edge_pred.export.manifest import VELOCITY_RULES  # noqa: E402
from edge_pred.predictors import lane_horizon_for, make_predictor, max_lanes_for  # noqa: E402

BUCKETS_M = ((0.0, 1.0), (1.0, 10.0), (10.0, float("inf")))
HEADER = ("| driven in 3 s | targets | top-mode FDE | length error (m) | overshoot share | top lane = true lane |\n"
          "|---|---|---|---|---|---|")  # fmt: skip


def path_length(xy: np.ndarray) -> np.ndarray:
    """Length (N,) of paths (N, T, 2) that start at the origin (the agent frame's)."""
    steps = np.diff(np.concatenate([np.zeros_like(xy[:, :1]), xy], axis=1), axis=1)
    return np.linalg.norm(steps, axis=-1).sum(axis=1)


def collect(args: argparse.Namespace) -> dict[str, np.ndarray]:
    """Per scored target: driven and predicted path length, top-mode FDE, whether its lane is the true one."""
    train = scene_sources(args.data, "train", exclude=tuple(args.holdout_location))
    settings = ExtractSettings(5, "all", max_lanes_for(args.predictor, None), args.velocities, lane_horizon_for(args.predictor))
    fit = (f for _, frames in cached_scene_frames(train, settings, default_cache_dir(), LoadReport(), "fit") for f in frames)
    predictor = make_predictor(args.predictor, train_frames=fit)
    sources = scene_sources(args.data, args.split, only=tuple(args.holdout_location))
    parts: dict[str, list[np.ndarray]] = {"driven": [], "predicted": [], "fde": [], "lane_ok": []}
    for _, frames in cached_scene_frames(sources, settings, default_cache_dir(), LoadReport(), "predict"):
        for frame in frames:
            prediction = predictor.predict(frame.features)
            rows = np.flatnonzero(frame.is_target & frame.features.lane_mask.any(axis=1))
            top = np.argmax(prediction.prob[rows], axis=1)
            xy = prediction.xy[rows, top]
            future = frame.future[rows]
            parts["driven"].append(path_length(future))
            parts["predicted"].append(path_length(xy))
            parts["fde"].append(np.linalg.norm(xy[:, -1] - future[:, -1], axis=-1))
            parts["lane_ok"].append(prediction.lane_index[rows, top] == frame.target_lane[rows])
    return {k: np.concatenate(v) for k, v in parts.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="val", choices=("train", "val", "all"))
    parser.add_argument("--predictor", required=True)
    parser.add_argument("--holdout-location", action="append", default=[])
    parser.add_argument("--velocities", default="given", choices=VELOCITY_RULES, help="the frames' velocities (the model's rule)")
    args = parser.parse_args()
    values = collect(args)
    where = ", ".join([args.split, *args.holdout_location])
    print(f"{args.predictor} on {args.data} ({where}), velocities {args.velocities}")
    print(HEADER)
    for low, high in BUCKETS_M:
        rows = (values["driven"] > low) & (values["driven"] <= high)
        if low == 0.0:
            rows |= values["driven"] == 0.0
        over = values["predicted"][rows] > 1.2 * values["driven"][rows] + 0.5
        error = values["predicted"][rows] - values["driven"][rows]
        lane = "-" if args.predictor in ("cv", "cv-fan") else f"{values['lane_ok'][rows].mean():.3f}"
        print(f"| {low:g} to {high:g} m | {int(rows.sum())} | {values['fde'][rows].mean():.3f} | {error.mean():+.3f} | "
              f"{over.mean():.3f} | {lane} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
