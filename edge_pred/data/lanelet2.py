"""Lanelet2 OSM XML maps (INTERACTION's maps, Autoware's `lanelet2_map.osm`) to a LaneMap.

Our own reader over xml.etree (the `lanelet2` package has x86_64 wheels only). Nodes are projected to the
map frame by a `Projection`: `UtmProjection` (UTM about an origin; INTERACTION: lat 0, lon 0, as the
dataset's own tools do), `MgrsProjection` (Autoware's default: metres inside one MGRS 100 km square) or
`LocalProjection` (the nodes' `local_x`/`local_y` tags).

Which lanelets become lanes: relations tagged `type=lanelet` with one `left` and one `right` member way.
A lanelet is for vehicles when its `participant:vehicle` tag says so (`yes`/`no` wins over everything),
else when some `participant:vehicle:<kind>=yes` tag is present, else when its `subtype` is missing or one
of VEHICLE_SUBTYPES; the others (crosswalk, walkway, stairs, bicycle_lane, rail, ...) are left out, and so
is their area. A lanelet with a bound of fewer than 2 distinct points is skipped and counted (a warning
names it), never an error.

Geometry: the left bound's stored direction is the driving direction; the right bound is reversed when its
end points lie the other way round (its start nearer the left bound's end), and both are reversed when the
left bound then lies on the right of the lane (as Lanelet2 aligns bounds when it reads a file). The
centerline is the mean of the two bounds resampled to the same number of points (the larger of the two
counts) equally along their own arc lengths. A lanelet tagged `one_way=no` (or `false`) is drivable both
ways: it gives a second lane `"<id>-rev"` with the reversed bounds swapped (its left is the reversed right).

Topology: B succeeds A when B's left and right bounds start where A's end (both end points within
ENDPOINT_TOLERANCE_M, which shared nodes always are); predecessors are the inverse. B is A's left
neighbour when B's right bound is A's left bound, node for node in the same direction (a shared way); a
bound shared in the opposite direction is an oncoming lane, not a neighbour. The drivable area is the
union of the vehicle lanelets' polygons (left bound + reversed right bound).
"""

from __future__ import annotations

import abc
import logging
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import shapely

from edge_pred.errors import MapError
from edge_pred.maps import Lane, LaneMap, resample_polyline

log = logging.getLogger(__name__)

VEHICLE_SUBTYPES = frozenset({"road", "highway", "intersection", "play_street", "road_shoulder", "bus_lane"})
TWO_WAY_VALUES = frozenset({"no", "false"})
ENDPOINT_TOLERANCE_M = 1e-3
REVERSE_SUFFIX = "-rev"


@dataclass(frozen=True)
class OsmNodes:
    """The nodes of one OSM file in file order, as the projections read them.

    lat, lon: (N,) float64 degrees, NaN where a node has no such attribute
    local: (N, 2) float64 metres from the `local_x`/`local_y` tags, NaN where absent
    """

    source: str
    ids: list[str]
    lat: np.ndarray
    lon: np.ndarray
    local: np.ndarray
    first_mgrs_code: str | None  # the `mgrs_code` tag of the file's first node, when it has one

    def require(self, rows: np.ndarray, values: np.ndarray, what: str) -> None:
        """MapError naming the first node of rows whose values (N,) or (N, 2) are not all finite."""
        finite = np.isfinite(values[rows]).reshape(len(rows), -1).all(axis=1)
        if not finite.all():
            node = self.ids[int(rows[np.argmin(finite)])]
            raise MapError(f"{self.source}: node {node} has no {what}")


class Projection(abc.ABC):
    """Map-frame metres of OSM nodes."""

    @abc.abstractmethod
    def project(self, nodes: OsmNodes, rows: np.ndarray) -> np.ndarray:
        """(R, 2) float64 metres of the nodes at rows (R,) int; MapError naming a node that lacks the input."""


@lru_cache(maxsize=16)
def _utm(zone: int, south: bool):
    """lon, lat degrees -> UTM easting, northing of the zone (any point, also outside the zone's strip)."""
    from pyproj import Transformer

    return Transformer.from_crs("EPSG:4326", f"EPSG:{(32700 if south else 32600) + zone}", always_xy=True)


