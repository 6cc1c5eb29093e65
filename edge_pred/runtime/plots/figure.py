"""What the replay pictures share: a figure of a stated pixel size (matplotlib's Agg canvas, no pyplot state),
the colours, the light lanes, vehicle boxes, a view fitted to the points that matter, and `Turn`, the map
turned about one object so that it drives to the right.

matplotlib is imported inside the functions, so that importing this package needs no matplotlib.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

DPI = 100
MODEL_COLOUR = "#1f5fa8"  # modes of objects the model predicted
FALLBACK_COLOUR = "#e07b00"  # constant-velocity fallback
TRUTH_COLOUR = "#1a9850"  # where the object was then observed
HISTORY_COLOUR = "0.2"
LANE_FILL, LANE_EDGE = "0.93", "0.80"
VEHICLE_EDGE = "0.15"
MISS_COLOUR = "#d62728"  # outline of an object whose minFDE6 is a miss


@dataclass(frozen=True)
class Turn:
    """Map frame -> picture frame: (p - origin) turned by -yaw (yaw 0 and origin 0: the map frame)."""

    origin: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) map-frame points in the picture frame."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = np.asarray(points, dtype=float) - np.asarray(self.origin)
        return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


MAP_FRAME = Turn()


def new_figure(size_px: tuple[int, int]):
    """A matplotlib Figure that saves as exactly size_px (width, height) pixels."""
    from matplotlib.figure import Figure

    return Figure(figsize=(size_px[0] / DPI, size_px[1] / DPI), dpi=DPI)


def save(fig, path: Path) -> Path:
    """PNG at the figure's own size (no tight bounding box, so that the stated size holds), in 256 colours
    (a third of the bytes of full colour for these flat pictures; Pillow comes with matplotlib)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    image = Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3])
    path.parent.mkdir(parents=True, exist_ok=True)
    image.quantize(colors=256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE).save(path, format="PNG", optimize=True)
    return path


def fit_limits(points: np.ndarray, margin_m: float, box_px: tuple[float, float],
               min_width_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) map corners that hold points (N, 2) plus margin_m, at least min_width_m wide, and fill an
    axes of box_px (width, height) pixels at one scale in x and y (the shorter side widened about the centre)."""
    points = points[np.isfinite(points).all(axis=1)]
    low, high = points.min(axis=0) - margin_m, points.max(axis=0) + margin_m
    centre, span = (low + high) / 2, high - low
    per_px = max(span[0] / box_px[0], span[1] / box_px[1], min_width_m / box_px[0])
    half = np.array(box_px, dtype=float) * per_px / 2
    return centre - half, centre + half


def set_view(ax, low: np.ndarray, high: np.ndarray) -> None:
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal", adjustable="box")
    ax.tick_params(labelsize=7, colors="0.45")
    for spine in ax.spines.values():
        spine.set_color("0.75")


def _in_view(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:
    return bool(((points >= low) & (points <= high)).all(axis=1).any())


def draw_lanes(ax, lane_map, low: np.ndarray, high: np.ndarray, turn: Turn = MAP_FRAME) -> None:
    """Light lanes in view (low, high: picture-frame corners): the area between their bounds, or a wide pale
    centerline where a lane has none."""
    from matplotlib.collections import LineCollection, PolyCollection

    areas, centrelines = [], []
    for lane in lane_map.lanes.values():
        centreline = turn(lane.centerline)
        if not _in_view(centreline, low, high):
            continue
        if lane.left is not None and lane.right is not None:
            areas.append(turn(np.concatenate([lane.left, lane.right[::-1]])))
        else:
            centrelines.append(centreline)
    ax.add_collection(PolyCollection(areas, facecolors=LANE_FILL, edgecolors=LANE_EDGE, linewidths=0.5, zorder=1))
    ax.add_collection(LineCollection(centrelines, colors=LANE_FILL, linewidths=8, capstyle="round", zorder=1))


def box_corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners of oriented boxes centred at (x, y), each (N,)."""
    c, s = np.cos(heading), np.sin(heading)
    along = np.array([1, 1, -1, -1]) * 0.5
    across = np.array([1, -1, -1, 1]) * 0.5
    dx = along[None] * length[:, None]
    dy = across[None] * width[:, None]
    return np.stack([x[:, None] + dx * c[:, None] - dy * s[:, None], y[:, None] + dx * s[:, None] + dy * c[:, None]], axis=-1)


def draw_vehicles(ax, objects: list, facecolors, zorder: float = 6, alpha: float = 1.0, turn: Turn = MAP_FRAME,
                  edgecolors=VEHICLE_EDGE, linewidths=0.5) -> None:
    """Perception objects as oriented boxes; facecolors, edgecolors, linewidths: one for all or one per object."""
    from matplotlib.collections import PolyCollection

    if not objects:
        return
    arrays = [np.array([getattr(o, name) for o in objects], dtype=float) for name in ("x", "y", "heading", "length", "width")]
    ax.add_collection(PolyCollection(turn(box_corners(*arrays)), facecolors=facecolors, edgecolors=edgecolors,
                                     linewidths=linewidths, alpha=alpha, zorder=zorder))


def mode_style(prob: float) -> tuple[float, float]:
    """(alpha, line width) of a mode drawn by its probability: a mode of p 0.05 is a faint hairline."""
    return 0.18 + 0.82 * prob, 0.6 + 2.4 * prob
