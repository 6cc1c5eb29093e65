"""Synthetic multi-modal traffic scenes: seeded, deterministic, for tests and users without data.

`generate_scene(seed, index)` draws everything from `numpy.random.default_rng([seed, index])`, so the
same (seed, index) always gives identical arrays. The layout depends on `index % 4`:

- 0, 2: a 4-way intersection. Four arms at about 90 degrees (jittered, whole scene rotated),
  1-3 lanes each way per arm, 50-80 m long. Turn lanes: with one lane it turns left, goes straight and
  turns right; with two the left lane turns left or goes straight and the right lane goes straight or
  turns right; with three the left lane is a dedicated left-turn lane. Turns are cubic Bezier connector
  lanes through the box. A signal cycle gives opposite arms green together, first for
  through and right turns (6-9 s), then for left turns (3.5-5 s), with 2 s all-red between phases
  (index % 4 == 0); index % 4 == 2 has no signals. In both, a vehicle claims its connector once within
  comfortable braking distance of the stop line, and yields (stops at the line, if it can at
  <= 3.5 m/s^2) while a red light or another vehicle's claim on a crossing or merging connector (within
  2.5 m) holds; without signals also for a vehicle that has waited at a conflicting line since earlier
  (first come, first served). Vehicles side by side at a merge yield to the one that entered first.
- 1: a curved freeway (2-4 lanes, 450-600 m, radii >= 250 m) whose right lane forks into an exit ramp.
- 3: a curved two-way arterial (1-3 lanes each way, radii >= 120 m) with a side street forking off to
  the right (radius 25-40 m, a right turn).

Lanes are 3.5 m wide with left/right boundaries; roads are cut into pieces of about 50 m (the freeway
60 m), so that lanes have successors, predecessors and left/right neighbours (same direction only;
opposite lanes and connector lanes have none).

Vehicles (15-40 per scene, 60 % present at the start, the rest entering over the first 10 s at the
road entries when the entry is free) follow a random route along successors. Longitudinally they obey
the IDM (max acceleration 1.5 m/s^2, comfortable deceleration 2 m/s^2, jam gap 2 m, time headway 1-1.8 s)
behind the nearest vehicle ahead in the lanes of their route, a stop line they must yield at, or a
curve speed limit (lateral acceleration <= 2.5 m/s^2, anticipated at 1.5 m/s^2); accelerations are
clipped to [-6, 1.5]. Desired speeds: 10-15 m/s urban, 22-32 m/s freeway (10 % trucks of 10-12 m at
20-24 m/s). About 40 % (freeway 50 %) of the vehicles change lane once, to a same-direction neighbour
when the target lane is free within 12 m (else retried every second), moving across with a smooth
(quintic) lateral profile over 3-5 s. Scenes last 15 s at 10 Hz. Positions carry Gaussian noise of
0.1 m, headings 0.02 rad, velocities 0.1 m/s; headings and velocities are those of the noise-free
motion (so they agree with the positions up to that noise).
The focal agent is the vehicle observed longest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely

from edge_pred.contract import DT_S
from edge_pred.maps import Lane, LaneMap, project_onto_polyline, resample_polyline
from edge_pred.scene import Scene

LANE_WIDTH_M = 3.5
SCENE_STEPS = 150
PIECE_M = 50.0
FREEWAY_PIECE_M = 60.0
POSITION_NOISE_M = 0.1
HEADING_NOISE_RAD = 0.02
VELOCITY_NOISE_MPS = 0.1
MAX_ACCEL = 1.5
COMFORT_DECEL = 2.0
MAX_DECEL = 6.0
STOP_DECEL = 3.5
JAM_GAP_M = 2.0
LATERAL_ACCEL = 2.5
ANTICIPATION_DECEL = 1.5
LOOKAHEAD_M = 80.0
MERGE_LOOKAHEAD_M = 12.0
ENTRY_CLEARANCE_M = 20.0
LANE_CHANGE_CLEARANCE_M = 12.0
LAST_SPAWN_S = 10.0
ALL_RED_S = 2.0
CONFLICT_M = 2.5
COMMIT_MARGIN_M = 5.0
WAITING_ZONE_M = 8.0
INITIAL_SHARE = 0.6


@dataclass
class _Layout:
    """A generated road network: its lanes, where vehicles enter, and its intersection connectors' signal
    phases and conflicts."""

    lanes: list[Lane]
    entries: list[str]
    freeway: bool
    connector_phase: dict[str, int] = field(default_factory=dict)  # intersection connector -> signal phase
    conflicts: dict[str, set[str]] = field(default_factory=dict)  # connector -> connectors it crosses or merges with
    signalised: bool = True


@dataclass
class _Path:
    """A route's centerline resampled at about 1 m.

    xy: (N, 2); s: (N,) arc length; heading: (N,) unwrapped tangent direction; speed_cap: (N,) m/s
    lane_start, lane_end: (K,) arc length at which each lane of the route begins and ends
    """

    lane_ids: tuple[str, ...]
    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    speed_cap: np.ndarray
    lane_start: np.ndarray
    lane_end: np.ndarray
    stops: list[tuple[float, float, str]]  # (arc length where an intersection connector starts, ends, its id)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def lane_at(self, s: float) -> str:
        k = int(np.searchsorted(self.lane_end, s, side="right"))
        return self.lane_ids[min(k, len(self.lane_ids) - 1)]

    def pose(self, s: float) -> tuple[float, float, float]:
        """x, y and tangent heading at arc length s (linear between the evenly spaced points)."""
        last = len(self.s) - 1
        u = min(max(s / self.length * last, 0.0), float(last))
        i = min(int(u), last - 1)
        w = u - i
        xy, h = self.xy, self.heading
        return (
            float(xy[i, 0] + w * (xy[i + 1, 0] - xy[i, 0])),
            float(xy[i, 1] + w * (xy[i + 1, 1] - xy[i, 1])),
            float(h[i] + w * (h[i + 1] - h[i])),
        )


@dataclass
class _Vehicle:
    """One simulated vehicle: its route, arc length s along it, speed, driver parameters, lane change."""

    row: int
    path: _Path
    s: float
    speed: float
    desired_speed: float
    headway_s: float
    length: float
    width: float
    lane_change_at: float  # planned start time of the lane change, inf when none
    lane_change_from: float = 0.0  # lateral offset (left positive) from the new lane when it began
    lane_change_start: float = -math.inf
    lane_change_duration: float = 4.0
    committed: str | None = None  # the connector of an unsignalised box the vehicle has claimed
    release_s: float = math.inf  # arc length at which its rear leaves that connector

    def lateral(self, time: float) -> tuple[float, float]:
        """Offset from the path (m, left positive) and its rate (m/s): a quintic blend to zero."""
        tau = (time - self.lane_change_start) / self.lane_change_duration
        if tau >= 1.0:
            return 0.0, 0.0
        tau = max(tau, 0.0)
        blend = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        rate = 30.0 * tau * tau * (1.0 - tau) ** 2 / self.lane_change_duration
        return self.lane_change_from * (1.0 - blend), -self.lane_change_from * rate


# ---------------------------------------------------------------- geometry


def _left_normals(line: np.ndarray) -> np.ndarray:
    """Unit left normals (N, 2) of a polyline (N, 2)."""
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _offset(line: np.ndarray, distance: float) -> np.ndarray:
    """The polyline shifted sideways by distance (left positive)."""
    return line + distance * _left_normals(line)


def _integrate(start: np.ndarray, heading: float, curvature: np.ndarray) -> np.ndarray:
    """Points at 1 m spacing from start along a curvature profile (1/m per metre), (len + 1, 2)."""
    theta = heading + np.concatenate([[0.0], np.cumsum(curvature)])
    steps = np.stack([np.cos(theta[:-1]), np.sin(theta[:-1])], axis=1)
    return start + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])


def _curvy_profile(rng: np.random.Generator, length_m: float, min_radius: float) -> np.ndarray:
    """Piecewise constant curvature over 3-5 stretches; each is straight or an arc of radius >= min_radius."""
    n = int(length_m)
    cuts = np.sort(rng.choice(np.arange(20, n - 20), size=rng.integers(2, 5), replace=False))
    profile = np.zeros(n)
    for a, b in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [n]])):
        if rng.random() < 0.6:
            profile[a:b] = rng.choice([-1.0, 1.0]) / rng.uniform(min_radius, 3.0 * min_radius)
    return profile


def _bezier(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float) -> np.ndarray:
    """Cubic Bezier from p0 heading h0 to p1 heading h1, about one point per metre."""
    chord = float(np.linalg.norm(p1 - p0))
    reach = 0.4 * chord
    c0 = p0 + reach * np.array([math.cos(h0), math.sin(h0)])
    c1 = p1 - reach * np.array([math.cos(h1), math.sin(h1)])
    t = np.linspace(0.0, 1.0, max(8, int(chord) + 1))[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def _lane(lane_id: str, centre: np.ndarray) -> Lane:
    half = LANE_WIDTH_M / 2.0
    return Lane(lane_id, centre, left=_offset(centre, half), right=_offset(centre, -half))


def _link(before: Lane, after: Lane) -> None:
    before.successors.append(after.lane_id)
    after.predecessors.append(before.lane_id)


def _direction(a: np.ndarray, b: np.ndarray) -> float:
    """Heading of the vector from point a to point b."""
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _connector(lane_id: str, last: Lane, first: Lane) -> Lane:
    """A lane through the intersection box from the end of `last` to the start of `first`, linked to both."""
    start, end = last.centerline, first.centerline
    centre = _bezier(start[-1], _direction(start[-2], start[-1]), end[0], _direction(end[0], end[1]))
    connector = _lane(lane_id, centre)
    _link(last, connector)
    _link(connector, first)
    return connector


def _road(prefix: str, left_edge: np.ndarray, num_lanes: int, piece_m: float) -> list[list[Lane]]:
    """Lanes right of a left edge (N, 2) in its direction: road[piece][i], i = 0 the leftmost lane."""
    pieces = max(1, round((len(left_edge) - 1) / piece_m))
    cuts = np.linspace(0, len(left_edge) - 1, pieces + 1).round().astype(int)
    normals = _left_normals(left_edge)
    road: list[list[Lane]] = []
    for k in range(pieces):
        part = slice(cuts[k], cuts[k + 1] + 1)
        row = []
        for i in range(num_lanes):
            edge, n = left_edge[part], normals[part]
            lane = Lane(
                f"{prefix}.{k}.{i}",
                edge - (i + 0.5) * LANE_WIDTH_M * n,
                left=edge - i * LANE_WIDTH_M * n,
                right=edge - (i + 1) * LANE_WIDTH_M * n,
            )
            row.append(lane)
        for i in range(num_lanes):
            row[i].left_neighbour = row[i - 1].lane_id if i > 0 else None
            row[i].right_neighbour = row[i + 1].lane_id if i + 1 < num_lanes else None
            if road:
                _link(road[-1][i], row[i])
        road.append(row)
    return road


def _flatten(road: list[list[Lane]]) -> list[Lane]:
    return [lane for row in road for lane in row]


def _branch(rng: np.random.Generator, prefix: str, from_lane: Lane, radius: float, angle: float) -> list[Lane]:
    """A one-lane road forking off the end of from_lane to the right: an arc, then 60-100 m straight."""
    end_heading = _direction(from_lane.centerline[-2], from_lane.centerline[-1])
    arc_m = int(radius * angle)
    profile = np.concatenate([np.full(arc_m, -1.0 / radius), np.zeros(int(rng.uniform(60, 100)))])
    left_edge = _integrate(from_lane.left[-1], end_heading, profile)
    road = _road(prefix, left_edge, 1, PIECE_M)
    _link(from_lane, road[0][0])
    return _flatten(road)


# ---------------------------------------------------------------- layouts


def _movements(i: int, num_lanes: int) -> list[str]:
    """Turns allowed from incoming lane i (0 = leftmost): L left, S straight, R right."""
    if num_lanes == 1:
        return ["L", "S", "R"]
    if num_lanes == 2:
        return ["L", "S"] if i == 0 else ["S", "R"]
    return ["L"] if i == 0 else (["S"] if i == 1 else ["S", "R"])


def _conflicts(connectors: list[tuple[Lane, str]]) -> dict[str, set[str]]:
    """Connector pairs from different incoming lanes whose centerlines come within 2.5 m (cross or merge)."""
    lines = {c.lane_id: shapely.LineString(c.centerline) for c, _ in connectors}
    found: dict[str, set[str]] = {c.lane_id: set() for c, _ in connectors}
    for a, (ca, from_a) in enumerate(connectors):
        for cb, from_b in connectors[a + 1 :]:
            if from_a != from_b and lines[ca.lane_id].distance(lines[cb.lane_id]) < CONFLICT_M:
                found[ca.lane_id].add(cb.lane_id)
                found[cb.lane_id].add(ca.lane_id)
    return found


def _intersection(rng: np.random.Generator, signalised: bool) -> _Layout:
    counts = rng.integers(1, 4, size=4)
    box = LANE_WIDTH_M * counts.max() + rng.uniform(3.0, 6.0)
    rotation = rng.uniform(-math.pi, math.pi)
    arm_m = rng.uniform(50.0, 80.0)
    incoming, outgoing, lanes, phase, connectors = [], [], [], {}, []
    for k in range(4):
        phi = rotation + k * math.pi / 2 + rng.uniform(-0.12, 0.12)
        u = np.array([math.cos(phi), math.sin(phi)])
        axis = (box + np.arange(int(arm_m) + 1)[:, None]) * u
        outgoing.append(_road(f"a{k}.out", axis, int(counts[k]), PIECE_M))
        incoming.append(_road(f"a{k}.in", axis[::-1].copy(), int(counts[k]), PIECE_M))
        lanes += _flatten(outgoing[-1]) + _flatten(incoming[-1])
    for k in range(4):
        movements = [_movements(i, int(counts[k])) for i in range(int(counts[k]))]
        through = [i for i, moves in enumerate(movements) if "S" in moves]
        for i, last in enumerate(incoming[k][-1]):
            for move in movements[i]:
                target = outgoing[{"L": (k - 1) % 4, "S": (k + 2) % 4, "R": (k + 1) % 4}[move]][0]
                if move == "S":
                    first = target[min(through.index(i), len(target) - 1)]
                else:
                    first = target[0] if move == "L" else target[-1]
                connector = _connector(f"x{k}.{i}.{move}", last, first)
                phase[connector.lane_id] = 2 * (k % 2) + (move == "L")
                connectors.append((connector, last.lane_id))
                lanes.append(connector)
    entries = [lane.lane_id for road in incoming for lane in road[0]]
    return _Layout(lanes, entries, freeway=False, connector_phase=phase, conflicts=_conflicts(connectors),
                   signalised=signalised)


def _freeway(rng: np.random.Generator) -> _Layout:
    count = int(rng.integers(2, 5))
    length = rng.uniform(450.0, 600.0)
    edge = _integrate(np.zeros(2), rng.uniform(-math.pi, math.pi), _curvy_profile(rng, length, 250.0))
    road = _road("f", edge, count, FREEWAY_PIECE_M)
    fork = road[len(road) // 2 - 1][count - 1]
    ramp = _branch(rng, "ramp", fork, rng.uniform(150.0, 250.0), rng.uniform(0.3, 0.5))
    return _Layout(_flatten(road) + ramp, [lane.lane_id for lane in road[0]], freeway=True)


def _arterial(rng: np.random.Generator) -> _Layout:
    count = int(rng.integers(1, 4))
    length = rng.uniform(350.0, 450.0)
    centre = _integrate(np.zeros(2), rng.uniform(-math.pi, math.pi), _curvy_profile(rng, length, 120.0))
    forward = _road("e", centre, count, PIECE_M)
    backward = _road("w", centre[::-1].copy(), count, PIECE_M)
    side = _branch(rng, "side", forward[len(forward) // 2 - 1][count - 1], rng.uniform(25.0, 40.0), math.pi / 2)
    entries = [lane.lane_id for lane in forward[0] + backward[0]]
    return _Layout(_flatten(forward) + _flatten(backward) + side, entries, freeway=False)


# ---------------------------------------------------------------- motion


def _build_path(route: tuple[str, ...], lanes: dict[str, Lane], connectors: dict[str, int]) -> _Path:
    parts, ends = [], []
    total = 0.0
    for lane_id in route:
        line = lanes[lane_id].centerline
        if parts:
            line = line[1:] if np.allclose(line[0], parts[-1][-1], atol=0.05) else line
            total += float(np.linalg.norm(line[0] - parts[-1][-1]))
        total += float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        parts.append(line)
        ends.append(total)
    raw = np.concatenate(parts)
    xy = resample_polyline(raw, max(2, int(total) + 1))
    s = np.linspace(0.0, total, len(xy))
    tangent = np.gradient(xy, axis=0)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    curvature = np.convolve(np.abs(np.gradient(heading, s)), np.ones(5) / 5.0, mode="same")
    cap = np.sqrt(LATERAL_ACCEL / np.maximum(curvature, 1e-4))
    spacing = total / max(len(xy) - 1, 1)
    for i in range(len(cap) - 2, -1, -1):  # brake for a curve ahead at ANTICIPATION_DECEL
        cap[i] = min(cap[i], math.sqrt(cap[i + 1] ** 2 + 2.0 * ANTICIPATION_DECEL * spacing))
    lane_end = np.asarray(ends)
    lane_start = np.concatenate([[0.0], lane_end[:-1]])
    stops = [(float(lane_start[k]), float(lane_end[k]), r) for k, r in enumerate(route) if r in connectors]
    return _Path(route, xy, s, heading, cap, lane_start, lane_end, stops)


class _Traffic:
    """The vehicles of one scene and the per-step rules that move them."""

    def __init__(self, rng: np.random.Generator, layout: _Layout) -> None:
        self.rng = rng
        self.layout = layout
        self.lanes = {lane.lane_id: lane for lane in layout.lanes}
        self.lane_index = {lane_id: i for i, lane_id in enumerate(self.lanes)}
        self.paths: dict[tuple[str, ...], _Path] = {}
        through_s, left_s = rng.uniform(6.0, 9.0), rng.uniform(3.5, 5.0)
        self.phases = [0, -1, 1, -1, 2, -1, 3, -1]  # -1: all red, clearing the box
        self.phase_ends = np.cumsum([through_s, ALL_RED_S, left_s, ALL_RED_S] * 2)
        self.signal_offset = rng.uniform(0.0, float(self.phase_ends[-1]))
        self.vehicles: list[_Vehicle] = []  # every vehicle of the scene, by row
        self.active: list[_Vehicle] = []  # those on the road now
        self.states = np.zeros((0, 5))
        self.box_users: dict[str, set[int]] = {}  # connector -> rows that claimed it
        self.waiting: dict[int, tuple[float, str]] = {}  # row -> (since when, connector) stopped at a line

    def path_from(self, lane_id: str) -> _Path:
        route = [lane_id]
        while self.lanes[route[-1]].successors and len(route) < 30:
            options = [s for s in self.lanes[route[-1]].successors if s not in route]
            if not options:
                break
            route.append(options[int(self.rng.integers(len(options)))])
        key = tuple(route)
        if key not in self.paths:
            self.paths[key] = _build_path(key, self.lanes, self.layout.connector_phase)
        return self.paths[key]

    def new_vehicle(self, row: int, path: _Path, s: float, time: float) -> _Vehicle:
        rng = self.rng
        truck = self.layout.freeway and rng.random() < 0.1
        if truck:
            desired, length, width = rng.uniform(20.0, 24.0), rng.uniform(10.0, 12.0), 2.5
        else:
            low, high = (22.0, 32.0) if self.layout.freeway else (10.0, 15.0)
            desired, length, width = rng.uniform(low, high), rng.uniform(4.2, 5.2), rng.uniform(1.75, 2.0)
        changes = rng.random() < (0.5 if self.layout.freeway else 0.4)
        return _Vehicle(
            row=row,
            path=path,
            s=s,
            speed=min(desired, float(np.interp(s, path.s, path.speed_cap))) * rng.uniform(0.7, 1.0),
            desired_speed=desired,
            headway_s=rng.uniform(1.0, 1.8),
            length=length,
            width=width,
            lane_change_at=time + rng.uniform(0.5, 8.0) if changes else math.inf,
            lane_change_duration=rng.uniform(3.0, 5.0),
        )

    def add_vehicle(self, path: _Path, s: float, time: float) -> _Vehicle:
        vehicle = self.new_vehicle(len(self.vehicles), path, s, time)
        self.vehicles.append(vehicle)
        self.active.append(vehicle)
        self.update_states(time)
        return vehicle

    def spawn(self, pending: list[tuple[float, str]], time: float) -> list[tuple[float, str]]:
        """Enter the pending (time, entry lane) vehicles that are due and whose entry is free; the rest wait
        (up to 2 s after LAST_SPAWN_S, then they are dropped)."""
        if time > LAST_SPAWN_S + 2.0:
            return []
        waiting = []
        for spawn_time, entry in pending:
            if spawn_time <= time and self.entry_is_free(entry):
                self.add_vehicle(self.path_from(entry), 0.0, time)
            else:
                waiting.append((spawn_time, entry))
        return waiting

    def advance(self, time: float) -> None:
        """One DT_S step: IDM accelerations, due lane changes, motion; vehicles past their route's end leave."""
        for v, a in zip(self.active, self.accelerations(time)):
            if time >= v.lane_change_at:
                self.try_lane_change(v, time)
            new_speed = max(0.0, v.speed + a * DT_S)
            v.s += 0.5 * (v.speed + new_speed) * DT_S
            v.speed = new_speed
            if v.s > v.release_s or v.s >= v.path.length:
                self.release(v)
        self.active = [v for v in self.active if v.s < v.path.length]

    def state(self, v: _Vehicle, time: float) -> tuple[float, float, float, float, float]:
        """Noise-free x, y, vx, vy and heading of a vehicle."""
        x, y, tangent = v.path.pose(v.s)
        offset, rate = v.lateral(time)
        cos, sin = math.cos(tangent), math.sin(tangent)
        vx, vy = v.speed * cos - rate * sin, v.speed * sin + rate * cos
        heading = math.atan2(vy, vx) if math.hypot(vx, vy) > 0.3 else tangent
        return x - offset * sin, y + offset * cos, vx, vy, heading

    def update_states(self, time: float) -> None:
        """states: (n, 5) x, y, vx, vy, heading of the active vehicles at `time`."""
        self.states = np.array([self.state(v, time) for v in self.active], dtype=float).reshape(-1, 5)

    def is_green(self, phase: int, time: float) -> bool:
        """Phases 0-3: arms 0/2 through and right, arms 0/2 left, arms 1/3 through and right, 1/3 left."""
        cycle_time = (time + self.signal_offset) % float(self.phase_ends[-1])
        return self.phases[int(np.searchsorted(self.phase_ends, cycle_time, side="right"))] == phase

    def entry_is_free(self, lane_id: str) -> bool:
        start = self.lanes[lane_id].centerline[0]
        return bool((np.linalg.norm(self.states[:, :2] - start, axis=1) > ENTRY_CLEARANCE_M).all())

    def accelerations(self, time: float) -> np.ndarray:
        """IDM accelerations (n,) of the active vehicles (leader, red stop line, curve speed cap)."""
        count = len(self.active)
        xy = self.states[:, :2]
        forward = np.stack([np.cos(self.states[:, 4]), np.sin(self.states[:, 4])], axis=1)
        upcoming = self.lanes_within(LOOKAHEAD_M)
        occupied = self.lanes_within(MERGE_LOOKAHEAD_M)  # a vehicle about to merge counts as there
        rel = xy[None, :, :] - xy[:, None, :]
        lengths = np.array([v.length for v in self.active])
        gap = np.linalg.norm(rel, axis=-1) - (lengths[:, None] + lengths[None, :]) / 2.0
        shares_lane = (upcoming.astype(np.int32) @ occupied.T.astype(np.int32)) > 0
        follows = shares_lane & (np.einsum("ijk,ik->ij", rel, forward) > 0.0)
        np.fill_diagonal(follows, False)
        rows = np.array([v.row for v in self.active])
        follows &= ~(follows.T & (rows[:, None] < rows[None, :]))  # side by side at a merge: first come goes first
        gap = np.where(follows, gap, np.inf)
        result = np.zeros(count)
        for i, v in enumerate(self.active):
            leader = int(np.argmin(gap[i]))
            lead_gap, lead_speed = math.inf, 0.0
            if follows[i, leader]:
                lead_gap, lead_speed = gap[i, leader], self.active[leader].speed
            stop = self.stop_ahead(v, time)
            if stop < lead_gap:
                lead_gap, lead_speed = stop, 0.0
            result[i] = self.idm(v, lead_gap, lead_speed)
        return result

    def lanes_within(self, distance: float) -> np.ndarray:
        """(n, lanes) bool: the lanes of each active vehicle's route within `distance` ahead of it."""
        mask = np.zeros((len(self.active), len(self.lanes)), dtype=bool)
        for i, v in enumerate(self.active):
            ahead = (v.path.lane_end > v.s) & (v.path.lane_start < v.s + distance)
            mask[i, [self.lane_index[r] for r, a in zip(v.path.lane_ids, ahead) if a]] = True
        return mask

    def stop_ahead(self, v: _Vehicle, time: float) -> float:
        """Distance to the stop line of the next intersection connector when the vehicle must and can stop
        there, else inf. It must stop for a red light, for another vehicle's claim on a conflicting
        connector and, without signals, for a vehicle waiting at a conflicting line since earlier. It claims
        its connector once within comfortable braking distance of the line, or when it can no longer stop."""
        for start, end, connector in v.path.stops:
            distance = start - v.s - v.length / 2.0
            if distance <= -0.5:
                continue
            if v.committed == connector:
                return math.inf
            conflicts = self.layout.conflicts[connector]
            red = self.layout.signalised and not self.is_green(self.layout.connector_phase[connector], time)
            since = self.waiting.get(v.row, (time, connector))[0]
            earlier = (w for row, w in self.waiting.items() if row != v.row and w[1] in conflicts)
            blocked = (
                red
                or any(self.box_users.get(c) for c in conflicts)
                or (not self.layout.signalised and any(w[0] < since for w in earlier))
            )
            if blocked and distance >= v.speed**2 / (2.0 * STOP_DECEL) - 0.5:
                if distance < WAITING_ZONE_M:
                    self.waiting[v.row] = (since, connector)
                return max(distance, 0.1)
            if blocked or distance < v.speed**2 / (2.0 * COMFORT_DECEL) + COMMIT_MARGIN_M:
                self.release(v)
                v.committed, v.release_s = connector, end + v.length / 2.0
                self.box_users.setdefault(connector, set()).add(v.row)
            return math.inf
        return math.inf

    def release(self, v: _Vehicle) -> None:
        """Give up the vehicle's claim on (or its place in the queue for) an intersection connector."""
        self.waiting.pop(v.row, None)
        if v.committed is not None:
            self.box_users[v.committed].discard(v.row)
            v.committed, v.release_s = None, math.inf

    def idm(self, v: _Vehicle, gap: float, lead_speed: float) -> float:
        target = max(0.5, min(v.desired_speed, float(np.interp(v.s + v.speed, v.path.s, v.path.speed_cap))))
        free = 1.0 - (v.speed / target) ** 4
        interaction = 0.0
        if math.isfinite(gap):
            braking = v.speed * (v.speed - lead_speed) / (2.0 * math.sqrt(MAX_ACCEL * COMFORT_DECEL))
            wanted = JAM_GAP_M + max(0.0, v.speed * v.headway_s + braking)
            interaction = (wanted / max(gap, 0.1)) ** 2
        return float(np.clip(MAX_ACCEL * (free - interaction), -MAX_DECEL, MAX_ACCEL))

    def try_lane_change(self, v: _Vehicle, time: float) -> None:
        """Start the planned lane change when a same-direction neighbour is free; else retry in 1 s."""
        lane = self.lanes[v.path.lane_at(v.s)]
        sides = [n for n in (lane.left_neighbour, lane.right_neighbour) if n]
        v.lane_change_at = time + 1.0
        if not sides:
            return
        target = sides[int(self.rng.integers(len(sides)))]
        here = self.states[self.active.index(v), :2]
        for other, xy in zip(self.active, self.states[:, :2]):
            if other is not v and other.path.lane_at(other.s) == target:
                if np.linalg.norm(xy - here) < LANE_CHANGE_CLEARANCE_M:
                    return
        path = self.path_from(target)
        proj = project_onto_polyline(path.xy, path.s, here)
        if not 2.5 < abs(proj.lateral_offset) < 4.5 or path.length - proj.arc_length < 40.0:
            return
        self.release(v)
        v.path, v.s = path, proj.arc_length
        v.lane_change_from, v.lane_change_start = proj.lateral_offset, time
        v.lane_change_at = math.inf


