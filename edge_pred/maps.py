"""Lane map, topology, drivable area and candidate lane lookup (one STRtree, shared by every entry point)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np
import shapely
from shapely import STRtree


class MapError(ValueError):
    """A lane map that cannot be used; the message names the lane and the problem."""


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


@dataclass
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
DUPLICATE_MEAN_DISTANCE_M = 0.5
CANDIDATE_POINTS = 41  # a candidate's centerline, sampled equally along its arc length  # candidates whose resampled centerlines are this close are one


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


def sample_polyline(points: np.ndarray, cumlen: np.ndarray, start: float, end: float, num: int) -> np.ndarray:
    """num points (num, 2) equally spaced between arc lengths start and end, clipped to the line."""
    start, end = max(0.0, start), min(float(cumlen[-1]), end)
    target = np.linspace(start, max(start, end), num)
    return np.stack([np.interp(target, cumlen, points[:, 0]), np.interp(target, cumlen, points[:, 1])], axis=1)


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
        self._sequence_polyline = lru_cache(maxsize=8192)(self._join_sequence)
        self._tree = STRtree([shapely.LineString(self.lanes[i].centerline) for i in self._ids])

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

    def _start_lanes(self, xy: np.ndarray, heading: float) -> list[tuple[str, _Projection]]:
        for radius in (SEARCH_RADIUS_M, WIDE_SEARCH_RADIUS_M):
            hits = self._tree.query(shapely.Point(xy), predicate="dwithin", distance=radius)
            starts = []
            for index in hits:
                lane_id = self._ids[int(index)]
                proj = project_onto_polyline(self.lanes[lane_id].centerline, self._cumlen[lane_id], xy)
                if abs(wrap_angle(heading - proj.lane_heading)) <= MAX_HEADING_ERROR:
                    starts.append((lane_id, proj))
            if starts:
                return starts
        return []

    def _neighbours_of(self, starts: list[tuple[str, _Projection]], xy: np.ndarray) -> list[tuple[str, _Projection]]:
        known = {lane_id for lane_id, _ in starts}
        extra = []
        for lane_id, _ in starts:
            lane = self.lanes[lane_id]
            for neighbour in (lane.left_neighbour, lane.right_neighbour):
                if neighbour and neighbour not in known:
                    known.add(neighbour)
                    proj = project_onto_polyline(self.lanes[neighbour].centerline, self._cumlen[neighbour], xy)
                    extra.append((neighbour, proj))
        return extra

    def _sequences(self, start: str, remaining: float, max_sequences: int) -> list[tuple[str, ...]]:
        """Lane sequences from start along successors until `remaining` metres are covered (DFS)."""
        done: list[tuple[str, ...]] = []
        stack: list[tuple[tuple[str, ...], float]] = [((start,), remaining)]
        while stack and len(done) < max_sequences:
            seq, left = stack.pop()
            successors = [s for s in self.lanes[seq[-1]].successors if s not in seq]
            if left <= 0.0 or not successors or len(seq) >= 12:
                done.append(seq)
                continue
            for succ in reversed(successors):
                stack.append((seq + (succ,), left - float(self._cumlen[succ][-1])))
        return done

    def _join_sequence(self, seq: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The joined centerline (N, 2) of a lane sequence and its arc lengths (N,); cached per map."""
        parts = [self.lanes[seq[0]].centerline]
        for lane_id in seq[1:]:
            nxt = self.lanes[lane_id].centerline
            gap = nxt[0] - parts[-1][-1]
            parts.append(nxt[1:] if abs(gap[0]) <= 0.05 and abs(gap[1]) <= 0.05 else nxt)
        line = np.concatenate(parts, axis=0)
        return line, arc_lengths(line)

    def candidate_lanes(
        self, xy: np.ndarray, heading: float, speed: float, max_lanes: int = 8, horizon_s: float = 3.0
    ) -> list[LaneCandidate]:
        """Ranked, deduplicated lane sequences an agent at pose (xy, heading) may follow for horizon_s.

        Start lanes are those within SEARCH_RADIUS_M whose direction agrees with the heading (within
        MAX_HEADING_ERROR), plus their left/right neighbours for lane changes. Each is extended along its
        successors until it covers HORIZON_MARGIN x the distance driven at `speed`; forks give one sequence
        per branch. Ranked by |lateral offset| / 1 m + heading error / 0.3 rad; capped at max_lanes.
        """
        xy = np.asarray(xy, dtype=float)
        if not np.isfinite(xy).all() or not math.isfinite(heading):
            return []
        starts = self._start_lanes(xy, heading)
        starts += self._neighbours_of(starts, xy)
        ahead = max(MIN_HORIZON_M, HORIZON_MARGIN * max(speed, 0.0) * horizon_s)
        candidates: list[LaneCandidate] = []
        seen: set[tuple[str, ...]] = set()
        for lane_id, proj in starts:
            remaining = ahead - (float(self._cumlen[lane_id][-1]) - proj.arc_length)
            heading_error = abs(float(wrap_angle(heading - proj.lane_heading)))
            cost = abs(proj.lateral_offset) / OFFSET_SCALE_M + heading_error / HEADING_SCALE_RAD
            for seq in self._sequences(lane_id, remaining, max_lanes):
                if seq in seen:
                    continue
                seen.add(seq)
                joined, cumlen = self._sequence_polyline(seq)
                line = sample_polyline(joined, cumlen, proj.arc_length - BACK_M, proj.arc_length + ahead, CANDIDATE_POINTS)
                candidates.append(LaneCandidate(seq, line, proj.lateral_offset, heading_error, cost))
        candidates.sort(key=lambda c: c.cost)
        return _drop_duplicates(candidates)[:max_lanes]


def _drop_duplicates(ranked: list[LaneCandidate]) -> list[LaneCandidate]:
    """Drop candidates whose centerline runs within DUPLICATE_MEAN_DISTANCE_M of a better-ranked one."""
    if len(ranked) < 2:
        return ranked
    shapes = np.stack([c.polyline[::4] for c in ranked])  # (C, P, 2)
    diff = shapes[:, None] - shapes[None]
    mean_dist = np.sqrt(np.einsum("abpk,abpk->abp", diff, diff)).mean(axis=2)  # (C, C)
    kept: list[int] = []
    for i in range(len(ranked)):
        if all(mean_dist[i, j] > DUPLICATE_MEAN_DISTANCE_M for j in kept):
            kept.append(i)
    return [ranked[i] for i in kept]
