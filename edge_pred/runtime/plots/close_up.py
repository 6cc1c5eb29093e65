"""The close-up of one object (`--plot-object ID`): one row per chosen frame, the map zoomed on the object
(its candidate lanes, history, modes in one colour each, the truth, its neighbours), beside it a table of
the modes (probability, lane, final error) and the displacement of each mode from the truth over the 3 s.

Frames: OBJECT_FRAMES frames spread evenly over those where the model predicted the object and the truth
is known (the 30 later steps observed; where there are none, those where the truth is known; where there
are none either, every frame that predicted it), the one of them with the largest minFDE6 always among
the chosen, so that the picture shows the worst moment. The map is turned about the object in each row,
so that it drives to the right.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from edge_pred.contract import DT_S, OBS_STEPS, PRED_STEPS
from edge_pred.features import agent_yaw, lookup_lanes
from edge_pred.metrics import MISS_THRESHOLD_M
from edge_pred.runtime.plots import figure
from edge_pred.runtime.plots.scores import K, mode_errors

if TYPE_CHECKING:
    from edge_pred.export.manifest import ModelScope
    from edge_pred.runtime.replay import ReplayRun

SIZE_PX = (1400, 1200)
OBJECT_FRAMES = 3
VIEW_MARGIN_M = 5.0
MIN_WIDTH_M = 30.0
MODE_COLOURS = ("#1f5fa8", "#8e44ad", "#16a3b8", "#a0522d", "#d6336c", "#7f8c1a")  # by rank, most probable first
LANE_COLOUR = "#b9a3d6"
NEIGHBOUR_BOX = "0.75"


def file_name(object_id: str) -> str:
    """The object id as a file name part: characters other than letters, digits, '.', '-' become '_'."""
    return re.sub(r"[^A-Za-z0-9.\-]", "_", object_id)


def pick_frames(run: ReplayRun, object_id: str) -> list[tuple[int, int, np.ndarray | None]]:
    """(index into run.frames, the object's row in it, its true future or None) of the chosen frames (module
    docstring), in time order."""
    seen = []
    for i, replayed in enumerate(run.frames):
        rows = [r for r, o in enumerate(replayed.prediction.objects) if o.object_id == object_id]
        if rows:
            seen.append((i, rows[0], run.future(object_id, replayed.step)))
    scored = [s for s in seen if s[2] is not None]
    by_model = [s for s in scored if not run.frames[s[0]].prediction.objects[s[1]].fallback]
    spread = by_model or scored or seen
    if not spread:
        return []
    picks = {int(round(j)) for j in np.linspace(0, len(spread) - 1, num=min(OBJECT_FRAMES, len(spread)))}
    if spread[0][2] is not None:
        worst = max(range(len(spread)), key=lambda k: mode_errors(run.frames[spread[k][0]].prediction.objects[spread[k][1]],
                                                                  spread[k][2])[:K, -1].min())
        if worst not in picks:
            picks.remove(min(picks, key=lambda k: abs(k - worst)))
            picks.add(worst)
    return [spread[k] for k in sorted(picks)]


def _mode_table(ax, obj, errors: np.ndarray | None) -> None:
    """Rank, probability, lane and final / average error of each mode; the colour cell is the mode's line."""
    best = int(np.argmin(errors[:K, -1])) if errors is not None else -1
    rows, colours = [], []
    for j, mode in enumerate(obj.modes):
        fde = f"{errors[j, -1]:.2f}" if errors is not None else "-"
        ade = f"{errors[j].mean():.2f}" if errors is not None else "-"
        rows.append(["", f"{j + 1}{' best' if j == best else ''}", f"{mode.prob:.2f}", mode.lane_id or "-", ade, fde])
        colours.append([MODE_COLOURS[j % len(MODE_COLOURS)]] + ["white"] * 5)
    table = ax.table(cellText=rows, cellColours=colours, colLabels=["", "mode", "p", "lane", "ADE m", "FDE m"],
                     colWidths=[0.06, 0.2, 0.16, 0.2, 0.19, 0.19], loc="upper center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1.0, 1.35)
    for (row, _), cell in table.get_celld().items():
        cell.set_edgecolor("0.8")
        if row == 0:
            cell.set_text_props(color="0.3")
        elif row - 1 == best:
            cell.set_text_props(fontweight="bold")
    ax.axis("off")


def _error_curves(ax, obj, errors: np.ndarray | None) -> None:
    """Displacement from the truth over the horizon, one line per mode (alpha by probability)."""
    horizon = DT_S * np.arange(1, PRED_STEPS + 1)
    if errors is None:
        ax.text(0.5, 0.5, "not observed for the\n3 s after this frame", ha="center", va="center", fontsize=9,
                color="0.4", transform=ax.transAxes)
    else:
        for j, mode in enumerate(obj.modes):
            alpha, width = close_up_style(mode.prob)
            ax.plot(horizon, errors[j], color=MODE_COLOURS[j % len(MODE_COLOURS)], alpha=alpha, lw=width)
        ax.axhline(MISS_THRESHOLD_M, color="0.5", lw=0.8, ls=":")
        ax.text(horizon[-1], MISS_THRESHOLD_M, f"miss: > {MISS_THRESHOLD_M:.0f} m at 3 s", fontsize=7, color="0.3", va="bottom",
                ha="right", bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1))
        ax.set_ylim(0, max(float(errors[:, -1].min()) * 1.6, MISS_THRESHOLD_M * 1.6, float(errors[0].max()) * 1.05))
    ax.set_xlim(0, horizon[-1])
    ax.set_xlabel("horizon (s)", fontsize=8)
    ax.set_ylabel("displacement from truth (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)


def _zoom(ax, box_px, lane_map, replayed, row: int, future: np.ndarray | None, scope: ModelScope) -> None:
    """The map around the object, turned so that it drives to the right (origin: where it is now):
    candidate lanes, neighbours, history, modes by rank colour, truth."""
    obj, history = replayed.prediction.objects[row], replayed.history
    one = history.subset(np.array([row]))
    turn = figure.Turn(tuple(history.positions[row, -1]), float(agent_yaw(one)[0]))
    past = turn(history.positions[row][history.valid[row]])
    modes = [turn(m.xy) for m in obj.modes]
    truth = turn(future) if future is not None else None
    low, high = figure.fit_limits(np.concatenate([past, *modes] + ([truth] if truth is not None else [])), VIEW_MARGIN_M,
                                  box_px, MIN_WIDTH_M)
    figure.draw_lanes(ax, lane_map, low, high, turn)
    candidates = lookup_lanes(one, lane_map, np.array([True]), scope.max_lanes, scope.lane_horizon_s).polyline
    for polyline in candidates:
        line = turn(polyline)
        ax.plot(line[:, 0], line[:, 1], color=LANE_COLOUR, lw=5, alpha=0.35, solid_capstyle="round", zorder=2)
    others = [o for o in replayed.frame.objects if o.object_id != obj.object_id]
    figure.draw_vehicles(ax, others, NEIGHBOUR_BOX, zorder=3, turn=turn)
    ax.plot(past[:, 0], past[:, 1], color=figure.HISTORY_COLOUR, lw=1.6, zorder=4)
    if truth is not None:
        ax.plot(truth[:, 0], truth[:, 1], color=figure.TRUTH_COLOUR, lw=2.0, ls=(0, (3, 2)), zorder=8)
        ax.plot(*truth[-1], marker="o", ms=5, color=figure.TRUTH_COLOUR, zorder=8)
    own = [o for o in replayed.frame.objects if o.object_id == obj.object_id]
    figure.draw_vehicles(ax, own, figure.FALLBACK_COLOUR if obj.fallback else "0.35", zorder=5.5, alpha=0.8, turn=turn)
    for j in reversed(range(len(obj.modes))):
        mode, colour = obj.modes[j], MODE_COLOURS[j % len(MODE_COLOURS)]
        alpha, width = close_up_style(mode.prob)
        line = np.concatenate([[[0.0, 0.0]], modes[j]])
        ax.plot(line[:, 0], line[:, 1], color=colour, alpha=alpha, lw=width + (1.0 if j == 0 else 0.0),
                solid_capstyle="round", zorder=7 if j == 0 else 6)
        ax.plot(*modes[j][-1], marker="o", ms=4, color=colour, alpha=alpha, zorder=7 if j == 0 else 6)
    figure.set_view(ax, low, high)
    ax.text(0.01, 0.02, f"{len(candidates)} candidate lanes; map turned: the object drives to the right",
            transform=ax.transAxes, fontsize=7, color="#6b4f99", zorder=9,
            bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1))


