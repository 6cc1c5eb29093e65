"""Accuracy over the log: minFDE6 and miss rate of the objects scored in each frame (in 10 s bins for a log
of a minute or more), so that a bad stretch of road shows up, over all of them and over those the model
predicted (the others got the constant-velocity fallback); below, how many objects each bin scored, model
and fallback. Frames serve found over budget (every object to the fallback) are shaded. The dashed lines
are the replay report's figures over the whole log.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edge_pred.contract import DT_S
from edge_pred.metrics import MISS_THRESHOLD_M
from edge_pred.runtime.plots import figure
from edge_pred.runtime.plots.scores import BinnedScores, TargetScores, bin_scores
from edge_pred.runtime.plots.timeline import FrameTimes

SIZE_PX = (1400, 800)
LONG_LOG_S = 60.0
BIN_S = 10.0
OVER_SHADE = "#fbd5d5"


def bin_width_s(frame_s: np.ndarray) -> float | None:
    """None (per frame) for a log shorter than LONG_LOG_S, else BIN_S."""
    return BIN_S if len(frame_s) and float(frame_s.max()) >= LONG_LOG_S else None


def _shade_over_budget(ax, times: FrameTimes) -> None:
    for t in times.t_s[times.over_budget]:
        ax.axvspan(t - DT_S / 2, t + DT_S / 2, color=OVER_SHADE, lw=0, zorder=0)


def _series(ax, binned: BinnedScores, values: np.ndarray, colour: str, label: str, **style) -> None:
    centre = binned.start_s + binned.width_s / 2
    ax.plot(centre, values, color=colour, marker="o" if len(centre) <= 60 else None, ms=3, label=label, **style)


def draw_accuracy(path: Path, scores: TargetScores, frame_s: list[float], times: FrameTimes, report) -> Path:
    """report: the replay report (its k6 figures are the whole log's)."""
    frame_s = np.asarray(frame_s, dtype=float)
    width = bin_width_s(frame_s)
    binned = bin_scores(scores, frame_s, width)
    model = bin_scores(scores.subset(~scores.fallback), frame_s, width)
    per = "frame" if width is None else f"{width:.0f} s"
    fig = figure.new_figure(SIZE_PX)
    grid = fig.add_gridspec(3, 1, height_ratios=(2, 2, 1.2), left=0.06, right=0.985, bottom=0.08, top=0.93, hspace=0.1)
    fde, mr, count = (fig.add_subplot(grid[i]) for i in range(3))
    k6 = report.k6
    for ax in (fde, mr, count):
        _shade_over_budget(ax, times)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    for ax, values, model_values, colour, name in ((fde, binned.minfde6, model.minfde6, figure.MODEL_COLOUR, "minFDE6"),
                                                   (mr, binned.mr, model.mr, "#d62728", "miss rate")):
        _series(ax, binned, values, colour, f"{name} per {per}, all scored objects", lw=1.6)
        _series(ax, model, model_values, colour, f"{name}, the model's objects only", lw=1.0, ls=":", alpha=0.8)
    if k6.get("minfde") is not None:
        fde.axhline(k6["minfde"], color="0.3", ls="--", lw=1.0, label=f"whole log {k6['minfde']:.2f} m")
    if k6.get("mr") is not None:
        mr.axhline(k6["mr"], color="0.3", ls="--", lw=1.0, label=f"whole log {k6['mr']:.2f}")
    fde.set_ylabel("minFDE6 (m)", fontsize=9)
    fde.set_ylim(0, None)
    mr.set_ylabel(f"miss rate (minFDE6 > {MISS_THRESHOLD_M:.0f} m)", fontsize=9)
    mr.set_ylim(0, 1.02)
    step = (binned.width_s or DT_S) * 0.9
    centre = binned.start_s + binned.width_s / 2
    count.bar(centre, model.count, width=step, color=figure.MODEL_COLOUR, alpha=0.7, linewidth=0, label="scored: model")
    count.bar(centre, binned.count - model.count, width=step, bottom=model.count, color=figure.FALLBACK_COLOUR, alpha=0.7,
              linewidth=0, label="scored: fallback")
    count.set_ylabel("objects scored", fontsize=9)
    count.set_xlabel("time since the log's first frame (s)", fontsize=9)
    handles, labels = count.get_legend_handles_labels()
    if times.over_budget.any():
        from matplotlib.patches import Patch

        handles, labels = handles + [Patch(color=OVER_SHADE)], labels + ["frame over budget (all fallback)"]
    count.legend(handles, labels, loc="upper right", fontsize=8, framealpha=0.9)
    for ax in (fde, mr):
        ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
        ax.tick_params(labelbottom=False)
    for ax in (fde, mr, count):
        ax.set_xlim(-DT_S, max(float(frame_s.max()) if len(frame_s) else 0.0, DT_S) + DT_S)
    fde.set_title(f"Accuracy over the log: {k6.get('n', 0)} objects scored (an object is scored in a frame when the log "
                  "saw it for the next 3 s)", fontsize=11, loc="left")
    return figure.save(fig, path)
