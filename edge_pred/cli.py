"""`edge-pred` command line: every sub-command's arguments, and the module whose `run(args) -> int` runs it.

Building the parser imports nothing heavy (no numpy, numba, onnxruntime, zenoh, torch: `edge-pred --help`
stays fast, tests/test_imports.py and tools/bench_cli.py check it); a sub-command's module is imported
only to run it.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from edge_pred.contract import LANE_HORIZON_S, MAX_LANES
from edge_pred.evaluate import DEFAULT_STRIDE
from edge_pred.export import DEFAULT_MODEL, DEFAULT_OPSET
from edge_pred.runtime.sim import DEFAULT_DATA

DATA_HELP = "data spec: commonroad:PATH, av2:PATH, av1:PATH, interaction:PATH or synthetic:SEED, several joined by +"
CACHE_HELP = "where extracted frames are cached as shards (default $XDG_CACHE_HOME/edge-pred/frames)"
VELOCITIES_HELP = ("given: the data's own velocities (INTERACTION's are a smoothed track's derivative, not causal); "
                   "backward: the causal backward differences of the positions, as serve derives them (default given)")


def positive_seconds(text: str) -> float:
    """An argparse type: a number of seconds > 0."""
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds > 0")
    return value


def data_source_arguments(parser: argparse.ArgumentParser, holdout_help: str) -> None:
    """What eval and train share beside --data: the AV1 map folder, held-out locations, the frame cache, the
    velocity rule (the choices are edge_pred.export.manifest.VELOCITY_RULES, not imported here: it pulls numpy)."""
    parser.add_argument("--map-dir", help="map folder (av1 data)")
    parser.add_argument("--holdout-location", action="append", default=[], metavar="NAME", help=holdout_help)
    parser.add_argument("--cache-dir", type=Path, help=CACHE_HELP)
    parser.add_argument("--velocities", choices=("given", "backward"), default="given", help=VELOCITIES_HELP)


def serve_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="serve.toml (default: the shipped one, runtime/serve.toml)")
    parser.add_argument("--model", type=Path, help="ONNX model (overrides model.path)")
    parser.add_argument("--map", type=Path, help="lane map file (overrides map.path)")
    parser.add_argument("--log-dir", type=Path, help="MCAP log folder (overrides log.dir)")
    parser.add_argument("--zenoh-config", type=Path, help="zenoh json5 (overrides zenoh.config)")
    parser.add_argument("--budget-ms", type=float, help="latency budget per frame (overrides budget.budget_ms)")
    parser.add_argument("--max-agents", type=int, help="objects given to the model (overrides budget.max_agents)")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")


REPLAY_BATCH_FRAMES = 8  # replay's default: consecutive frames whose model inputs go to the model in one call


def replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", type=Path, nargs="+", help="serve MCAP log file(s), rotated files in order")
    parser.add_argument("--model", type=Path, help="replay with this ONNX model instead of the recorded one (A/B)")
    parser.add_argument("--map", type=Path, help="lane map (default: the one the log's metadata names)")
    parser.add_argument("--plot", type=Path, help="write pictures and index.md into this folder (needs the plots extra)")
    parser.add_argument("--plot-frames", type=int, default=4, help="how many scenes to draw (default: 4)")
    parser.add_argument("--plot-object", action="append", default=[], metavar="ID",
                        help="draw this object up close over a few frames (repeatable; with --plot)")
    parser.add_argument("--json", type=Path, help="write the report as JSON")
    parser.add_argument("--batch-frames", type=int, default=REPLAY_BATCH_FRAMES, metavar="K",
                        help="consecutive frames given to the model in one call (1: frame by frame, as serve; "
                        "default: %(default)s)")


def sim_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default=DEFAULT_DATA, help="data spec of the scene (default: %(default)s)")
    parser.add_argument("--scene-index", type=int, default=0, help="which scene of the spec (default: 0)")
    parser.add_argument("--zenoh-config", type=Path,
                        help="zenoh json5 of serve; sim connects to its listen endpoints (default: the shipped runtime/zenoh.json5)")
    parser.add_argument("--interface", choices=("edge_pred", "autoware"), default="edge_pred",
                        help="edge_pred: JSON perception frames; autoware: TrackedObjects over rmw_zenoh (default: %(default)s)")
    parser.add_argument("--topic", help="perception key (edge_pred, default edge_pred/perception/objects) or ROS 2 topic "
                        "(autoware, default /perception/object_recognition/tracking/objects)")
    parser.add_argument("--domain-id", type=int, default=0, help="autoware: ROS_DOMAIN_ID (default: 0)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="frames per second (default: 10)")
    parser.add_argument("--loops", type=int, default=1, help="play the scene this many times")
    parser.add_argument("--steps", type=int, help="stop after this many frames")
    parser.add_argument("--wait-s", type=float, default=20.0, help="wait this long for serve's subscriber")
    parser.add_argument("--no-velocity", action="store_true", help="leave vx/vy out (serve derives them)")
    parser.add_argument("--write-map", type=Path, help="write the scene's lane map (edge_pred.LaneMap/1) and exit")


def log_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="log_command", required=True)
    rec = sub.add_parser("recover", help="rewrite what is readable of an MCAP file whose writer died")
    rec.add_argument("broken", type=Path, help="the damaged MCAP file")
    rec.add_argument("-o", "--output", type=Path, required=True, help="the recovered, finished MCAP file")


def eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", required=True,
        help=DATA_HELP,
    )  # fmt: skip
    parser.add_argument("--split", default="val", choices=("train", "val", "all"), help="file split to evaluate (default val)")
    parser.add_argument("--predictor", default="cv", help="cv, cv-fan, lane-follow, checkpoint:PATH or onnx:PATH (default cv)")
    parser.add_argument("--json", type=Path, help="write the JSON report to this file")
    parser.add_argument("--agents", default="all", choices=("all", "focal"), help="targets: every complete track or focal agents only")
    parser.add_argument("--stride", type=int, default=DEFAULT_STRIDE, help=f"steps between frames (default {DEFAULT_STRIDE})")
    data_source_arguments(parser, "evaluate on this location only (a predictor that fits, cv-fan, fits without it); "
                          "repeatable")
    parser.add_argument("--max-lanes", type=int,
                        help=f"candidate lanes per agent (default: the model's, from its manifest or checkpoint; {MAX_LANES} for baselines)")


def export_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, help="checkpoint written by `edge-pred train` (the torch reference)")
    parser.add_argument("--out", type=Path, default=DEFAULT_MODEL, help=f"ONNX file to write (default {DEFAULT_MODEL})")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset, >= 18 (default {DEFAULT_OPSET})")
    parser.add_argument(
        "--check",
        type=Path,
        metavar="MODEL",
        help="only validate MODEL against its manifest and torch (the checkpoint from --checkpoint or the manifest)",
    )
    parser.add_argument(
        "--decode-lanes",
        type=int,
        help="decode only the N most probable lanes per agent (H = N x speed hypotheses; 0: every candidate lane; "
        "default: the checkpoint's setting)",
    )
    parser.add_argument(
        "--plain",
        action="store_true",
        help="export the model as trained, without the export rewrites (edge_pred.export.rewrite; slower; for comparison)",
    )


def train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", required=True,
        help=DATA_HELP,
    )  # fmt: skip
    parser.add_argument("--extra-data", action="append", default=[], help="further data spec mixed into training only")
    parser.add_argument("--variant", default="full", help="lstm-vel, lstm-posvel, lane, full or full-speed (default full)")
    parser.add_argument("--hidden", type=int, default=64, help="hidden size (default 64)")
    parser.add_argument("--lane-dim", type=int, default=128, help="lane feature width (default 128, the paper's)")
    parser.add_argument(
        "--decode-lanes",
        type=int,
        default=0,
        help="lanes decoded per agent at inference and validation, most probable first (default 0: every lane)",
    )
    parser.add_argument("--speed-hypotheses", type=int, help="trajectories per lane (default: 6 for full-speed, else 1)")
    parser.add_argument(
        "--decoder", choices=("lstm", "mlp"), default="lstm",
        help="lstm: the paper's recurrent decoder; mlp: one MLP emitting every step at once (default lstm)",
    )  # fmt: skip
    parser.add_argument("--epochs", type=int, default=20, help="epochs (default 20)")
    parser.add_argument("--low-lr-epochs", type=int, default=4, help="final epochs at lr / 10 (default 4)")
    parser.add_argument("--batch-size", type=int, default=1024, help="targets per batch (default 1024)")
    parser.add_argument("--lr", type=float, default=1e-2, help="initial Adam learning rate (default 1e-2)")
    parser.add_argument(
        "--displacement-weight", type=float, default=3.0,
        help="weight of the winning hypothesis' mean displacement (m), added to its NLL (default 3)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of weights and batch order (default 0)")
    parser.add_argument("--stride", type=int, default=2, help="steps between training frames (default 2)")
    parser.add_argument("--extra-stride", type=int, help="steps between the --extra-data specs' training frames (default: --stride)")
    parser.add_argument("--val-stride", type=int, default=5, help="steps between validation frames (default 5, as eval)")
    parser.add_argument("--max-lanes", type=int, default=MAX_LANES, help=f"candidate lanes per agent (default {MAX_LANES})")
    parser.add_argument("--lane-horizon", type=positive_seconds, default=LANE_HORIZON_S, metavar="SECONDS",
                        help=f"candidate lanes reach this long ahead at the agent's speed (default {LANE_HORIZON_S:g}; "
                        "the model's manifest keeps it for serve and eval)")
    data_source_arguments(parser, "leave this location (e.g. DR_USA_Roundabout_FT, Lankershim) out of training and "
                          "validation; repeatable")
    parser.add_argument("--threads", type=int, default=0, help="torch threads per process (default: torch's choice)")
    parser.add_argument("--out", type=Path, required=True, help="output folder for model.pt and last.pt")
    parser.add_argument("--resume", type=Path, help="continue from this last.pt")


# sub-command -> (module with run(args) -> int, one-line help, its arguments)
COMMANDS: dict[str, tuple[str, str, Callable[[argparse.ArgumentParser], None]]] = {
    "serve": ("edge_pred.runtime.node", "serve predictions over zenoh from perception frames, logging to MCAP",
              serve_arguments),
    "replay": ("edge_pred.runtime.replay", "replay a serve MCAP log through the same pipeline and compare",
               replay_arguments),
    "sim": ("edge_pred.runtime.sim", "publish a scene as 10 Hz perception frames over zenoh", sim_arguments),
    "log": ("edge_pred.runtime.recover", "MCAP log tools: recover a file whose writer died", log_arguments),
    "eval": ("edge_pred.evaluate", "evaluate a predictor on a data set (Markdown table, JSON report)", eval_arguments),
    "export": ("edge_pred.export.exporter",
               "export a checkpoint to ONNX with its manifest, and validate ONNX Runtime against torch", export_arguments),
    "train": ("edge_pred.train", "train LaneAttention on a data set (checkpoints in --out)", train_arguments),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="edge-pred", description="On-vehicle LaneAttention trajectory prediction")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at debug level")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text, add_arguments) in COMMANDS.items():
        command = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(command)
        command.set_defaults(module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return int(importlib.import_module(args.module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
