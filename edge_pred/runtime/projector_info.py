"""Autoware's `map_projector_info.yaml` (the file beside `lanelet2_map.osm`) to a Lanelet2 map projection.

    projector_type: MGRS              # mgrs_grid: 54SUE (optional: the map's own square)
    projector_type: LocalCartesianUTM # map_origin: {latitude, longitude}: UTM metres about the origin
    projector_type: TransverseMercator # map_origin: a transverse Mercator about the origin's meridian
    projector_type: Local             # the nodes' local_x / local_y tags
    vertical_datum: WGS84             # read and ignored (serve is 2-D)

`LocalCartesian` (ENU about an origin, with altitudes) is not supported: a MapError says so.
TransverseMercator is Autoware's (lanelet2_extension's TransverseMercatorProjector: GeographicLib's UTM
scale 0.9996 about the origin's longitude, northing counted from the origin), here through pyproj.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge_pred.data.lanelet2 import LocalProjection, MgrsProjection, OsmNodes, Projection, UtmProjection, _check_lat_lon
from edge_pred.errors import MapError

FILE_NAME = "map_projector_info.yaml"
UTM_SCALE = 0.9996


@dataclass(frozen=True)
class TransverseMercatorProjection(Projection):
    """Metres of a transverse Mercator (WGS84, scale 0.9996) about (lat0, lon0), the origin at (0, 0)."""

    lat0: float
    lon0: float

    def __post_init__(self) -> None:
        _check_lat_lon(self.lat0, self.lon0, "transverse Mercator origin")

    def project(self, nodes: OsmNodes, rows: np.ndarray) -> np.ndarray:
        from pyproj import Transformer

        nodes.require(rows, nodes.lat, "lat")
        nodes.require(rows, nodes.lon, "lon")
        crs = f"+proj=tmerc +lat_0={self.lat0} +lon_0={self.lon0} +k={UTM_SCALE} +x_0=0 +y_0=0 +ellps=WGS84 +units=m"
        x, y = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(nodes.lon[rows], nodes.lat[rows])
        return np.stack([np.asarray(x), np.asarray(y)], axis=1)


def _origin(info: dict, path: Path, kind: str) -> tuple[float, float]:
    origin = info.get("map_origin")
    try:
        return float(origin["latitude"]), float(origin["longitude"])
    except (TypeError, KeyError, ValueError):
        raise MapError(f"{path}: projector_type {kind} needs map_origin with latitude and longitude") from None


def read_projector_info(path: str | Path) -> Projection:
    """The projection a map_projector_info.yaml names; MapError naming the file when it cannot be used."""
    from ruamel.yaml import YAML, YAMLError

    path = Path(path)
    try:
        info = YAML(typ="safe").load(path.read_text())
    except FileNotFoundError:
        raise MapError(f"no {FILE_NAME} at {path}") from None
    except (OSError, YAMLError) as exc:
        raise MapError(f"{path}: not a readable YAML file ({exc})") from None
    if not isinstance(info, dict) or "projector_type" not in info:
        raise MapError(f"{path}: no projector_type")
    kind = str(info["projector_type"])
    if kind == "MGRS":
        grid = info.get("mgrs_grid")
        return MgrsProjection(str(grid) if grid else None)
    if kind == "LocalCartesianUTM":
        return UtmProjection(*_origin(info, path, kind))
    if kind == "TransverseMercator":
        return TransverseMercatorProjection(*_origin(info, path, kind))
    if kind == "Local":
        return LocalProjection()
    raise MapError(f"{path}: projector_type {kind} is not supported (MGRS, LocalCartesianUTM, TransverseMercator, Local)")