def _layout(rng: np.random.Generator, index: int) -> _Layout:
    kind = index % 4
    if kind in (0, 2):
        return _intersection(rng, signalised=kind == 0)
    return _freeway(rng) if kind == 1 else _arterial(rng)


def _place_initial(traffic: _Traffic, count: int) -> None:
    """Vehicles already on the road at t = 0, at least 15 m apart, outside intersection boxes and slow enough
    to stop at the next stop line."""
    entries = traffic.layout.entries
    for _ in range(count):
        for _attempt in range(10):
            path = traffic.path_from(entries[int(traffic.rng.integers(len(entries)))])
            s = traffic.rng.uniform(0.0, 0.6 * path.length)
            x, y, _ = path.pose(s)
            if path.lane_at(s) in traffic.layout.connector_phase:
                continue  # never start inside the intersection box
            if all(math.dist(v.path.pose(v.s)[:2], (x, y)) > 15.0 for v in traffic.active):
                vehicle = traffic.add_vehicle(path, s, 0.0)
                ahead = [start - s - vehicle.length / 2.0 for start, _, _ in path.stops if start > s]
                if ahead:  # near an intersection: slow enough to stop at its line
                    vehicle.speed = min(vehicle.speed, math.sqrt(2.0 * COMFORT_DECEL * max(ahead[0] - 2.0, 0.0)))
                break


