"""Data spec strings (`commonroad:PATH`, `av2:PATH`, `av1:PATH`, `synthetic:SEED`) to scenes.

Split rule (fixed, by file, never by track): a file belongs to `val` when crc32 of its file name modulo 5
equals 3, otherwise to `train`. On the shared NGSIM set that puts 8 of 46 files (3 Lankershim,
2 Peachtree, 3 US101) in `val`. Synthetic scenes split the same way on their index.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from edge_pred.scene import Scene, SceneError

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
    name: str
    load: Callable[[], Scene]


def in_split(name: str, split: str) -> bool:
    """The fixed split rule of this module's docstring."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}")
    is_val = zlib.crc32(name.encode()) % 5 == VAL_RESIDUE
    return split == "all" or (split == "val") == is_val


def _files(root: Path, pattern: str) -> list[Path]:
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"no such file or folder: {root}")
    return sorted(root.rglob(pattern))


def scene_sources(spec: str, split: str = "all", map_dir: str | None = None) -> list[SceneSource]:
    """The scenes a `--data` spec names, restricted to a split, not yet loaded."""
    kind, sep, arg = spec.partition(":")
    if not sep or not arg:
        raise ValueError(f"bad data spec {spec!r}; use commonroad:PATH, av2:PATH, av1:PATH or synthetic:SEED")
    if kind == "commonroad":
        from edge_pred.data.commonroad import load_commonroad

        files = _files(Path(arg), "*.xml")
        return [SceneSource(str(f), lambda f=f: load_commonroad(f)) for f in files if in_split(f.name, split)]
    if kind == "av2":
        from edge_pred.data.av2 import find_av2_scenarios, load_av2

        dirs = find_av2_scenarios(Path(arg))
        return [SceneSource(str(d), lambda d=d: load_av2(d)) for d in dirs if in_split(d.name, split)]
    if kind == "av1":
        from edge_pred.data.av1 import load_av1, load_av1_maps

        if map_dir is None:
            raise ValueError("av1 data needs --map-dir (the folder of Argoverse 1 vector map XML files)")
        maps = load_av1_maps(Path(map_dir))
        files = _files(Path(arg), "*.csv")
        return [SceneSource(str(f), lambda f=f: load_av1(f, maps)) for f in files if in_split(f.name, split)]
    if kind == "synthetic":
        from edge_pred.data.synthetic import generate_scene

        seed = int(arg)
        names = [f"synthetic-{seed}-{i}" for i in range(SYNTHETIC_SCENES)]
        return [
            SceneSource(n, lambda i=i: generate_scene(seed, i)) for i, n in enumerate(names) if in_split(n, split)
        ]
    raise ValueError(f"unknown data kind {kind!r} in {spec!r}; use commonroad, av2, av1 or synthetic")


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
