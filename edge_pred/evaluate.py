"""`edge-pred eval`: run a predictor over the frames of a data set; Markdown table on stdout, JSON report.

Every agent of a frame goes through the predictor (the others are its neighbours); the targets of
`edge_pred.data.windows` with at least one candidate lane are scored (`edge_pred.metrics`). Files or frames
that cannot be read and targets without a candidate lane are counted in the report's `skipped`. Lanes are
looked up with the model's max_lanes (an `onnx:` model's manifest, a `checkpoint:`'s meta), as serve does,
unless --max-lanes says otherwise. --velocities backward puts the causal backward differences of the positions in
place of the data's velocities (edge_pred.data.shards), for the frames scored and those a predictor fits on;
the report's `data` then says so.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from edge_pred.data import LoadReport, SceneSource
    from edge_pred.data.windows import LabelledSample
    from edge_pred.metrics import EvalReport
    from edge_pred.prediction import Predictor

log = logging.getLogger(__name__)

DEFAULT_STRIDE = 5


def velocities_of(args: argparse.Namespace) -> str:
    """The --velocities rule of the eval settings (`given` for settings made without one, as by tools/)."""
    return getattr(args, "velocities", None) or "given"


def lane_horizon_of(args: argparse.Namespace) -> float:
    """The lane horizon of the eval settings: the model's (`run` sets it), LANE_HORIZON_S for settings made
    without one."""
    from edge_pred.contract import LANE_HORIZON_S

    return getattr(args, "lane_horizon_s", None) or LANE_HORIZON_S


def data_label(args: argparse.Namespace) -> str:
    """The report's `data`: the spec, and the velocity rule where it is not the data's own (`given`)."""
    rule = velocities_of(args)
    return args.data if rule == "given" else f"{args.data} (velocities: {rule})"


def _cached_frames(sources: list[SceneSource], args: argparse.Namespace, report: LoadReport, desc: str):
    """(lane map, frames) per scene of sources, through the shard cache, with the eval settings."""
    from edge_pred.data.shards import ExtractSettings, cached_scene_frames, default_cache_dir

    settings = ExtractSettings(args.stride, args.agents, args.max_lanes, velocities_of(args), lane_horizon_of(args))
    return cached_scene_frames(sources, settings, args.cache_dir or default_cache_dir(), report, desc)


def _train_frames(args: argparse.Namespace) -> Iterator[LabelledSample]:
    """Frames of the train split of the same data, for predictors that fit on it (loaded lazily)."""
    from edge_pred.data import LoadReport, scene_sources

    sources = scene_sources(args.data, "train", args.map_dir, exclude=tuple(args.holdout_location))
    for _, frames in _cached_frames(sources, args, LoadReport(), "fit (train)"):
        yield from frames


def evaluate(predictor: Predictor, sources: list[SceneSource], args: argparse.Namespace) -> EvalReport:
    """The EvalReport of a predictor on the scenes of sources (args: the eval settings)."""
    from edge_pred.data import LoadReport
    from edge_pred.metrics import EvalReport, MetricAccumulator, SkipCounts, summarize

    report = LoadReport()
    acc = MetricAccumulator()
    for lane_map, frames in _cached_frames(sources, args, report, f"eval {predictor.name}"):
        for frame in frames:
            acc.add_frame(predictor.predict(frame.features), frame, lane_map)
    errors, ns = acc.errors()
    return EvalReport(
        predictor=args.predictor,
        data=data_label(args),
        split=args.split,
        stride=args.stride,
        agents=args.agents,
        n=errors.count,
        n_ns=int(ns.sum()),
        all=summarize(errors),
        ns=summarize(errors.subset(ns)),
        skipped=SkipCounts(files=report.skipped, no_lane=acc.no_lane, nonfinite=acc.nonfinite),
        holdout_locations=list(args.holdout_location),
    )


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def markdown_table(report: EvalReport) -> str:
    """The report as a Markdown table, one row per subset (all, NS)."""
    header = "| subset | n | ADE | FDE | MR | minADE3 | minFDE3 | MR3 | minADE6 | minFDE6 | MR6 | DAC | brier-minFDE6 |"
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for label, count, m in (("all", report.n, report.all), ("NS", report.n_ns, report.ns)):
        cells = [m.k1.ade, m.k1.fde, m.k1.mr, m.k3.minade, m.k3.minfde, m.k3.mr]
        cells += [m.k6.minade, m.k6.minfde, m.k6.mr, m.k6.dac, m.k6.brier_minfde]
        lines.append(f"| {label} | {count} | " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from edge_pred.data import scene_sources
    from edge_pred.errors import ManifestError
    from edge_pred.predictors import lane_horizon_for, make_predictor, max_lanes_for

    try:
        args.max_lanes = max_lanes_for(args.predictor, args.max_lanes)
        args.lane_horizon_s = lane_horizon_for(args.predictor)
        sources = scene_sources(args.data, args.split, args.map_dir, only=tuple(args.holdout_location))
        predictor = make_predictor(args.predictor, train_frames=_train_frames(args))
    except (ValueError, OSError, ManifestError) as exc:
        log.error("%s", exc)
        return 2
    report = evaluate(predictor, sources, args)
    skipped = report.skipped
    print(f"{report.predictor} on {report.data} ({report.split}); skipped: {len(skipped.files)} file(s), "
          f"{skipped.no_lane} target(s) without a lane, {skipped.nonfinite} with a non-finite prediction")
    print(markdown_table(report))
    if args.json:
        args.json.write_text(json.dumps(report.to_json(), indent=2) + "\n")
        log.info("wrote %s", args.json)
    if report.n == 0:
        log.error("no target could be evaluated")
        return 1
    return 0
