"""`runtime/serve.toml`: the serve configuration, every field typed, bounded and documented here.

Relative paths in the file are relative to the file's own folder, but for `[log] dir`, relative to the
working directory (so that the shipped config, inside an installed package, logs where serve is started);
paths given on the command line are relative to the working directory. `DEFAULT_CONFIG` is the shipped
serve.toml (`edge_pred.defaults`: the package's copy in a wheel, `runtime/serve.toml` in a checkout). Unknown sections or keys are errors (a typo never goes unnoticed).
`ConfigError` names the field and what is wrong with it.
Each `_field`'s doc (with its range) is also the field's comment in runtime/serve.toml and its row in the
README's table: tests/runtime/test_config_docs.py fails when they disagree.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from edge_pred.defaults import shipped_path
from edge_pred.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

if TYPE_CHECKING:
    from edge_pred.data.lanelet2 import Projection

DEFAULT_CONFIG = shipped_path("runtime/serve.toml")


def _field(default: Any, doc: str, low: float | None = None, high: float | None = None,
           choices: tuple[str, ...] | None = None, empty_ok: bool = False, from_cwd: bool = False) -> Any:
    """A documented field: numbers within [low, high], strings one of choices (when given) and non-empty
    unless empty_ok; a relative path relative to the working directory where from_cwd, else to the file's."""
    return field(default=default, metadata={"doc": doc, "low": low, "high": high, "choices": choices, "empty_ok": empty_ok,
                                            "from_cwd": from_cwd})


@dataclass(frozen=True)
class ModelConfig:
    path: Path = _field(Path("../export/lane_attention.onnx"), "ONNX model; the manifest.json beside it must match its sha256")
    threads: int = _field(1, "ONNX Runtime intra-op threads (inter-op is always 1)", 1, 64)


MAP_PROJECTIONS = ("utm", "mgrs", "local", "autoware")


@dataclass(frozen=True)
class MapConfig:
    path: Path = _field(Path("demo_map.json"), "lane map: CommonRoad XML, Argoverse 2 map JSON, edge_pred.LaneMap/1 JSON "
                        "or Lanelet2 .osm")
    projection: str = _field("utm", "Lanelet2 maps only: lat/lon to the map frame: utm (about origin_lat, origin_lon), "
                             "mgrs (Autoware's default), local (the nodes' local_x/local_y tags) or autoware (the map's "
                             "map_projector_info.yaml)", choices=MAP_PROJECTIONS)
    origin_lat: float = _field(0.0, "utm only: latitude of the map frame's origin, degrees (INTERACTION: 0)", -80.0, 84.0)
    origin_lon: float = _field(0.0, "utm only: longitude of the map frame's origin, degrees (INTERACTION: 0)", -180.0, 180.0)
    mgrs_grid: str = _field("", "mgrs only: the MGRS 100 km square, e.g. 54SVE; empty: the square "
                            "of the map's first node (its mgrs_code tag, else its lat/lon)", empty_ok=True)
    projector_info: str = _field("", "autoware only: Autoware's map_projector_info.yaml (MGRS, LocalCartesianUTM, "
                                 "TransverseMercator or Local; relative: to the map's folder); empty: the one beside the "
                                 "map file", empty_ok=True)

    def lanelet2_projection(self) -> Projection:
        """The projection these fields name (used for .osm maps); ConfigError naming the field when unusable."""
        from edge_pred.data.lanelet2 import projection_from_name
        from edge_pred.errors import MapError

        if self.projection not in MAP_PROJECTIONS:
            raise ConfigError(f"map.projection = {self.projection!r} is not one of {', '.join(MAP_PROJECTIONS)}")
        if self.mgrs_grid and self.projection != "mgrs":
            raise ConfigError(f"map.mgrs_grid = {self.mgrs_grid!r} is set but map.projection is {self.projection!r}, not 'mgrs'")
        if (self.origin_lat, self.origin_lon) != (0.0, 0.0) and self.projection != "utm":
            raise ConfigError(f"map.origin_lat/origin_lon are set but map.projection is {self.projection!r}, not 'utm'")
        if self.projector_info and self.projection != "autoware":
            raise ConfigError(f"map.projector_info is set but map.projection is {self.projection!r}, not 'autoware'")
        if self.projection == "autoware":
            from edge_pred.runtime.projector_info import FILE_NAME, read_projector_info

            info = Path(self.projector_info) if self.projector_info else Path(self.path).parent / FILE_NAME
            if not info.is_absolute():
                info = Path(self.path).parent / info
            try:
                return read_projector_info(info)
            except MapError as exc:
                raise ConfigError(f"map.projector_info: {exc}") from None
        params = {"utm": {"lat0": self.origin_lat, "lon0": self.origin_lon}, "mgrs": {"grid": self.mgrs_grid or None},
                  "local": {}}[self.projection]
        try:
            return projection_from_name(self.projection, **params)
        except MapError as exc:
            field_name = "mgrs_grid" if self.projection == "mgrs" else "origin_lat/origin_lon"
            raise ConfigError(f"map.{field_name}: {exc}") from None


