"""PNG pictures of replayed frames: lanes, each object's observed history, its predicted modes with their
probabilities, and the future it was then observed to drive (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

VIEW_MARGIN_M = 15.0


def plot_frame(path: Path, lane_map, replayed, truth) -> None:
    """One frame: grey lanes, black history, blue model modes (orange fallback) labelled with their
    probability, green dashed true future."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from edge_pred.runtime.replay import true_future

    history = replayed.history
    now = history.positions[:, -1]
    low, high = now.min(axis=0) - VIEW_MARGIN_M, now.max(axis=0) + VIEW_MARGIN_M
    fig, ax = plt.subplots(figsize=(9, 9), dpi=100)
    for lane in lane_map.lanes.values():
        c = lane.centerline
        if ((c >= low) & (c <= high)).all(axis=1).any():
            ax.plot(c[:, 0], c[:, 1], color="0.8", lw=1.0, zorder=1)
    for a, obj in enumerate(replayed.prediction.objects):
        past = history.positions[a][history.valid[a]]
        ax.plot(past[:, 0], past[:, 1], color="black", lw=1.5, zorder=3)
        colour = "tab:orange" if obj.fallback else "tab:blue"
        for mode in obj.modes:
            ax.plot(mode.xy[:, 0], mode.xy[:, 1], color=colour, lw=0.5 + 2.5 * mode.prob, alpha=0.3 + 0.7 * mode.prob, zorder=4)
            ax.annotate(f"{mode.prob:.2f}", mode.xy[-1], fontsize=6, color=colour)
        future = true_future(truth, obj.object_id, replayed.step)
        if future is not None:
            ax.plot(future[:, 0], future[:, 1], color="tab:green", lw=1.5, ls="--", zorder=5)
        ax.annotate(obj.object_id, now[a], fontsize=7)
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.set_title(f"frame seq {replayed.prediction.source_seq}: history (black), modes (blue, orange = fallback), truth (green)", fontsize=9)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def plot_frames(run, lane_map, folder: Path, count: int) -> list[Path]:
    """`count` evenly spaced replayed frames, one PNG each (`frame_<seq>.png`)."""
    folder.mkdir(parents=True, exist_ok=True)
    frames = [f for f in run.frames if f.prediction.objects]
    chosen = sorted({int(i) for i in np.linspace(0, len(frames) - 1, num=min(count, len(frames)))}) if frames else []
    paths = []
    for i in chosen:
        path = folder / f"frame_{frames[i].prediction.source_seq:06d}.png"
        plot_frame(path, lane_map, frames[i], run.truth)
        paths.append(path)
    return paths