def utm_zone(lat: float, lon: float) -> int:
    """The standard UTM zone of a point, with the Norway and Svalbard exceptions."""
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        return 32
    if 72.0 <= lat < 84.0 and 0.0 <= lon < 42.0:
        return 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    return zone


def _check_lat_lon(lat: float, lon: float, what: str) -> None:
    if not (-80.0 <= lat <= 84.0 and -180.0 <= lon <= 180.0):
        raise MapError(f"{what} ({lat}, {lon}) is outside UTM's range (lat -80..84, lon -180..180)")


@dataclass(frozen=True)
class UtmProjection(Projection):
    """local = utm(lat, lon) - utm(lat0, lon0), in the UTM zone of the origin (WGS84) for every node."""

    lat0: float = 0.0
    lon0: float = 0.0

    def __post_init__(self) -> None:
        _check_lat_lon(self.lat0, self.lon0, "UTM origin")

    def project(self, nodes: OsmNodes, rows: np.ndarray) -> np.ndarray:
        nodes.require(rows, nodes.lat, "lat")
        nodes.require(rows, nodes.lon, "lon")
        transformer = _utm(utm_zone(self.lat0, self.lon0), False)  # the false northing cancels out
        x, y = transformer.transform(nodes.lon[rows], nodes.lat[rows])
        x0, y0 = transformer.transform(self.lon0, self.lat0)
        return np.stack([np.asarray(x) - x0, np.asarray(y) - y0], axis=1)


_BANDS = "CDEFGHJKLMNPQRSTUVWX"  # 8 degrees each from -80, X 12 degrees
_COLUMNS = ("STUVWXYZ", "ABCDEFGH", "JKLMNPQR")  # by zone % 3
_ROWS = "ABCDEFGHJKLMNPQRSTUV"  # 100 km each, 'A' at northing 0 in odd zones, 'F' in even zones
_GRID = re.compile(r"^(\d{1,2})([C-HJ-NP-X])([A-HJ-NP-Z])([A-HJ-NP-V])")


def parse_mgrs_grid(grid: str) -> tuple[int, str, str, str]:
    """(zone, band, column, row) of an MGRS 100 km square like "54SUE" (also the start of a longer code)."""
    match = _GRID.match(grid.strip().upper())
    zone = int(match.group(1)) if match else 0
    if not match or not 1 <= zone <= 60 or match.group(3) not in _COLUMNS[zone % 3]:
        raise MapError(f"{grid!r} is not an MGRS 100 km square (zone 1..60, latitude band, two letters: e.g. 54SUE)")
    return zone, match.group(2), match.group(3), match.group(4)


