"""Lanelet2 OSM maps: the real INTERACTION and Autoware files in ../shared, and small files written here."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import shapely

from edge_pred.data.lanelet2 import (
    LocalProjection,
    MgrsProjection,
    OsmNodes,
    UtmProjection,
    load_lanelet2_map,
    mgrs_grid_of,
    mgrs_square_origin,
    projection_from_name,
    read_lanelet2,
)
from edge_pred.errors import MapError

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"
INTERACTION = SHARED / "interaction"
AUTOWARE = SHARED / "maps-autoware"
SIMPLE_CROSS = AUTOWARE / "simple_cross" / "lanelet2_map.osm"
KASHIWANOHA = AUTOWARE / "kashiwanoha" / "lanelet2_map.osm"

# location: vehicle lanelets in the file (all of them: every lanelet there is subtype road, one way)
INTERACTION_LANES = {
    "DR_USA_Intersection_EP0": 59,
    "DR_USA_Intersection_EP1": 76,
    "DR_USA_Intersection_GL": 90,
    "DR_USA_Intersection_MA": 66,
    "DR_USA_Roundabout_EP": 59,
    "DR_USA_Roundabout_FT": 48,
}
EXAMPLE = "lanelet2_mapping_example"  # Lanelet2's own example map of Karlsruhe, origin 49 N, 8.4 E


@pytest.fixture(scope="module")
def shared() -> Path:
    if not (INTERACTION / "maps").is_dir() or not AUTOWARE.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"CI must have the shared Lanelet2 maps under {SHARED}")
        pytest.skip(f"the shared Lanelet2 maps are not under {SHARED}")
    return SHARED


def interaction_map(location: str):
    projection = UtmProjection(49.0, 8.4) if location == EXAMPLE else UtmProjection(0.0, 0.0)
    return load_lanelet2_map(INTERACTION / "maps" / f"{location}.osm", projection)


def first_track_rows(location: str, columns: tuple[int, ...] = (4, 5)) -> np.ndarray:
    """Columns of vehicle_tracks_000.csv (x, y by default; 6, 7, 8 are vx, vy, psi_rad)."""
    path = INTERACTION / "tracks" / location / "vehicle_tracks_000.csv"
    return np.loadtxt(path, delimiter=",", skiprows=1, usecols=columns, ndmin=2)


@pytest.mark.parametrize("location", sorted(INTERACTION_LANES))
def test_every_interaction_map_loads_its_lanelets_with_successors_and_symmetric_topology(shared, location):
    lane_map = interaction_map(location)
    assert len(lane_map) == INTERACTION_LANES[location]
    lanes = lane_map.lanes.values()
    assert sum(bool(lane.successors) for lane in lanes) / len(lane_map) > 0.8
    assert sum(bool(lane.predecessors) for lane in lanes) / len(lane_map) > 0.8
    for lane in lanes:
        assert all(lane.lane_id in lane_map.lanes[s].predecessors for s in lane.successors)
        if lane.left_neighbour:
            assert lane_map.lanes[lane.left_neighbour].right_neighbour == lane.lane_id
        # a successor starts where its predecessor ends
        for s in lane.successors:
            assert np.hypot(*(lane_map.lanes[s].left[0] - lane.left[-1])) < 1e-3


def test_the_lanelet2_example_map_keeps_vehicle_lanelets_and_adds_reverse_lanes_for_two_way_ones(shared):
    result = read_lanelet2(INTERACTION / "maps" / f"{EXAMPLE}.osm", UtmProjection(49.0, 8.4))
    lane_map = result.lane_map
    # 371 lanelets: 26 for other participants (14 bicycle_lane, 8 crosswalk, 2 walkway, 2 rail);
    # 345 for vehicles, 77 of them one_way=no, which give 77 "-rev" lanes
    assert len(result.not_for_vehicles) == 26 and result.degenerate == ()
    assert len(lane_map) == 345 + 77
    reverse = [lane_id for lane_id in lane_map.lanes if lane_id.endswith("-rev")]
    assert len(reverse) == 77
    for lane_id in reverse[:10]:
        forward, backward = lane_map.lanes[lane_id[: -len("-rev")]], lane_map.lanes[lane_id]
        np.testing.assert_allclose(backward.centerline, forward.centerline[::-1], atol=1e-9)
        np.testing.assert_array_equal(backward.left, forward.right[::-1])


@pytest.mark.parametrize("location", sorted(INTERACTION_LANES) + [EXAMPLE])
def test_centerlines_lie_between_their_bounds(shared, location):
    lane_map = interaction_map(location)
    imbalance = []
    for lane in lane_map.lanes.values():
        polygon = shapely.Polygon(np.concatenate([lane.left, lane.right[::-1]])).buffer(0.01)
        points = shapely.points(lane.centerline)
        assert shapely.contains(polygon, points).all(), lane.lane_id
        to_left = shapely.distance(shapely.LineString(lane.left), points)
        to_right = shapely.distance(shapely.LineString(lane.right), points)
        width = to_left + to_right
        wide = width > 0.5  # not where two bounds meet
        imbalance.extend(np.abs(to_left - to_right)[wide] / width[wide])
    assert np.median(imbalance) < 0.05  # halfway between the bounds, up to how curves are resampled


@pytest.mark.parametrize("location", sorted(INTERACTION_LANES))
def test_utm_about_lat0_lon0_puts_the_recorded_tracks_inside_the_drivable_area(shared, location):
    lane_map = interaction_map(location)
    xy = first_track_rows(location)
    assert len(xy) > 10_000
    assert lane_map.inside_drivable_area(xy).mean() > 0.95  # 0.977 (GL) .. 0.9999 (EP0) measured


@pytest.mark.parametrize("location", ["DR_USA_Intersection_EP0", "DR_USA_Intersection_EP1", "DR_USA_Roundabout_EP"])
def test_lane_directions_follow_the_recorded_traffic(shared, location):
    """The bounds' alignment (left bound on the left) gives the driving direction: moving cars head along a
    lane that holds them (measured 0.977-0.990; keeping the left way's stored direction gives 0.63-0.72)."""
    lane_map = interaction_map(location)
    rows = first_track_rows(location, (4, 5, 6, 7, 8))
    rows = rows[np.hypot(rows[:, 2], rows[:, 3]) > 2.0][::20]
    ids = list(lane_map.lanes)
    polygons = [shapely.Polygon(np.concatenate([lane_map.lanes[i].left, lane_map.lanes[i].right[::-1]])) for i in ids]
    tree = shapely.STRtree(polygons)
    along = held = 0
    for x, y, _, _, psi in rows:
        lanes = tree.query(shapely.Point(x, y), predicate="within")
        if len(lanes) == 0:
            continue
        held += 1
        for k in lanes:
            c = lane_map.lanes[ids[k]].centerline
            seg = int(np.argmin(np.hypot(c[:-1, 0] - x, c[:-1, 1] - y) + np.hypot(c[1:, 0] - x, c[1:, 1] - y)))
            heading = np.arctan2(*(c[seg + 1] - c[seg])[::-1])
            if np.cos(heading - psi) > 0.5:
                along += 1
                break
    assert held > 400 and along / held > 0.95


def test_mgrs_of_lat_lon_matches_autowares_local_x_local_y_on_simple_cross(shared):
    by_mgrs = load_lanelet2_map(SIMPLE_CROSS, MgrsProjection())  # grid 31NAA from the first node's mgrs_code
    by_tags = load_lanelet2_map(SIMPLE_CROSS, LocalProjection())
    assert by_mgrs.name == "simple_cross" and len(by_mgrs) == len(by_tags) == 8
    assert set(by_mgrs.lanes) == set(by_tags.lanes)
    for lane_id, lane in by_mgrs.lanes.items():
        other = by_tags.lanes[lane_id]
        assert np.abs(lane.left - other.left).max() < 0.05 and np.abs(lane.right - other.right).max() < 0.05
        assert lane.successors == other.successors and lane.left_neighbour == other.left_neighbour
    explicit = load_lanelet2_map(SIMPLE_CROSS, MgrsProjection("31naa"))
    lane = next(iter(explicit.lanes.values()))
    np.testing.assert_allclose(lane.centerline, by_tags.lanes[lane.lane_id].centerline, atol=0.05)
    assert 3600 < lane.centerline[0, 0] < 3900 and 73600 < lane.centerline[0, 1] < 73900  # tags' values


def test_kashiwanoha_loads_with_mgrs_in_its_grid_square_without_crosswalks(shared):
    result = read_lanelet2(KASHIWANOHA, MgrsProjection())
    lane_map = result.lane_map
    assert (lane_map.name, len(lane_map), len(result.not_for_vehicles)) == ("kashiwanoha", 77, 4)  # 4 crosswalks
    points = np.concatenate([lane.centerline for lane in lane_map.lanes.values()])
    assert (points > 0).all() and (points < 100_000).all()  # metres inside 54SVE, Autoware's frame
    assert sum(bool(lane.successors) for lane in lane_map.lanes.values()) > 60
    with pytest.raises(MapError, match="has no local_x/local_y tags"):
        load_lanelet2_map(KASHIWANOHA, LocalProjection())


@pytest.mark.parametrize(
    ("lat", "lon", "grid"),
    [(35.9035, 139.9334, "54SVE"), (-33.92, 18.42, "34HBH"), (49.0034, 8.4243, "32UMV"), (35.6812, 139.7671, "54SUE"), (0.6656, -0.5594, "30NYF")],
)
def test_mgrs_squares_hold_their_points(lat, lon, grid):
    assert mgrs_grid_of(lat, lon) == grid
    zone, south, easting, northing = mgrs_square_origin(grid)
    assert south == (lat < 0) and easting % 100_000 == 0 and northing % 100_000 == 0
    nodes = OsmNodes("point", ["1"], np.array([lat]), np.array([lon]), np.full((1, 2), np.nan), None)
    xy = MgrsProjection(grid).project(nodes, np.array([0]))
    assert ((0 <= xy) & (xy < 100_000)).all()


def test_projections_by_config_name():
    assert projection_from_name("utm", lat0=1.5, lon0=2.0) == UtmProjection(1.5, 2.0)
    assert projection_from_name("mgrs", grid="54sve") == MgrsProjection("54SVE")
    assert projection_from_name("mgrs") == MgrsProjection(None)
    assert projection_from_name("local") == LocalProjection()
    with pytest.raises(MapError, match="unknown map projection 'lambert'; known: utm, mgrs, local"):
        projection_from_name("lambert")
    with pytest.raises(MapError, match="not an MGRS 100 km square"):
        projection_from_name("mgrs", grid="54SIE")  # no I in MGRS
    with pytest.raises(MapError, match="outside UTM's range"):
        projection_from_name("utm", lat0=91.0)


# -- small files written here: x, y metres as local_x / local_y (and lat/lon so UTM reads them too)


def osm_text(points: dict[int, tuple[float, float]], ways: dict[int, list[int]],
             lanelets: list[tuple[int, int, int, dict[str, str]]], drop: str = "") -> str:
    """An OSM file: nodes at local x, y (lat/lon about 0, 0 too), ways of node ids, lanelets
    (id, left way, right way, extra tags). drop: an attribute or tag left out of every node."""
    lines = ['<?xml version="1.0"?>', '<osm version="0.6" generator="test">']
    for node_id, (x, y) in points.items():
        lat = "" if drop == "lat" else f' lat="{y / 110_574.0:.11f}"'
        lines.append(f'  <node id="{node_id}"{lat} lon="{x / 111_320.0:.11f}">')
        if drop != "local":
            lines.append(f'    <tag k="local_x" v="{x}"/><tag k="local_y" v="{y}"/>')
        lines.append("  </node>")
    for way_id, refs in ways.items():
        lines.append(f'  <way id="{way_id}">' + "".join(f'<nd ref="{r}"/>' for r in refs)
                     + '<tag k="type" v="line_thin"/></way>')
    for lanelet_id, left, right, tags in lanelets:
        lines.append(f'  <relation id="{lanelet_id}"><member type="way" ref="{left}" role="left"/>'
                     f'<member type="way" ref="{right}" role="right"/>'
                     + "".join(f'<tag k="{k}" v="{v}"/>' for k, v in {"type": "lanelet", "subtype": "road", **tags}.items())
                     + "</relation>")
    return "\n".join(lines + ["</osm>", ""])


def street() -> tuple[dict, dict, list]:
    """Eastbound 1 (y 0..3.5, x 0..20) -> 3 (x 20..40, its right way stored west to east reversed) -> 6
    (two-way, x 40..60); 2 (y 3.5..7) left of 1, sharing way 11; 4 westbound (y 7..10.5), its left way 21
    shared with 2 in the opposite direction; 5 a crosswalk."""
    points = {}
    for row, y in enumerate((0.0, 3.5, 7.0, 10.5)):
        for col, x in enumerate((0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0)):
            points[100 * (row + 1) + col] = (x, y)
    ways = {
        10: [100, 101, 102], 11: [200, 201, 202], 21: [300, 301, 302], 41: [402, 401, 400],
        12: [104, 103, 102], 13: [202, 203, 204],  # 12 stored east to west
        14: [104, 105, 106], 15: [204, 205, 206],
        50: [101, 201], 51: [102, 202],
    }
    lanelets = [
        (1, 11, 10, {}), (2, 21, 11, {}), (3, 13, 12, {}), (4, 21, 41, {}), (6, 15, 14, {"one_way": "no"}),
        (5, 51, 50, {"subtype": "crosswalk"}),
    ]
    return points, ways, lanelets


def write(tmp_path: Path, text: str, name: str = "street.osm") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_topology_orientation_and_reverse_lanes_of_a_small_street(tmp_path):
    result = read_lanelet2(write(tmp_path, osm_text(*street())), LocalProjection())
    lanes = result.lane_map.lanes
    assert result.not_for_vehicles == ("5",) and sorted(lanes) == ["1", "2", "3", "4", "6", "6-rev"]
    np.testing.assert_allclose(lanes["1"].centerline, [[0, 1.75], [10, 1.75], [20, 1.75]])
    np.testing.assert_allclose(lanes["3"].right, [[20, 0], [30, 0], [40, 0]])  # flipped into driving direction
    np.testing.assert_allclose(lanes["4"].centerline, [[20, 8.75], [10, 8.75], [0, 8.75]])  # drives west
    assert (lanes["1"].successors, lanes["3"].predecessors, lanes["3"].successors) == (["3"], ["1"], ["6"])
    assert lanes["6-rev"].successors == [] and lanes["6-rev"].predecessors == []
    np.testing.assert_allclose(lanes["6-rev"].centerline, [[60, 1.75], [50, 1.75], [40, 1.75]])
    assert (lanes["1"].left_neighbour, lanes["2"].right_neighbour) == ("2", "1")
    assert lanes["2"].left_neighbour is None and lanes["4"].left_neighbour is None  # oncoming, not a neighbour
    area = result.lane_map
    assert area.inside_drivable_area(np.array([[5.0, 1.0], [15.0, 9.0], [55.0, 2.0], [5.0, 12.0], [5.0, -1.0]])).tolist() \
        == [True, True, True, False, False]


def test_a_degenerate_bound_skips_its_lanelet_with_a_warning(tmp_path, caplog):
    points, ways, lanelets = street()
    ways[15] = [204, 204]  # lanelet 6's left bound: one point twice
    result = read_lanelet2(write(tmp_path, osm_text(points, ways, lanelets)), LocalProjection())
    assert result.degenerate == ("6",) and "6" not in result.lane_map.lanes and "3" in result.lane_map.lanes
    assert result.lane_map.lanes["3"].successors == []
    assert "lanelet 6 skipped" in caplog.text


def test_participant_vehicle_tags_override_the_subtype(tmp_path):
    points, ways, lanelets = street()
    lanelets = [(1, 11, 10, {"participant:vehicle": "no"}), (2, 21, 11, {"subtype": "walkway", "participant:vehicle:car": "yes"}),
                (3, 13, 12, {"subtype": "bicycle_lane"}), (4, 21, 41, {"subtype": "highway"})]
    result = read_lanelet2(write(tmp_path, osm_text(points, ways, lanelets)), LocalProjection())
    assert sorted(result.lane_map.lanes) == ["2", "4"] and result.not_for_vehicles == ("1", "3")


@pytest.mark.parametrize(
    ("edit", "projection", "message"),
    [
        (lambda p, w, l: "<osm><node id='1'", LocalProjection(), "street.osm: not a readable XML file"),
        (lambda p, w, l: osm_text(p, {k: v for k, v in w.items() if k != 12}, l), LocalProjection(),
         "lanelet relation 3: its right way 12 is not in the file"),
        (lambda p, w, l: osm_text(p, {**w, 13: [202, 999, 204]}, l), LocalProjection(),
         "lanelet relation 3: left way 13 refers to node 999, which is not in the file"),
        (lambda p, w, l: osm_text(p, w, l, drop="lat"), UtmProjection(), "node 100 has no lat"),
        (lambda p, w, l: osm_text(p, w, l, drop="local"), LocalProjection(), "node 100 has no local_x/local_y tags"),
        (lambda p, w, l: osm_text(p, w, []), LocalProjection(), "street.osm: no vehicle lanelets"),
        (lambda p, w, l: osm_text(p, w, [l[-1]]), LocalProjection(), "no vehicle lanelets (relations type=lanelet) "
         "in the file; 1 for other participants only"),
        (lambda p, w, l: osm_text(p, w, l).replace('ref="10" role="right"', 'ref="10" role="middle"'),
         LocalProjection(), "lanelet relation 1 needs exactly one 'right' way member, has 0"),
        (lambda p, w, l: osm_text(p, w, l).replace('local_x" v="0.0"', 'local_x" v="east"', 1), LocalProjection(),
         "node 100 has a bad coordinate"),
    ],
)
def test_a_malformed_file_is_a_map_error_naming_the_file_and_the_element(tmp_path, edit, projection, message):
    path = write(tmp_path, edit(*street()))
    with pytest.raises(MapError) as info:
        load_lanelet2_map(path, projection)
    assert message in str(info.value) and str(path) in str(info.value)