@dataclass(frozen=True)
class TopicsConfig:
    perception: str = _field("edge_pred/perception/objects", "zenoh key the perception frames arrive on")
    prediction: str = _field("edge_pred/prediction/objects", "zenoh key the prediction frames are published on")
    diagnostics: str = _field("edge_pred/diagnostics", "zenoh key of the per-frame stage timings and counters")


INTERFACE_KINDS = ("edge_pred", "autoware")


@dataclass(frozen=True)
class InterfaceConfig:
    kind: str = _field("edge_pred", "how frames come and go: edge_pred (the JSON messages on [topics]) or autoware "
                       "(TrackedObjects in, PredictedObjects out, CDR over rmw_zenoh)", choices=INTERFACE_KINDS)
    domain_id: int = _field(0, "autoware: the ROS_DOMAIN_ID of its key expressions and liveliness tokens", 0, 232)
    tracked_objects: str = _field("/perception/object_recognition/tracking/objects",
                                  "autoware: the ROS 2 topic of the TrackedObjects taken in")
    predicted_objects: str = _field("/perception/object_recognition/objects",
                                    "autoware: the ROS 2 topic of the PredictedObjects published")
    node_name: str = _field("edge_pred", "autoware: the ROS 2 node name announced (ros2 node list)")
    namespace: str = _field("/", "autoware: the node's ROS 2 namespace")
    depth: int = _field(1, "autoware: the keep-last depth its endpoints announce (Autoware's prediction node: 1)", 1, 10000)


@dataclass(frozen=True)
class ZenohConfig:
    config: Path = _field(Path("zenoh.json5"), "zenoh session configuration (endpoints, scouting)")


@dataclass(frozen=True)
class BudgetConfig:
    budget_ms: float = _field(50.0, "receive-to-publish budget per frame, ms; a frame that would overrun it gets the fallback", 1.0, 10000.0)
    max_agents: int = _field(64, "objects per frame given to the model; the others get the fallback", 1, 4096)
    max_objects: int = _field(512, "objects accepted per frame; the others are rejected and counted", 1, 100000)
    max_frame_bytes: int = _field(4_000_000, "perception payloads over this many bytes are refused before parsing", 1024, 1 << 30)


@dataclass(frozen=True)
class TracksConfig:
    drop_after_s: float = _field(1.0, "seconds an object may go unseen before it is forgotten", 0.1, 60.0)


@dataclass(frozen=True)
class LogConfig:
    enabled: bool = _field(True, "write the MCAP audit log")
    dir: Path = _field(Path("logs"), "folder of the MCAP files (relative: to the working directory)", from_cwd=True)
    flush_s: float = _field(0.5, "seconds at most between two flushes of the open chunk to disk", 0.05, 10.0)
    rotate_mb: float = _field(512.0, "size in MB at which the current file is closed and a new one started", 1.0, 1.0e6)
    rotate_s: float = _field(3600.0, "age in seconds at which the current file is closed and a new one started", 1.0, 1.0e7)
    scene: bool = _field(True, "also write foxglove.SceneUpdate (/scene: boxes and predicted paths, /map: lanes)")
    queue: int = _field(256, "log records waiting for the writer process; beyond, records are dropped and counted", 1, 100000)


