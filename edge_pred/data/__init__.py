"""Data spec strings (`commonroad:PATH`, `av2:PATH`, `av1:PATH`, `interaction:PATH`, `synthetic:SEED`, several
joined by `+`) to scenes.

Split rule (fixed, by file, never by track): a file belongs to `val` when crc32 of its file name modulo 5
equals 3, otherwise to `train`. On the shared NGSIM set that puts 8 of 46 files (3 Lankershim,
2 Peachtree, 3 US101) in `val`. Synthetic scenes split the same way on their index. INTERACTION
recordings follow the dataset's official validation list instead (`edge_pred.data.interaction.OFFICIAL_VAL`:
13 of the 58 shared files).

Locations: every source has one (an INTERACTION location folder such as `DR_USA_Roundabout_FT`, the folder
of a CommonRoad file such as `Lankershim`, `synthetic`, or the data kind). `exclude` drops whole locations
(training with `--holdout-location`), `only` keeps just them (evaluation on a held-out location); the split
rule then applies to the files that remain.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from edge_pred.errors import SceneError
from edge_pred.scene import Scene

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "all")
VAL_RESIDUE = 3
SYNTHETIC_SCENES = 40


@dataclass
class LoadReport:
    """What loading skipped, and why: nothing is dropped silently."""

    loaded: int = 0
    skipped: list[str] = field(default_factory=list)

    def skip(self, reason: str) -> None:
        log.warning("skipped: %s", reason)
        self.skipped.append(reason)


@dataclass
class SceneSource:
    """A scene not yet loaded: its file (or generated scene) name, how to load it, its location, and whether
    the split rule puts it in `val`."""

    name: str
    load: Callable[[], Scene]
    location: str = ""
    is_val: bool = False


def is_val_name(name: str) -> bool:
    """The fixed crc32 split rule of this module's docstring, on a file or scene name."""
    return zlib.crc32(name.encode()) % 5 == VAL_RESIDUE


def _files(root: Path, pattern: str) -> list[Path]:
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"no such file or folder: {root}")
    return sorted(root.rglob(pattern))


def scene_sources(
    spec: str,
    split: str = "all",
    map_dir: str | None = None,
    exclude: tuple[str, ...] = (),
    only: tuple[str, ...] = (),
) -> list[SceneSource]:
    """The scenes a `--data` spec names (parts joined by `+`), restricted to a split and to locations (see the
    module docstring), not yet loaded. A location named in `exclude` or `only` that no source has is an error."""
    sources = [s for part in spec.split("+") for s in _part_sources(part, map_dir)]
    known = {s.location for s in sources}
    unknown = [name for name in (*exclude, *only) if name not in known]
    if unknown:
        raise ValueError(f"no location {', '.join(unknown)} in {spec!r}; its locations: {', '.join(sorted(known))}")
    kept = [s for s in sources if s.location not in exclude and (not only or s.location in only)]
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}")
    return [s for s in kept if split == "all" or (split == "val") == s.is_val]


def _part_sources(spec: str, map_dir: str | None) -> list[SceneSource]:
    """Every scene of one `kind:arg` spec, with its location."""
    kind, sep, arg = spec.partition(":")
    if not sep or not arg:
        raise ValueError(
            f"bad data spec {spec!r}; use commonroad:PATH, av2:PATH, av1:PATH, interaction:PATH or synthetic:SEED"
        )
    if kind == "commonroad":
        from edge_pred.data.commonroad import load_commonroad

        files = _files(Path(arg), "*.xml")
        return [SceneSource(str(f), lambda f=f: load_commonroad(f), f.parent.name, is_val_name(f.name)) for f in files]
    if kind == "av2":
        from edge_pred.data.av2 import find_av2_scenarios, load_av2

        dirs = find_av2_scenarios(Path(arg))
        return [SceneSource(str(d), lambda d=d: load_av2(d), "av2", is_val_name(d.name)) for d in dirs]
    if kind == "av1":
        from edge_pred.data.av1 import load_av1, load_av1_maps

        if map_dir is None:
            raise ValueError("av1 data needs --map-dir (the folder of Argoverse 1 vector map XML files)")
        maps = load_av1_maps(Path(map_dir))
        files = _files(Path(arg), "*.csv")
        return [SceneSource(str(f), lambda f=f: load_av1(f, maps), "av1", is_val_name(f.name)) for f in files]
    if kind == "interaction":
        from edge_pred.data.interaction import find_recordings, is_official_val, load_interaction, location_of

        files = find_recordings(Path(arg))
        return [SceneSource(str(f), lambda f=f: load_interaction(f), location_of(f), is_official_val(f)) for f in files]
    if kind == "synthetic":
        from edge_pred.data.synthetic import generate_scene

        seed = int(arg)
        names = [f"synthetic-{seed}-{i}" for i in range(SYNTHETIC_SCENES)]
        return [
            SceneSource(n, lambda i=i: generate_scene(seed, i), "synthetic", is_val_name(n)) for i, n in enumerate(names)
        ]
    raise ValueError(f"unknown data kind {kind!r} in {spec!r}; use commonroad, av2, av1, interaction or synthetic")


def load_scenes(sources: list[SceneSource], report: LoadReport) -> Iterator[Scene]:
    """Load each source; a file that cannot be read is counted and logged in `report`, never fatal."""
    for source in sources:
        try:
            scene = source.load()
        except (SceneError, OSError, ValueError) as exc:
            report.skip(str(exc) if source.name in str(exc) else f"{source.name}: {exc}")
            continue
        report.loaded += 1
        yield scene
