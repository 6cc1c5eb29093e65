"""Is a data set's given velocity causal, and how much does a predictor depend on it?

    .venv/bin/python tools/velocity_source.py --data interaction:../shared/data/interaction --split val \
        [--predictor onnx:export/lane_attention.onnx --predictor cv]

First, over every valid step with valid neighbours, how far the loader's velocity is from the backward,
central and forward differences of the positions (median and mean, m/s), and how far the heading is from the
velocity's direction (moving faster than 2 m/s, degrees). A velocity that matches the forward difference
uses the next position. Then, for each --predictor (one that fits nothing: cv, lane-follow, onnx:,
checkpoint:), the `edge-pred eval` metrics (stride 5, every complete track) with the given velocities and
with the causal backward differences of `edge_pred.data.av1` put in their place (`edge-pred eval --velocities
backward`: the same settings, in shards of their own), one Markdown row each.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_pred.data import SceneSource, scene_sources  # noqa: E402
from edge_pred.evaluate import DEFAULT_STRIDE, evaluate  # noqa: E402
from edge_pred.predictors import lane_horizon_for, make_predictor, max_lanes_for  # noqa: E402
from edge_pred.scene import Scene  # noqa: E402

DT_S = 0.1
MOVING_MPS = 2.0


def _wrapped(angle: np.ndarray) -> np.ndarray:
    return np.abs((angle + np.pi) % (2 * np.pi) - np.pi)


def velocity_gaps(scene: Scene) -> dict[str, np.ndarray]:
    """Per interior valid step: |v - difference| (m/s) for each difference, and the heading's gap (rad) to the
    velocity's direction at steps faster than MOVING_MPS."""
    p, v, ok = scene.positions, scene.velocities, scene.valid
    inner = ok[:, 1:-1] & ok[:, :-2] & ok[:, 2:]
    back = (p[:, 1:-1] - p[:, :-2]) / DT_S
    fwd = (p[:, 2:] - p[:, 1:-1]) / DT_S
    vel = v[:, 1:-1]
    gaps = {name: np.linalg.norm(vel - d, axis=-1)[inner] for name, d in
            (("backward", back), ("central", (back + fwd) / 2), ("forward", fwd))}  # fmt: skip
    moving = inner & (np.linalg.norm(vel, axis=-1) > MOVING_MPS)
    gaps["heading"] = _wrapped(scene.headings[:, 1:-1] - np.arctan2(vel[..., 1], vel[..., 0]))[moving]
    return gaps


def print_velocity_gaps(sources: list[SceneSource]) -> None:
    collected: dict[str, list[np.ndarray]] = {}
    for source in sources:
        for name, gap in velocity_gaps(source.load()).items():
            collected.setdefault(name, []).append(gap)
    print("| given velocity vs | steps | median | mean |\n|---|---|---|---|")
    for name, parts in collected.items():
        gap = np.concatenate(parts)
        scale, unit = (np.degrees(1.0), "deg") if name == "heading" else (1.0, "m/s")
        label = "its direction (heading)" if name == "heading" else f"{name} difference"
        print(f"| {label} | {gap.size} | {np.median(gap) * scale:.4f} {unit} | {gap.mean() * scale:.4f} {unit} |")


def eval_row(predictor_spec: str, sources: list[SceneSource], args: argparse.Namespace, velocities: str) -> str:
    settings = argparse.Namespace(predictor=predictor_spec, data=args.data, split=args.split, stride=DEFAULT_STRIDE,
                                  agents="all", holdout_location=[], cache_dir=None, velocities=velocities,
                                  max_lanes=max_lanes_for(predictor_spec, None),
                                  lane_horizon_s=lane_horizon_for(predictor_spec))  # fmt: skip
    report = evaluate(make_predictor(predictor_spec, train_frames=iter(())), sources, settings)
    m = report.all
    label = "given" if velocities == "given" else "backward differences"
    return f"| {predictor_spec} | {label} | {report.n} | {m.k1.fde:.3f} | {m.k6.minfde:.3f} | {m.k6.mr:.3f} |"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="data spec, as for edge-pred eval")
    parser.add_argument("--split", default="val", choices=("train", "val", "all"))
    parser.add_argument("--predictor", action="append", default=[], help="cv, lane-follow, onnx:PATH or checkpoint:PATH; repeatable")
    args = parser.parse_args()
    sources = scene_sources(args.data, args.split, None)
    print_velocity_gaps(sources)
    if not args.predictor:
        return 0
    print("\n| predictor | velocities | n | FDE (K=1) | minFDE6 | MR6 |\n|---|---|---|---|---|---|")
    for spec in args.predictor:
        for velocities in ("given", "backward"):
            print(eval_row(spec, sources, args, velocities), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
