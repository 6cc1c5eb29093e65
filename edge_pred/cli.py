"""`edge-pred` command line: one sub-command per module, each module exposing add_arguments and run."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# sub-command -> (module with add_arguments(parser) and run(args) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("edge_pred.runtime.node", "serve predictions over zenoh from perception frames, logging to MCAP"),
    "replay": ("edge_pred.runtime.replay", "replay a serve MCAP log through the same pipeline and compare"),
    "sim": ("edge_pred.runtime.sim", "publish a scene as 10 Hz perception frames over zenoh"),
    "log": ("edge_pred.runtime.recover", "MCAP log tools: recover a file whose writer died"),
    "eval": ("edge_pred.evaluate", "evaluate a predictor on a data set (Markdown table, JSON report)"),
    "export": ("edge_pred.export", "export a checkpoint to ONNX with its manifest, and validate ONNX Runtime against torch"),
    "train": ("edge_pred.train", "train LaneAttention on a data set (checkpoints in --out)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="edge-pred", description="On-vehicle LaneAttention trajectory prediction")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at debug level")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        command = sub.add_parser(name, help=help_text, description=help_text)
        importlib.import_module(module).add_arguments(command)
        command.set_defaults(module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return int(importlib.import_module(args.module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
