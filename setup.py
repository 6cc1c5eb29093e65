"""setuptools' build step beside pyproject.toml: the wheel carries serve's defaults as package data.

`build_py` copies the repository's `runtime/` files and the shipped model (`export/*.onnx`, `export/*.json`)
into `edge_pred/shipped/`, where `edge_pred.defaults.shipped_path` reads them; nothing is copied into the
source tree, so a checkout keeps reading `runtime/` and `export/` themselves.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
SHIPPED = {"runtime": ("*.toml", "*.json5", "*.json", "*.service"), "export": ("*.onnx", "*.json")}


class BuildWithDefaults(build_py):
    def run(self) -> None:
        super().run()
        for folder, patterns in SHIPPED.items():
            target = Path(self.build_lib) / "edge_pred" / "shipped" / folder
            target.mkdir(parents=True, exist_ok=True)
            for pattern in patterns:
                for source in sorted((ROOT / folder).glob(pattern)):
                    shutil.copyfile(source, target / source.name)


setup(cmdclass={"build_py": BuildWithDefaults})
