"""The timing chart: where each frame's time went over the whole log.

Top: each received frame's stage times stacked (decode, tracks, lanes, features, inference, publish, log,
and `other`: latency in no stage, such as waiting in the queue), the budget as a line, frames over budget
(every object to the fallback) and stale frames (a newer one waiting; never predicted) marked above.
Below: each frame's objects, those the model predicted and the fallbacks by reason. Right: latency p50 and
p99 of the predicted frames by object count (`timeline.latency_buckets`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edge_pred.runtime.plots import figure
from edge_pred.runtime.plots.timeline import REASONS, FrameTimes, latency_buckets

SIZE_PX = (1400, 900)
STAGE_COLOURS = ("#8dd3c7", "#bebada", "#80b1d3", "#fdb462", "#1f5fa8", "#fb8072", "#b3de69", "#d9d9d9")
REASON_COLOURS = {"history": "#fdd0a2", "class": "#c7e9c0", "no_lane": "#fc9272", "agent_cap": "#9e9ac8", "over_budget": "#e6550d"}
OVER_COLOUR, STALE_COLOUR, BUDGET_COLOUR = "#d62728", "0.45", "#d62728"
BARS_UP_TO = 1500


def _frames(n: int) -> str:
    return f"{n} frame" if n == 1 else f"{n} frames"


def stacked(ax, t: np.ndarray, layers: list[np.ndarray], colours: list, labels: list[str], alpha: float = 1.0) -> np.ndarray:
    """layers (each (F,)) stacked per frame at times t: bars for up to BARS_UP_TO frames, filled steps
    beyond (bars too thin to see); returns the top of the stack (F,)."""
    bottom = np.zeros(len(t))
    step = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    widths = np.minimum(np.diff(t, append=t[-1] + step), 1.5 * step) if len(t) else np.zeros(0)  # each frame until the next
    for values, colour, label in zip(layers, colours, labels):
        if len(t) <= BARS_UP_TO:
            ax.bar(t, values, width=widths, bottom=bottom, align="edge", color=colour, label=label, linewidth=0, alpha=alpha)
        else:
            ax.fill_between(t, bottom, bottom + values, step="mid", color=colour, label=label, linewidth=0, alpha=alpha)
        bottom = bottom + values
    return bottom


def _stages(ax, times: FrameTimes, budget_ms: float) -> None:
    t = times.t_s
    bottom = stacked(ax, t, list(times.stages_ms.T), list(STAGE_COLOURS), list(times.stage_names))
    ax.axhline(budget_ms, color=BUDGET_COLOUR, lw=1.2, ls="--", label=f"budget {budget_ms:.0f} ms")
    top = max(float(np.percentile(bottom, 99.5)) * 1.35 if len(bottom) else 1.0, budget_ms * 1.4)  # room for the legend
    ax.set_ylim(0, top)
    clipped = bottom > top
    if clipped.any():
        ax.plot(t[clipped], np.full(clipped.sum(), top * 0.985), ls="none", marker="^", ms=4, color="0.2",
                label=f"{_frames(int(clipped.sum()))} above the chart")
    marks = [(times.over_budget, OVER_COLOUR, "v", "over budget: all fallback"),
             (times.status == "stale", STALE_COLOUR, "x", "stale: not predicted"),
             (np.isin(times.status, ["late", "duplicate", "malformed"]), "black", "s", "late, duplicate or malformed")]
    for mask, colour, marker, label in marks:
        if mask.any():
            ax.plot(t[mask], np.full(mask.sum(), 1.03), ls="none", marker=marker, ms=5, color=colour, clip_on=False,
                    transform=ax.get_xaxis_transform(), label=f"{label} ({mask.sum()})")
    ax.set_ylabel("ms per frame", fontsize=9)
    ax.legend(loc="upper left", fontsize=8, ncol=5, frameon=True, framealpha=0.9)
    ax.grid(axis="y", alpha=0.3)
    ax.tick_params(labelsize=8, labelbottom=False)
    ax.set_title(f"Where the time went, each of {len(t)} frames ({times.source}'s stage times)", fontsize=11, loc="left", pad=14)


def _objects(ax, times: FrameTimes) -> None:
    t = times.t_s
    used = [j for j in range(len(REASONS)) if times.fallback[:, j].any()]
    stacked(ax, t, [times.model.astype(float)] + [times.fallback[:, j].astype(float) for j in used],
            [figure.MODEL_COLOUR] + [REASON_COLOURS[REASONS[j]] for j in used],
            ["model"] + [f"fallback: {REASONS[j].replace('_', ' ')}" for j in used], alpha=0.8)
    ax.plot(t, times.objects, color="0.2", lw=0.8, drawstyle="steps-mid", label="objects in the frame")
    ax.set_ylabel("objects", fontsize=9)
    ax.set_xlabel("time since the log's first frame (s)", fontsize=9)
    ax.legend(loc="lower left", fontsize=8, ncol=4, framealpha=0.9)
    ax.set_ylim(0, max(int(times.objects.max()) if len(times.objects) else 1, 1) * 1.3)
    ax.tick_params(labelsize=8)
    ax.grid(axis="y", alpha=0.3)


def _buckets(ax, times: FrameTimes, budget_ms: float) -> None:
    buckets = latency_buckets(times)
    x = np.arange(len(buckets))
    p50 = [b.p50_ms for b in buckets]
    p99 = [b.p99_ms for b in buckets]
    ax.bar(x - 0.2, p50, width=0.4, color=figure.MODEL_COLOUR, alpha=0.8, label="p50")
    ax.bar(x + 0.2, p99, width=0.4, color="#fb8072", label="p99")
    for xi, a, b in zip(x, p50, p99):
        ax.text(xi - 0.2, a, f"{a:.0f}", ha="center", va="bottom", fontsize=7)
        ax.text(xi + 0.2, b, f"{b:.0f}", ha="center", va="bottom", fontsize=7)
    ax.axhline(budget_ms, color=BUDGET_COLOUR, lw=1.2, ls="--", label="budget")
    labels = [f"{b.lo}" if b.lo == b.hi else f"{b.lo}-{b.hi}" for b in buckets]
    ax.set_xticks(x, [f"{label}\n{b.frames} fr.\n{b.model_share:.0%}" for label, b in zip(labels, buckets)], fontsize=7)
    ax.set_xlabel("objects in the frame, frames,\nshare of the objects the model predicted", fontsize=8)
    ax.set_ylabel("latency, receive to logged (ms)", fontsize=9)
    ax.set_ylim(0, max(max(p99, default=0.0) * 1.2, budget_ms * 1.2))
    ax.legend(loc="upper left", fontsize=8)
    ax.tick_params(axis="y", labelsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Latency by object count", fontsize=11, loc="left", pad=14)


def draw_timing(path: Path, times: FrameTimes, budget_ms: float) -> Path:
    fig = figure.new_figure(SIZE_PX)
    grid = fig.add_gridspec(2, 2, width_ratios=(3.2, 1), height_ratios=(2.2, 1), left=0.05, right=0.985,
                            bottom=0.1, top=0.93, wspace=0.14, hspace=0.06)
    stages = fig.add_subplot(grid[0, 0])
    _stages(stages, times, budget_ms)
    objects = fig.add_subplot(grid[1, 0], sharex=stages)
    _objects(objects, times)
    _buckets(fig.add_subplot(grid[:, 1]), times, budget_ms)
    return figure.save(fig, path)