@dataclass(frozen=True)
class ServeConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    map: MapConfig = field(default_factory=MapConfig)
    topics: TopicsConfig = field(default_factory=TopicsConfig)
    interface: InterfaceConfig = field(default_factory=InterfaceConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    tracks: TracksConfig = field(default_factory=TracksConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def to_json(self) -> dict:
        """Plain JSON-able dict (paths as strings), for the log's metadata record."""
        return {name: {k: str(v) if isinstance(v, Path) else v for k, v in section.items()} for name, section in asdict(self).items()}


def _coerce(where: str, kind: type, value: Any, base: Path, empty_ok: bool = False) -> Any:
    if kind is Path:
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{where} must be a non-empty path string, got {value!r}")
        path = Path(value).expanduser()
        return path if path.is_absolute() else (base / path).resolve()
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if not isinstance(value, str) or not (value or empty_ok):
        raise ConfigError(f"{where} must be a {'' if empty_ok else 'non-empty '}string, got {value!r}")
    return value


_TYPES = {"Path": Path, "int": int, "float": float, "bool": bool, "str": str}


def _section(name: str, cls: type, table: Any, base: Path) -> Any:
    """One [section] of the file: known keys only, each coerced to its type; default paths resolved too."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{name}] must be a table")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ConfigError(f"[{name}] has unknown key(s) {', '.join(unknown)}; known: {', '.join(known)}")
    values = {}
    for key, spec in known.items():
        kind = _TYPES[spec.type] if isinstance(spec.type, str) else spec.type
        folder = Path.cwd() if spec.metadata["from_cwd"] else base
        if key in table:
            values[key] = _coerce(f"{name}.{key}", kind, table[key], folder, spec.metadata["empty_ok"])
        elif kind is Path:
            values[key] = (folder / spec.default).resolve()
    return cls(**values)


def check_bounds(config: ServeConfig) -> ServeConfig:
    """Every numeric field within its documented bounds, every string among its choices, and the [map]
    projection fields consistent (MapConfig.lanelet2_projection)."""
    for section_field in fields(config):
        section = getattr(config, section_field.name)
        for spec in fields(section):
            value, low, high = getattr(section, spec.name), spec.metadata["low"], spec.metadata["high"]
            if low is not None and not low <= value <= high:
                raise ConfigError(f"{section_field.name}.{spec.name} = {value} is outside [{low}, {high}]: {spec.metadata['doc']}")
            choices = spec.metadata["choices"]
            if choices is not None and value not in choices:
                raise ConfigError(f"{section_field.name}.{spec.name} = {value!r} is not one of {', '.join(choices)}: "
                                  f"{spec.metadata['doc']}")
    config.map.lanelet2_projection()
    return config


def load_config(path: str | Path = DEFAULT_CONFIG) -> ServeConfig:
    """Parse and validate a serve.toml; ConfigError on any problem."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"no config file {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from None
    sections = {f.name: f for f in fields(ServeConfig)}
    unknown = sorted(set(raw) - set(sections))
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {', '.join(unknown)}; known: {', '.join(sections)}")
    base = path.resolve().parent
    values = {}
    for name, spec in sections.items():
        cls = spec.default_factory().__class__
        values[name] = _section(name, cls, raw.get(name, {}), base)
    return check_bounds(ServeConfig(**values))


def with_overrides(config: ServeConfig, **overrides: Any) -> ServeConfig:
    """Command-line overrides (None = keep): model, map, log_dir, zenoh_config, budget_ms, max_agents."""
    where = {
        "model": ("model", "path"), "map": ("map", "path"), "log_dir": ("log", "dir"),
        "zenoh_config": ("zenoh", "config"), "budget_ms": ("budget", "budget_ms"), "max_agents": ("budget", "max_agents"),
    }
    for key, value in overrides.items():
        if value is None:
            continue
        section_name, name = where[key]
        if isinstance(value, Path) or key in ("model", "map", "log_dir", "zenoh_config"):
            value = Path(value).expanduser().resolve()
        config = replace(config, **{section_name: replace(getattr(config, section_name), **{name: value})})
    return check_bounds(config)


def config_from_json(raw: dict) -> ServeConfig:
    """The inverse of ServeConfig.to_json (a log's metadata record back to a config)."""
    sections = {}
    for section_field in fields(ServeConfig):
        cls = section_field.default_factory().__class__
        values = {}
        for spec in fields(cls):
            if spec.name in raw.get(section_field.name, {}):
                kind = _TYPES[spec.type] if isinstance(spec.type, str) else spec.type
                value = raw[section_field.name][spec.name]
                values[spec.name] = Path(value) if kind is Path else value
        sections[section_field.name] = cls(**values)
    return check_bounds(ServeConfig(**sections))