def generate_scene(seed: int, index: int) -> Scene:
    """A deterministic synthetic scene (see the module docstring)."""
    rng = np.random.default_rng([seed, index])
    layout = _layout(rng, index)
    lane_map = LaneMap(layout.lanes, name=f"synthetic-{seed}-{index}")
    traffic = _Traffic(rng, layout)
    total = int(rng.integers(15, 41))
    _place_initial(traffic, round(INITIAL_SHARE * total))
    later = total - len(traffic.vehicles)
    times = np.sort(rng.uniform(0.0, LAST_SPAWN_S, size=later)).tolist()
    pending = list(zip(times, [layout.entries[int(i)] for i in rng.integers(len(layout.entries), size=later)]))
    positions = np.full((total, SCENE_STEPS, 2), np.nan)
    velocities = np.full((total, SCENE_STEPS, 2), np.nan)
    headings = np.full((total, SCENE_STEPS), np.nan)
    for step in range(SCENE_STEPS):
        time = step * DT_S
        traffic.update_states(time)
        pending = traffic.spawn(pending, time)
        if traffic.active:
            rows = [v.row for v in traffic.active]
            positions[rows, step] = traffic.states[:, :2]
            velocities[rows, step] = traffic.states[:, 2:4]
            headings[rows, step] = traffic.states[:, 4]
            traffic.advance(time)
    count = len(traffic.vehicles)
    valid = np.isfinite(positions[:count]).all(-1)
    return Scene(
        scene_id=f"synthetic-{seed}-{index}",
        agent_ids=[str(i) for i in range(count)],
        classes=["vehicle"] * count,
        positions=positions[:count] + rng.normal(0.0, POSITION_NOISE_M, (count, SCENE_STEPS, 2)),
        headings=headings[:count] + rng.normal(0.0, HEADING_NOISE_RAD, (count, SCENE_STEPS)),
        velocities=velocities[:count] + rng.normal(0.0, VELOCITY_NOISE_MPS, (count, SCENE_STEPS, 2)),
        valid=valid,
        sizes=np.array([[v.length, v.width] for v in traffic.vehicles]),
        lane_map=lane_map,
        focal=[int(np.argmax(valid.sum(axis=1)))],
        timestamps_ns=np.arange(SCENE_STEPS, dtype=np.int64) * round(DT_S * 1e9),
    )