def mgrs_grid_of(lat: float, lon: float) -> str:
    """The MGRS 100 km square that holds a point, e.g. "54SUE"."""
    _check_lat_lon(lat, lon, "point")
    zone = utm_zone(lat, lon)
    easting, northing = _utm(zone, lat < 0.0).transform(lon, lat)
    band = _BANDS[min(int((lat + 80.0) // 8.0), len(_BANDS) - 1)]
    column = _COLUMNS[zone % 3][int(easting // 100_000) - 1]
    row = _ROWS[(int(northing // 100_000) + (5 if zone % 2 == 0 else 0)) % 20]
    return f"{zone}{band}{column}{row}"


def mgrs_square_origin(grid: str) -> tuple[int, bool, float, float]:
    """(zone, south, easting, northing) of the south-west corner of an MGRS 100 km square. The row letter
    repeats every 2,000 km; the latitude band picks the repetition."""
    zone, band, column, row = parse_mgrs_grid(grid)
    south = band < "N"
    easting = 100_000.0 * (_COLUMNS[zone % 3].index(column) + 1)
    first = 100_000.0 * ((_ROWS.index(row) - (5 if zone % 2 == 0 else 0)) % 20)
    lat_low = -80.0 + 8.0 * _BANDS.index(band)
    lat_high = 84.0 if band == "X" else lat_low + 8.0
    meridian = -183.0 + 6.0 * zone
    transformer = _utm(zone, south)
    low, high = (transformer.transform(meridian, lat)[1] for lat in (lat_low, lat_high))
    gap = lambda n: max(low - (n + 100_000.0), n - high, 0.0)  # distance between square and band
    northing = min((first + 2_000_000.0 * k for k in range(6)), key=gap)
    return zone, south, easting, northing


@dataclass(frozen=True)
class MgrsProjection(Projection):
    """Metres from the south-west corner of one MGRS 100 km square, in that square's UTM zone (WGS84) for
    every node (as Autoware's MGRS projector). grid None: the first node's `mgrs_code` tag when it has one,
    else the square of the first node's lat/lon."""

    grid: str | None = None

    def __post_init__(self) -> None:
        if self.grid is not None:
            zone, band, column, row = parse_mgrs_grid(self.grid)
            object.__setattr__(self, "grid", f"{zone}{band}{column}{row}")

    def grid_for(self, nodes: OsmNodes) -> str:
        """The square this projection uses for a file's nodes."""
        if self.grid is not None:
            return self.grid
        if not nodes.ids:
            raise MapError(f"{nodes.source}: no nodes to take the MGRS grid from")
        if nodes.first_mgrs_code:
            try:
                zone, band, column, row = parse_mgrs_grid(nodes.first_mgrs_code)
            except MapError as exc:
                raise MapError(f"{nodes.source}: node {nodes.ids[0]} mgrs_code: {exc}") from None
            return f"{zone}{band}{column}{row}"
        nodes.require(np.array([0]), nodes.lat, "lat")
        nodes.require(np.array([0]), nodes.lon, "lon")
        return mgrs_grid_of(float(nodes.lat[0]), float(nodes.lon[0]))

    def project(self, nodes: OsmNodes, rows: np.ndarray) -> np.ndarray:
        zone, south, easting, northing = mgrs_square_origin(self.grid_for(nodes))
        nodes.require(rows, nodes.lat, "lat")
        nodes.require(rows, nodes.lon, "lon")
        x, y = _utm(zone, south).transform(nodes.lon[rows], nodes.lat[rows])
        return np.stack([np.asarray(x) - easting, np.asarray(y) - northing], axis=1)


@dataclass(frozen=True)
class LocalProjection(Projection):
    """The nodes' own `local_x`/`local_y` tags (Autoware's `local` projector type)."""

    def project(self, nodes: OsmNodes, rows: np.ndarray) -> np.ndarray:
        nodes.require(rows, nodes.local, "local_x/local_y tags")
        return nodes.local[rows].copy()


PROJECTIONS: dict[str, type[Projection]] = {"utm": UtmProjection, "mgrs": MgrsProjection, "local": LocalProjection}


def projection_from_name(kind: str, **params: object) -> Projection:
    """A projection by its config name: "utm" (lat0, lon0), "mgrs" (grid), "local"; MapError when unknown."""
    cls = PROJECTIONS.get(kind)
    if cls is None:
        raise MapError(f"unknown map projection {kind!r}; known: {', '.join(PROJECTIONS)}")
    try:
        return cls(**params)
    except TypeError as exc:
        raise MapError(f"projection {kind!r}: {exc}") from None


@dataclass(frozen=True)
class Lanelet2Map:
    """A loaded Lanelet2 file: the lanes, and the ids of the lanelets left out (by rule, or degenerate)."""

    lane_map: LaneMap
    not_for_vehicles: tuple[str, ...]
    degenerate: tuple[str, ...]  # a bound with fewer than 2 distinct points


@dataclass
class _Lanelet:
    """One vehicle lanelet, bounds in driving direction: node ids and (M, 2) map-frame points."""

    lanelet_id: str
    left_ids: tuple[str, ...]
    right_ids: tuple[str, ...]
    left: np.ndarray
    right: np.ndarray
    two_way: bool


def _tags(element: ET.Element) -> dict[str, str]:
    return {t.get("k", ""): t.get("v", "") for t in element.iter("tag")}


def _read_nodes(root: ET.Element, source: str) -> OsmNodes:
    ids, lat, lon, local = [], [], [], []
    first_code = None
    for k, node in enumerate(root.iter("node")):
        node_id = node.get("id")
        if node_id is None:
            raise MapError(f"{source}: node number {k + 1} in the file has no id")
        try:
            lat.append(float(node.get("lat", "nan")))
            lon.append(float(node.get("lon", "nan")))
            x = y = math.nan
            if len(node):
                tags = _tags(node)
                x, y = float(tags.get("local_x", "nan")), float(tags.get("local_y", "nan"))
                if k == 0:
                    first_code = tags.get("mgrs_code")
        except ValueError as exc:
            raise MapError(f"{source}: node {node_id} has a bad coordinate ({exc})") from None
        ids.append(node_id)
        local.append((x, y))
    return OsmNodes(source, ids, np.asarray(lat, dtype=float), np.asarray(lon, dtype=float),
                    np.asarray(local, dtype=float).reshape(-1, 2), first_code)


def is_for_vehicles(tags: dict[str, str]) -> bool:
    """The module's rule: `participant:vehicle`, else a `participant:vehicle:<kind>=yes`, else the subtype."""
    explicit = tags.get("participant:vehicle")
    if explicit is not None:
        return explicit == "yes"
    if any(k.startswith("participant:vehicle:") and v == "yes" for k, v in tags.items()):
        return True
    return tags.get("subtype", "road") in VEHICLE_SUBTYPES


def _bound_ref(relation: ET.Element, role: str, where: str) -> str:
    refs = [m.get("ref") for m in relation.iter("member") if m.get("role") == role and m.get("type", "way") == "way"]
    if len(refs) != 1 or refs[0] is None:
        raise MapError(f"{where} needs exactly one '{role}' way member, has {len(refs)}")
    return refs[0]


def _distinct_count(points: np.ndarray) -> int:
    return 0 if len(points) == 0 else 1 + int((np.abs(np.diff(points, axis=0)).max(axis=1) > 0.0).sum())


def _aligned(left_ids, right_ids, left, right) -> tuple[tuple, tuple, np.ndarray, np.ndarray]:
    """Bounds in one driving direction with the left bound on the left (see the module docstring)."""
    straight = np.hypot(*(left[0] - right[0])) + np.hypot(*(left[-1] - right[-1]))
    crossed = np.hypot(*(left[0] - right[-1])) + np.hypot(*(left[-1] - right[0]))
    if crossed < straight:
        right_ids, right = right_ids[::-1], right[::-1]
    num = max(len(left), len(right))
    l, r = resample_polyline(left, num), resample_polyline(right, num)
    direction = np.diff((l + r) / 2.0, axis=0)
    across = ((l - r)[1:] + (l - r)[:-1]) / 2.0
    if float(np.sum(direction[:, 0] * across[:, 1] - direction[:, 1] * across[:, 0])) < 0.0:
        left_ids, right_ids, left, right = left_ids[::-1], right_ids[::-1], left[::-1], right[::-1]
    return left_ids, right_ids, left, right


def _centerline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    num = max(len(left), len(right))
    return (resample_polyline(left, num) + resample_polyline(right, num)) / 2.0


def _successors(lanelets: list[_Lanelet]) -> list[list[int]]:
    """successors[a] = indices b whose bounds start within ENDPOINT_TOLERANCE_M of a's bound ends."""
    left_start = np.array([x.left[0] for x in lanelets])
    right_start = np.array([x.right[0] for x in lanelets])
    left_end = np.array([x.left[-1] for x in lanelets])
    right_end = np.array([x.right[-1] for x in lanelets])
    tree = shapely.STRtree(shapely.points(left_start))
    a, b = tree.query(shapely.points(left_end), predicate="dwithin", distance=ENDPOINT_TOLERANCE_M)
    keep = (a != b) & (np.hypot(*(right_end[a] - right_start[b]).T) <= ENDPOINT_TOLERANCE_M)
    rows: list[list[int]] = [[] for _ in lanelets]
    for i, j in sorted(zip(a[keep].tolist(), b[keep].tolist())):
        rows[i].append(j)
    return rows


def _with_reverses(lanelets: list[_Lanelet]) -> list[_Lanelet]:
    out = []
    for x in lanelets:
        out.append(x)
        if x.two_way:
            out.append(_Lanelet(x.lanelet_id + REVERSE_SUFFIX, x.right_ids[::-1], x.left_ids[::-1],
                                x.right[::-1].copy(), x.left[::-1].copy(), True))
    return out


def _lanes(lanelets: list[_Lanelet]) -> list[Lane]:
    ids = [x.lanelet_id for x in lanelets]
    successors = _successors(lanelets)
    predecessors: list[list[int]] = [[] for _ in lanelets]
    for i, row in enumerate(successors):
        for j in row:
            predecessors[j].append(i)
    by_right = {}
    by_left = {}
    for i, x in enumerate(lanelets):
        by_right.setdefault(x.right_ids, i)
        by_left.setdefault(x.left_ids, i)
    lanes = []
    for i, x in enumerate(lanelets):
        left_n, right_n = by_right.get(x.left_ids), by_left.get(x.right_ids)
        lanes.append(Lane(
            lane_id=x.lanelet_id,
            centerline=_centerline(x.left, x.right),
            left=x.left,
            right=x.right,
            successors=[ids[j] for j in successors[i]],
            predecessors=[ids[j] for j in predecessors[i]],
            left_neighbour=ids[left_n] if left_n is not None and left_n != i else None,
            right_neighbour=ids[right_n] if right_n is not None and right_n != i else None,
        ))
    return lanes


def read_lanelet2(path: Path | str, projection: Projection) -> Lanelet2Map:
    """Read a Lanelet2 OSM file; MapError naming the file and the element (relation, way, node) when unusable."""
    path = Path(path)
    source = str(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise MapError(f"{source}: not a readable XML file ({exc})") from None
    nodes = _read_nodes(root, source)
    row_of = {node_id: k for k, node_id in enumerate(nodes.ids)}
    ways = {w.get("id"): tuple(nd.get("ref") for nd in w.iter("nd")) for w in root.iter("way")}

    picked, not_for_vehicles = [], []
    for relation in root.iter("relation"):
        tags = _tags(relation)
        if tags.get("type") != "lanelet":
            continue
        lanelet_id = str(relation.get("id"))
        if not is_for_vehicles(tags):
            not_for_vehicles.append(lanelet_id)
            continue
        where = f"{source}: lanelet relation {lanelet_id}"
        bounds = []
        for role in ("left", "right"):
            way_id = _bound_ref(relation, role, where)
            if way_id not in ways:
                raise MapError(f"{where}: its {role} way {way_id} is not in the file")
            missing = [n for n in ways[way_id] if n not in row_of]
            if missing:
                raise MapError(f"{where}: {role} way {way_id} refers to node {missing[0]}, which is not in the file")
            bounds.append(ways[way_id])
        picked.append((lanelet_id, bounds[0], bounds[1], tags.get("one_way", "yes") in TWO_WAY_VALUES))
    if not picked:
        raise MapError(f"{source}: no vehicle lanelets (relations type=lanelet) in the file"
                       + (f"; {len(not_for_vehicles)} for other participants only" if not_for_vehicles else ""))

    rows = np.array(sorted({row_of[n] for _, left, right, _ in picked for n in left + right}), dtype=np.int64)
    xy = np.empty((len(nodes.ids), 2))
    xy[rows] = projection.project(nodes, rows)
    lanelets, degenerate = [], []
    for lanelet_id, left_ids, right_ids, two_way in picked:
        left = xy[[row_of[n] for n in left_ids]].reshape(-1, 2)
        right = xy[[row_of[n] for n in right_ids]].reshape(-1, 2)
        if _distinct_count(left) < 2 or _distinct_count(right) < 2:
            log.warning("%s: lanelet %s skipped: a bound has fewer than 2 distinct points", source, lanelet_id)
            degenerate.append(lanelet_id)
            continue
        lanelets.append(_Lanelet(lanelet_id, *_aligned(left_ids, right_ids, left, right), two_way))
    if not lanelets:
        raise MapError(f"{source}: every vehicle lanelet has a degenerate bound ({', '.join(degenerate)})")
    if degenerate:
        log.warning("%s: %d lanelet(s) with a degenerate bound skipped", source, len(degenerate))
    polygons = [np.concatenate([x.left, x.right[::-1]]) for x in lanelets]
    name = path.parent.name if path.stem == "lanelet2_map" else path.stem  # Autoware: <map folder>/lanelet2_map.osm
    lane_map = LaneMap(_lanes(_with_reverses(lanelets)), name=name, drivable_polygons=polygons)
    return Lanelet2Map(lane_map, tuple(not_for_vehicles), tuple(degenerate))


def load_lanelet2_map(path: Path | str, projection: Projection) -> LaneMap:
    """The LaneMap of a Lanelet2 OSM file (see the module docstring for the rules); MapError when unusable."""
    return read_lanelet2(path, projection).lane_map
