"""Lane map, topology, drivable area and candidate lane lookup (one STRtree, and a grid of the lanes near
each cell in its order for the start lanes, shared by every entry point)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import shapely
from shapely import STRtree

from edge_pred.contract import LANE_HORIZON_S, MAX_LANES
from edge_pred.errors import MapError
from edge_pred.kernels.lanes import candidate_rows, frame_candidates, history_candidates, last_poses, project_pairs, start_pairs


@dataclass
class Lane:
    """One lane (lanelet): a directed centerline, optional boundaries and its topology.

    centerline: (N, 2) float64, N >= 2, in driving direction
    left, right: (M, 2) float64 boundaries or None
    """

    lane_id: str
    centerline: np.ndarray
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    successors: list[str] = field(default_factory=list)
    predecessors: list[str] = field(default_factory=list)
    left_neighbour: str | None = None  # same driving direction only
    right_neighbour: str | None = None


@dataclass(slots=True)
class LaneCandidate:
    """A lane sequence an agent may follow over the horizon.

    polyline: (CANDIDATE_POINTS, 2) float64 centerline in map frame, equally spaced, from BACK_M behind the
        agent's projection to the horizon distance ahead (or the end of the sequence)
    """

    lane_ids: tuple[str, ...]
    polyline: np.ndarray
    lateral_offset: float  # signed distance of the agent from the start lane, left positive
    heading_error: float  # |agent heading - lane heading| at the projection, rad
    cost: float


@dataclass(slots=True)
class FrameLanes:
    """The candidate lanes of a batch of agents as arrays, one row per candidate, grouped by agent, each
    agent's best first (row k is candidate slot[k] of agent agent[k], as `LaneCandidate` describes it).

    agent, slot: (C,) int64, agent nondecreasing, slot 0, 1, ... within each agent
    polyline: (C, CANDIDATE_POINTS, 2) float64
    lateral_offset, heading_error, cost: (C,) float64
    lane_index: (N,) int64 indices into lane_names (the map's lane ids): the lanes of every sequence followed
    lane_start, lane_stop: (C,) int64, row k's lanes are lane_names[i] for i in lane_index[lane_start[k] : lane_stop[k]]
    """

    num_agents: int
    agent: np.ndarray
    slot: np.ndarray
    polyline: np.ndarray
    lateral_offset: np.ndarray
    heading_error: np.ndarray
    cost: np.ndarray
    lane_start: np.ndarray
    lane_stop: np.ndarray
    lane_index: np.ndarray
    lane_names: list[str]

    def counts(self) -> np.ndarray:
        """(A,) int64: the candidates of each agent."""
        return np.bincount(self.agent, minlength=self.num_agents)

    def agent_start(self) -> np.ndarray:
        """(A + 1,) int64: where each agent's rows start, with the end last."""
        return _row_starts(np.append(self.counts(), 0))

    def on_rows(self, rows: np.ndarray, num_agents: int) -> FrameLanes:
        """The same candidates for agent k renumbered rows[k] (increasing) of num_agents agents."""
        return replace(self, num_agents=num_agents, agent=rows.astype(np.int64)[self.agent])

    def first_lanes(self, width: int) -> np.ndarray:
        """(A, width) int64: the first lane of each agent's first `width` candidates, an index into lane_names,
        -1 where the agent has fewer."""
        first = np.full((self.num_agents, width), -1, dtype=np.int64)
        kept = self.slot < width
        first[self.agent[kept], self.slot[kept]] = self.lane_index[self.lane_start[kept]]
        return first

    def of_agent(self, agent: int) -> list[LaneCandidate]:
        """The candidates of one agent as records, best first (tests, plots, one-agent lookups)."""
        first, stop = (int(k) for k in np.searchsorted(self.agent, [agent, agent + 1]))
        ids = self._lane_tuples(first, stop)
        return [LaneCandidate(ids[k - first], self.polyline[k], float(self.lateral_offset[k]), float(self.heading_error[k]),
                              float(self.cost[k])) for k in range(first, stop)]

    def _lane_tuples(self, first: int, stop: int) -> list[tuple[str, ...]]:
        """The lane-id tuples of rows first to stop - 1 (the names of only the lanes between theirs)."""
        starts, stops = self.lane_start[first:stop], self.lane_stop[first:stop]
        if not len(starts):
            return []
        base = int(starts.min())
        named = [self.lane_names[i] for i in self.lane_index[base : int(stops.max())].tolist()]
        return list(map(tuple, map(named.__getitem__, map(slice, (starts - base).tolist(), (stops - base).tolist()))))


@dataclass
class _Projection:
    arc_length: float
    lateral_offset: float
    lane_heading: float
    distance: float


BACK_M = 5.0  # metres of lane kept behind the agent's projection
SEARCH_RADIUS_M = 4.0  # lanes whose centerline lies within this distance are start lanes
WIDE_SEARCH_RADIUS_M = 10.0  # second try when nothing is within SEARCH_RADIUS_M
MAX_HEADING_ERROR = math.radians(60.0)
MIN_HORIZON_M = 25.0
HORIZON_MARGIN = 1.3  # the lane must cover 1.3 x the distance driven at the current speed in 3 s
OFFSET_SCALE_M = 1.0  # ranking cost = |offset| / OFFSET_SCALE_M + heading_error / HEADING_SCALE_RAD
HEADING_SCALE_RAD = 0.3
_SEARCH_RADII = np.array([SEARCH_RADIUS_M, WIDE_SEARCH_RADIUS_M])
GEOS_TOLERANCE_M = 1e-6  # an agent with a lane this close to a search radius is looked up with the STRtree
GRID_CELLS = 256  # the lane grid's cells along the longer side of the map, at most
GRID_REACH_M = WIDE_SEARCH_RADIUS_M + 1.0  # the grid lists each cell's segments within this (a margin for rounding)
RUN_SEGMENTS = 4  # segments of a grid cell's run at most: runs farther than the search radii are passed over whole
BOX_MARGIN_M = 0.01  # a run whose box lies this much beyond WIDE_SEARCH_RADIUS_M (and the tolerance) is passed over
DUPLICATE_MEAN_DISTANCE_M = 0.5  # candidates whose resampled centerlines are this close are one
CANDIDATE_POINTS = 41  # a candidate's centerline, sampled equally along its arc length


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def arc_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (N,) of a polyline (N, 2), starting at 0."""
    d = np.diff(points, axis=0)
    return np.concatenate([[0.0], np.cumsum(np.sqrt(np.einsum("ij,ij->i", d, d)))])


def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """Resample a polyline (N, 2) to (num, 2) points equally spaced along its arc length."""
    s = arc_lengths(points)
    if s[-1] <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    target = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])], axis=1)


def project_onto_polyline(points: np.ndarray, cumlen: np.ndarray, xy: np.ndarray) -> _Projection:
    """Closest point of polyline (N, 2) with cumulative lengths (N,) to xy (2,)."""
    a, b = points[:-1], points[1:]
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", xy - a, ab) / denom, 0.0, 1.0)
    closest = a + t[:, None] * ab
    d2 = np.einsum("ij,ij->i", xy - closest, xy - closest)
    i = int(np.argmin(d2))
    cross = ab[i, 0] * (xy[1] - a[i, 1]) - ab[i, 1] * (xy[0] - a[i, 0])
    distance = math.sqrt(d2[i])
    return _Projection(
        arc_length=float(cumlen[i] + t[i] * math.sqrt(denom[i])),
        lateral_offset=math.copysign(distance, cross),
        lane_heading=math.atan2(ab[i, 1], ab[i, 0]),
        distance=distance,
    )


def _row_starts(sizes: np.ndarray) -> np.ndarray:
    """Where each of consecutive rows of the given sizes starts in their concatenation."""
    return np.cumsum(sizes) - sizes


def _flat_rows(rows: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Rows of indices as (where each row starts, with the end last (R + 1,); all of them concatenated)."""
    start = _row_starts(np.array([len(row) for row in rows] + [0], dtype=np.int64))
    return start, np.array([k for row in rows for k in row], dtype=np.int64)


@dataclass
class _Pairs:
    """Projections of agents onto lanes, one row per (agent, lane) pair: (P,) arrays."""

    agent: np.ndarray  # int, index of the agent in the batch
    lane: np.ndarray  # int, index of the lane in LaneMap._ids
    arc_length: np.ndarray
    lateral_offset: np.ndarray
    lane_heading: np.ndarray

    def fields(self) -> tuple[np.ndarray, ...]:
        """The arrays, in _PAIR_FIELDS order (as the kernels take them)."""
        return tuple(getattr(self, f) for f in _PAIR_FIELDS)

    def take(self, rows: np.ndarray) -> _Pairs:
        return _Pairs(*(getattr(self, f)[rows] for f in _PAIR_FIELDS))

    @staticmethod
    def concat(parts: list[_Pairs]) -> _Pairs:
        """The rows of all parts, grouped by agent (stable: each agent's rows keep their order)."""
        joined = _Pairs(*(np.concatenate([getattr(p, f) for p in parts]) for f in _PAIR_FIELDS))
        return joined.take(np.argsort(joined.agent, kind="stable"))


_PAIR_FIELDS = ("agent", "lane", "arc_length", "lateral_offset", "lane_heading")


class _Segments:
    """The centerline segments of every lane of a map, concatenated, for projecting many points at once."""

    def __init__(self, centerlines: list[np.ndarray], cumlens: list[np.ndarray]) -> None:
        self.count = np.array([len(c) - 1 for c in centerlines])
        self.start = _row_starts(self.count)
        a = np.concatenate([c[:-1] for c in centerlines])
        ab = np.concatenate([c[1:] for c in centerlines]) - a
        self.ax, self.ay, self.abx, self.aby = a[:, 0].copy(), a[:, 1].copy(), ab[:, 0].copy(), ab[:, 1].copy()
        self.denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        self.length = np.sqrt(self.denom)
        self.cumlen = np.concatenate([s[:-1] for s in cumlens])
        self.heading = np.array([math.atan2(y, x) for x, y in ab.tolist()])
        self.table = np.stack([self.ax, self.ay, self.abx, self.aby, self.denom, self.length, self.cumlen, self.heading])

    def project(self, agent: np.ndarray, lane: np.ndarray, xy: np.ndarray) -> _Pairs:
        """project_onto_polyline of point xy[agent[p]] onto lane lane[p] for every pair p, bit-identical to it
        (x and y apart: a product that is -0.0 here and +0.0 there never changes a result)."""
        agent, lane = agent.astype(np.int64), lane.astype(np.int64)
        t, signed, seg = project_pairs(agent, lane, xy, self.start, self.count, self.table)
        return _Pairs(agent, lane, self.cumlen[seg] + t * self.length[seg], signed, self.heading[seg])


class _LaneGrid:
    """A square grid over the map whose cells list the lanes near them, in STRtree order (the order in which
    its queries answer), as runs of the segments whose bounding box comes within `reach` of the cell: the
    lanes near a point, and their segments that may be closest to it, without a GEOS query.

    grid: origin x, y, cell size, columns, rows; cell c's runs are cell_start[c] to cell_start[c + 1] - 1
    (cell columns x rows, outside the grid, has none), run k the segments run_first[k] to run_stop[k] - 1
    (of _Segments, at most RUN_SEGMENTS) of lane run_lane[k] (an index into LaneMap._ids), each lane's runs
    together, in order; run_box (4, R): the bounding box of each run's segments (x low, y low, x high, y high)."""

    def __init__(self, tree: STRtree, segments: _Segments, reach: float) -> None:
        order = tree.query(shapely.box(*shapely.total_bounds(tree.geometries)))  # every lane, in the tree's order
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        seg_lane = np.repeat(np.arange(len(segments.count)), segments.count)
        ends = np.stack([[segments.ax, segments.ay], [segments.ax + segments.abx, segments.ay + segments.aby]])
        low, high = ends.min(axis=0).T - reach, ends.max(axis=0).T + reach  # (S, 2) each: the boxes within reach
        origin = low.min(axis=0)
        size = max(reach, float((high.max(axis=0) - origin).max()) / GRID_CELLS)
        shape = np.floor((high.max(axis=0) - origin) / size).astype(np.int64) + 1
        self.grid = np.array([origin[0], origin[1], size, shape[0], shape[1]])
        first = np.clip(np.floor((low - origin) / size).astype(np.int64), 0, shape - 1)
        span = np.clip(np.floor((high - origin) / size).astype(np.int64), 0, shape - 1) - first + 1
        seg, cell = _covered_cells(first, span, int(shape[0]))
        by_cell = np.lexsort((seg, rank[seg_lane[seg]], cell))  # per cell, lanes in the tree's order, segments in theirs
        seg, cell = seg[by_cell], cell[by_cell]
        starts = np.flatnonzero(np.r_[True, (cell[1:] != cell[:-1]) | (seg[1:] != seg[:-1] + 1)
                                      | (seg_lane[seg[1:]] != seg_lane[seg[:-1]])])
        first, stop = seg[starts], seg[np.r_[starts[1:], len(seg)] - 1] + 1  # runs as long as they go
        pieces = (stop - first + RUN_SEGMENTS - 1) // RUN_SEGMENTS
        piece_of = np.repeat(np.arange(len(pieces)), pieces)
        self.run_first = first[piece_of] + (np.arange(len(piece_of)) - np.repeat(_row_starts(pieces), pieces)) * RUN_SEGMENTS
        self.run_stop = np.minimum(self.run_first + RUN_SEGMENTS, stop[piece_of])
        self.run_lane = seg_lane[self.run_first]
        piece_start = np.append(_row_starts(pieces), len(piece_of))
        self.cell_start = piece_start[np.searchsorted(cell[starts], np.arange(int(shape.prod()) + 2))].astype(np.int64)
        members = np.minimum(self.run_first[:, None] + np.arange(RUN_SEGMENTS), self.run_stop[:, None] - 1)
        seg_low, seg_high = ends.min(axis=0), ends.max(axis=0)  # (2, S) each
        box = np.concatenate([seg_low[:, members].min(axis=2), seg_high[:, members].max(axis=2)])
        self.run_box = np.ascontiguousarray(box)


def _covered_cells(first: np.ndarray, span: np.ndarray, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (item, cell) of items (N,) each covering span[n] (columns, rows) cells from cell first[n] (column,
    row) of a grid numbered row by row: the items and the cells, (K,) each."""
    per = span[:, 0] * span[:, 1]
    item = np.repeat(np.arange(len(per)), per)
    k = np.arange(len(item)) - np.repeat(_row_starts(per), per)  # within the item's block, row by row
    column, row = first[item, 0] + k % span[item, 0], first[item, 1] + k // span[item, 0]
    return item, row * columns + column


class LaneMap:
    """Lanes with topology, an STRtree over their centerlines and the drivable area."""

    def __init__(self, lanes: list[Lane], name: str = "map", drivable_polygons: list[np.ndarray] | None = None) -> None:
        """drivable_polygons: (N, 2) outlines of the drivable area when the source has them (AV2)."""
        self.name = name
        self._drivable_polygons = drivable_polygons
        self.lanes: dict[str, Lane] = {}
        for lane in lanes:
            self._check_lane(lane)
            if lane.lane_id in self.lanes:
                raise MapError(f"{name}: lane {lane.lane_id} is defined twice")
            self.lanes[lane.lane_id] = lane
        self._check_topology()
        self._ids = list(self.lanes)
        self._cumlen = {lane_id: arc_lengths(lane.centerline) for lane_id, lane in self.lanes.items()}
        self._tree = STRtree([shapely.LineString(self.lanes[i].centerline) for i in self._ids])
        index = {lane_id: k for k, lane_id in enumerate(self._ids)}
        self._length = np.array([float(self._cumlen[i][-1]) for i in self._ids])  # by index into _ids
        self._succ_start, self._succ = _flat_rows(  # listed order, repeats kept
            [[index[s] for s in self.lanes[i].successors] for i in self._ids])
        self._side_start, self._side = _flat_rows(
            [[index[n] for n in (self.lanes[i].left_neighbour, self.lanes[i].right_neighbour) if n] for i in self._ids])
        self._segments = _Segments([self.lanes[i].centerline for i in self._ids], [self._cumlen[i] for i in self._ids])
        self._grid = _LaneGrid(self._tree, self._segments, GRID_REACH_M)
        self._points = np.concatenate([self.lanes[i].centerline for i in self._ids])  # every centerline, in _ids order
        self._point_start = _row_starts(np.array([len(self.lanes[i].centerline) for i in self._ids] + [0], dtype=np.int64))
        dx, dy = np.diff(self._points, axis=0, prepend=self._points[:1]).T
        self._point_step = np.sqrt(dx * dx + dy * dy)  # from the previous point (of the lane, where it has one)
        self._point_arc = np.concatenate([np.concatenate([[0.0], np.cumsum(self._point_step[a + 1 : b])])
                                          for a, b in zip(self._point_start[:-1], self._point_start[1:])])  # in its lane

    def _check_lane(self, lane: Lane) -> None:
        c = np.asarray(lane.centerline, dtype=float)
        if c.ndim != 2 or c.shape[0] < 2 or c.shape[1] != 2:
            raise MapError(f"{self.name}: lane {lane.lane_id} needs a centerline of at least 2 points, got {c.shape}")
        if not np.isfinite(c).all():
            raise MapError(f"{self.name}: lane {lane.lane_id} has non-finite centerline coordinates")
        lane.centerline = c

    def _check_topology(self) -> None:
        for lane in self.lanes.values():
            refs = lane.successors + lane.predecessors + [r for r in (lane.left_neighbour, lane.right_neighbour) if r]
            missing = [r for r in refs if r not in self.lanes]
            if missing:
                raise MapError(f"{self.name}: lane {lane.lane_id} refers to missing lane(s) {', '.join(missing)}")

    def __len__(self) -> int:
        return len(self.lanes)

    def near_any_lane(self, xy: np.ndarray, distance: float) -> np.ndarray:
        """(N,) bool: point xy (N, 2) lies within `distance` metres of some lane centerline."""
        which, _ = self._tree.query(shapely.points(xy), predicate="dwithin", distance=distance)
        near = np.zeros(len(xy), dtype=bool)
        near[which] = True
        return near

    @cached_property
    def drivable_area(self) -> shapely.Geometry:
        """The given drivable polygons, or the union of the lane polygons (from the boundaries, or the
        centerline buffered by 1.8 m)."""
        polygons = [shapely.make_valid(shapely.Polygon(p)) for p in self._drivable_polygons or []]
        for lane in self.lanes.values() if not polygons else []:
            if lane.left is not None and lane.right is not None and len(lane.left) >= 2 and len(lane.right) >= 2:
                ring = np.concatenate([lane.left, lane.right[::-1]], axis=0)
                polygons.append(shapely.make_valid(shapely.Polygon(ring)))
            else:
                polygons.append(shapely.LineString(lane.centerline).buffer(1.8))
        area = shapely.union_all(polygons).buffer(0.05)
        shapely.prepare(area)
        return area

    def inside_drivable_area(self, xy: np.ndarray) -> np.ndarray:
        """Boolean mask of points (..., 2) inside the drivable area."""
        flat = xy.reshape(-1, 2)
        return shapely.contains_xy(self.drivable_area, flat[:, 0], flat[:, 1]).reshape(xy.shape[:-1])

    def _start_lanes(self, xy: np.ndarray, heading: np.ndarray, tolerance: float = GEOS_TOLERANCE_M) -> _Pairs:
        """Lanes within SEARCH_RADIUS_M (else WIDE_SEARCH_RADIUS_M) of each agent with a finite pose whose
        direction agrees with its heading, in STRtree order, grouped by agent: found on the lane grid, with
        the STRtree's GEOS queries for the agents that have a lane within `tolerance` of a radius."""
        grid, segments = self._grid, self._segments
        found, uncertain = start_pairs(xy, heading, grid.grid, grid.cell_start, grid.run_lane, grid.run_first, grid.run_stop,
                                       grid.run_box, segments.table, _SEARCH_RADII, MAX_HEADING_ERROR, tolerance,
                                       WIDE_SEARCH_RADIUS_M + tolerance + BOX_MARGIN_M)
        pairs = _Pairs(*found)
        return _Pairs.concat([pairs, self._queried_start_lanes(xy, heading, uncertain)]) if len(uncertain) else pairs

    def _queried_start_lanes(self, xy: np.ndarray, heading: np.ndarray, agents: np.ndarray) -> _Pairs:
        """_start_lanes of the given agents with the STRtree's dwithin queries, one per radius, and
        projections."""
        found, pending = [], agents
        for radius in (SEARCH_RADIUS_M, WIDE_SEARCH_RADIUS_M):
            if len(pending) == 0:
                break
            which, lanes = self._tree.query(shapely.points(xy[pending]), predicate="dwithin", distance=radius)
            pairs = self._segments.project(pending[which], lanes, xy)
            aligned = np.abs(wrap_angle(heading[pairs.agent] - pairs.lane_heading)) <= MAX_HEADING_ERROR
            found.append(pairs.take(aligned))
            done = np.zeros(len(xy), dtype=bool)
            done[pairs.agent[aligned]] = True
            pending = pending[~done[pending]]
        return _Pairs.concat(found)

    def candidate_lanes(
        self, xy: np.ndarray, heading: float, speed: float, max_lanes: int = MAX_LANES, horizon_s: float = LANE_HORIZON_S
    ) -> list[LaneCandidate]:
        """Ranked, deduplicated lane sequences an agent at pose (xy, heading) may follow for horizon_s.

        Start lanes are those within SEARCH_RADIUS_M whose direction agrees with the heading (within
        MAX_HEADING_ERROR), plus their left/right neighbours for lane changes. Each is extended along its
        successors until it covers HORIZON_MARGIN x the distance driven at `speed`; forks give one sequence
        per branch. Ranked by |lateral offset| / 1 m + heading error / 0.3 rad; capped at max_lanes.
        """
        xy = np.asarray(xy, dtype=float).reshape(1, 2)
        heading_, speed_ = np.array([heading], dtype=float), np.array([speed], dtype=float)
        return self.candidate_lanes_batch(xy, heading_, speed_, max_lanes, horizon_s).of_agent(0)

    def candidate_lanes_batch(
        self, xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, max_lanes: int = MAX_LANES, horizon_s: float = LANE_HORIZON_S
    ) -> FrameLanes:
        """candidate_lanes of A agents at once, as arrays (the same candidates per agent, in far fewer numpy calls).

        xy: (A, 2) float64; heading, speed: (A,) float64. Agents with a non-finite pose get none.
        """
        xy, heading, speed = (np.ascontiguousarray(v, dtype=float) for v in (xy, heading, speed))
        found, uncertain = frame_candidates(xy, heading, speed, horizon_s, *self._grid_arguments(), *self._row_arguments(max_lanes))
        if len(uncertain):  # the STRtree's queries for some agents' start lanes
            found = candidate_rows(self._start_lanes(xy, heading).fields(), xy, heading, speed, horizon_s,
                                   *self._row_arguments(max_lanes))
        return self._frame_lanes(len(xy), found)

    def candidate_lanes_at_last_poses(
        self, positions: np.ndarray, velocities: np.ndarray, headings: np.ndarray, rows: np.ndarray,
        max_lanes: int = MAX_LANES, horizon_s: float = LANE_HORIZON_S,
    ) -> FrameLanes:
        """candidate_lanes_batch of agents k = 0 to R - 1 at the last step of history rows rows[k] (R,) int64 (-1:
        none): positions, velocities (A, T, 2) and headings (A, T) float64, C-contiguous, the heading as
        features.agent_yaw takes it and the speed of the last velocity (`kernels.lanes.last_poses`), in one call."""
        found, uncertain = history_candidates(positions, velocities, headings, rows, horizon_s, *self._grid_arguments(),
                                              *self._row_arguments(max_lanes))
        if len(uncertain):
            return self.candidate_lanes_batch(*last_poses(positions, velocities, headings, rows), max_lanes, horizon_s)
        return self._frame_lanes(len(rows), found)

    def _grid_arguments(self) -> tuple:
        """start_pairs' arguments from the lane grid on, for the lookup (frame_candidates')."""
        grid = self._grid
        return (grid.grid, grid.cell_start, grid.run_lane, grid.run_first, grid.run_stop, grid.run_box, _SEARCH_RADII,
                MAX_HEADING_ERROR, GEOS_TOLERANCE_M, WIDE_SEARCH_RADIUS_M + GEOS_TOLERANCE_M + BOX_MARGIN_M)

    def _row_arguments(self, max_lanes: int) -> tuple:
        """candidate_rows' arguments from the side neighbours on."""
        return (self._side_start, self._side, self._segments.start, self._segments.count, self._segments.table, self._length,
                self._succ_start, self._succ, self._points, self._point_step, self._point_arc, self._point_start, max_lanes,
                CANDIDATE_POINTS, BACK_M, OFFSET_SCALE_M, HEADING_SCALE_RAD, DUPLICATE_MEAN_DISTANCE_M, MIN_HORIZON_M,
                HORIZON_MARGIN)

    def _frame_lanes(self, num_agents: int, found: tuple[np.ndarray, ...]) -> FrameLanes:
        """FrameLanes of candidate_rows' packed arrays."""
        index, value, polyline, lane_index = found
        return FrameLanes(num_agents, index[0], index[1], polyline, value[0], value[1], value[2], index[2], index[3],
                          lane_index, self._ids)