def close_up_style(prob: float) -> tuple[float, float]:
    """(alpha, width) of a mode in the close-up: by probability, as in the scene, but each mode visible."""
    return 0.45 + 0.55 * prob, 1.4 + 2.2 * prob


def _row_title(replayed, obj, observed: int, t_s: float, errors: np.ndarray | None, over_budget: bool) -> str:
    kind = ("fallback (frame over budget)" if over_budget else "fallback (constant velocity)") if obj.fallback else "model"
    modes = "1 mode" if len(obj.modes) == 1 else f"{len(obj.modes)} modes"
    text = f"t = {t_s:.1f} s, seq {replayed.prediction.source_seq}: {kind}, {modes}, {observed} of {OBS_STEPS} steps observed"
    if errors is not None:
        minfde = float(errors[:K, -1].min())
        text += (f"; top mode FDE {errors[0, -1]:.2f} m, minADE6 {errors[:K].mean(axis=1).min():.2f} m, "
                 f"minFDE6 {minfde:.2f} m{' (miss)' if minfde > MISS_THRESHOLD_M else ''}")
    return text


def draw_object(path: Path, lane_map, run: ReplayRun, object_id: str, frame_s: list[float], scope: ModelScope,
                over_budget: set[int]) -> Path | None:
    """The close-up of object_id, or None where no frame of the log predicted it. frame_s: each replayed
    frame's time (s since the log's start); over_budget: arrival indices of the frames serve found over budget."""
    chosen = pick_frames(run, object_id)
    if not chosen:
        return None
    fig = figure.new_figure(SIZE_PX)
    title_px, rows = 50, OBJECT_FRAMES
    row_h = (SIZE_PX[1] - title_px) / rows / SIZE_PX[1]
    fig.text(0.01, 1 - 18 / SIZE_PX[1], f"Object {object_id} up close", fontsize=13, va="center")
    fig.text(0.99, 1 - 18 / SIZE_PX[1], "history (black), modes by rank (colours, opacity = probability), truth (green dashed), "
             "candidate lanes (purple), others (grey)", fontsize=8, va="center", ha="right", color="0.35")
    for n, (i, row, future) in enumerate(chosen):
        replayed = run.frames[i]
        obj = replayed.prediction.objects[row]
        errors = mode_errors(obj, future) if future is not None else None
        bottom = 1 - title_px / SIZE_PX[1] - (n + 1) * row_h
        map_rect = (0.04, bottom + 0.03 * row_h, 0.40, row_h * 0.84)
        ax = fig.add_axes(map_rect)
        _zoom(ax, (SIZE_PX[0] * map_rect[2], SIZE_PX[1] * map_rect[3]), lane_map, replayed, row, future, scope)
        fig.text(0.04, bottom + row_h * 0.9, _row_title(replayed, obj, int(replayed.history.valid[row].sum()), frame_s[i], errors,
                                                               replayed.rx_index in over_budget), fontsize=10, va="bottom")
        _mode_table(fig.add_axes((0.47, bottom + 0.08 * row_h, 0.25, row_h * 0.76)), obj, errors)
        _error_curves(fig.add_axes((0.78, bottom + 0.2 * row_h, 0.2, row_h * 0.64)), obj, errors)
    return figure.save(fig, path)
