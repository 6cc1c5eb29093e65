"""Where the shipped defaults are read from: serve's configs, zenoh configs, the demo map (`runtime/`) and
the embedded model with its manifest (`export/`).

An installed wheel carries them as package data, `edge_pred/shipped/runtime/` and `edge_pred/shipped/export/`
(copied from the repository's folders by setup.py's build step, so the wheel holds whatever `export/` holds
when it is built), read with importlib.resources; a checkout (or an editable install) reads the
repository's own `runtime/` and `export/`.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def shipped_path(relative: str) -> Path:
    """`runtime/NAME` or `export/NAME` of the shipped defaults: the package's copy where there is one."""
    packaged = files("edge_pred").joinpath("shipped", relative)
    return Path(str(packaged)) if packaged.is_file() else REPO_ROOT / relative
