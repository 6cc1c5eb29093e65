"""Accuracy of a checkpoint when only its D most probable lanes are decoded, for several D (0: every lane).

    .venv/bin/python tools/sweep_decode_lanes.py --checkpoint runs/exp/synthetic/model.pt --decode-lanes 0,1,2,3 \
        [--data commonroad:../shared/data/commonroad-ngsim] [--split val] [--stride 5]

The frames are loaded once (the eval defaults: every complete track, stride 5, 8 candidate lanes), then the
torch model is run with each `decode_lanes` setting through the eval's own metric accumulator; one Markdown
row per setting with the same metrics as `edge-pred eval` and the CPU seconds of the predictions.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_pred.data import LoadReport, scene_sources  # noqa: E402
from edge_pred.data.shards import ExtractSettings, cached_scene_frames, default_cache_dir  # noqa: E402
from edge_pred.export.exporter import with_decode_lanes  # noqa: E402
from edge_pred.metrics import MetricAccumulator, summarize  # noqa: E402
from edge_pred.model.checkpoint import load_checkpoint  # noqa: E402
from edge_pred.model.predictor import predict_with_model  # noqa: E402
from edge_pred.predictors import trained_scope  # noqa: E402

HEADER = ("| decode_lanes | n | minFDE6 | MR6 | minADE6 | FDE1 | minFDE3 | brier-minFDE6 | NS n | NS minFDE6 | NS FDE1 "
          "| CPU s |\n|---|---|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip


def sweep_row(model, data: list, decode_lanes: int) -> str:
    """One Markdown row: the model's metrics on the loaded frames with `decode_lanes` decoded lanes."""
    model = with_decode_lanes(model, decode_lanes)
    acc = MetricAccumulator()
    start = time.process_time()
    for lane_map, frames in data:
        for frame in frames:
            acc.add_frame(predict_with_model(model, frame.features), frame, lane_map)
    seconds = time.process_time() - start
    errors, ns = acc.errors()
    every, straight_not = summarize(errors), summarize(errors.subset(ns))
    cells = [every.k6.minfde, every.k6.mr, every.k6.minade, every.k1.fde, every.k3.minfde, every.k6.brier_minfde]
    return (f"| {decode_lanes} | {errors.count} | " + " | ".join(f"{c:.4f}" for c in cells)
            + f" | {int(ns.sum())} | {straight_not.k6.minfde:.4f} | {straight_not.k1.fde:.4f} | {seconds:.1f} |")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--decode-lanes", default="0,1,2,3", help="comma-separated settings (0: every lane)")
    parser.add_argument("--data", default="commonroad:../shared/data/commonroad-ngsim")
    parser.add_argument("--split", default="val", choices=("train", "val", "all"))
    parser.add_argument("--stride", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_checkpoint(args.checkpoint)[0]
    sources = scene_sources(args.data, args.split, None)
    scope = trained_scope(f"checkpoint:{args.checkpoint}")
    settings = ExtractSettings(args.stride, "all", scope.max_lanes, scope.velocities, scope.lane_horizon_s)
    data = list(cached_scene_frames(sources, settings, default_cache_dir(), LoadReport(), args.split))
    print(f"{args.checkpoint} on {args.data} ({args.split}, stride {args.stride})\n{HEADER}")
    for decode_lanes in map(int, args.decode_lanes.split(",")):
        print(sweep_row(model, data, decode_lanes), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
