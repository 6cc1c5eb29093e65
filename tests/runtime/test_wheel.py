"""The wheel serves without the repository: built, installed without extras into a fresh virtual environment
(no torch there), then `serve`, `sim` and `replay` run from another folder on the defaults it carries
(serve.toml, the demo map, the embedded model and its manifest: `edge_pred.defaults`)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.runtime.conftest import serve_process, stop_serve

REPO = Path(__file__).resolve().parents[2]
STEPS = 40


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """(the wheel, the bin folder of a fresh venv with the wheel installed, no extras, at constraints.txt)."""
    folder = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(folder / "dist"), str(REPO)],
                   check=True, timeout=600, capture_output=True)
    wheel = next((folder / "dist").glob("edge_pred-*.whl"))
    # pip from this environment installs into the new one (`--python`, pip >= 22.3): the venv needs no pip of
    # its own; --no-compile leaves the bytecode to the first import (half of pip's time here)
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(folder / "venv")], check=True, timeout=300)
    bin_dir = folder / "venv" / "bin"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(bin_dir / "python"), "install", "-q", "--no-compile",
                    "-c", str(REPO / "constraints.txt"), str(wheel)], check=True, timeout=1500, capture_output=True)
    package = folder / "venv" / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages" / "edge_pred"
    seed_numba_cache(REPO / "edge_pred", package)
    return wheel, bin_dir


def seed_numba_cache(source: Path, installed: Path) -> None:
    """Copy the repository's numba cache (what earlier tests compiled) beside the installed package's same
    sources, their modification times aligned, so that the wheel's kernels load instead of compiling again
    (about half this file's time). numba keys its index on the source's (mtime, size) and the function's
    bytecode, not on its path: a file whose entry is missing or stale is simply compiled, as on a first start."""
    for cached in source.rglob("__pycache__/*.nb[ic]"):
        module = cached.parent.parent / f"{cached.name.split('.')[0]}.py"
        twin = installed / module.relative_to(source)
        if twin.exists() and twin.read_bytes() == module.read_bytes():
            (twin.parent / "__pycache__").mkdir(exist_ok=True)
            shutil.copy2(cached, twin.parent / "__pycache__" / cached.name)
            stat = module.stat()
            os.utime(twin, ns=(stat.st_atime_ns, stat.st_mtime_ns))


def test_the_wheel_carries_the_shipped_defaults_as_they_are_in_the_repository(installed):
    wheel, _ = installed
    with zipfile.ZipFile(wheel) as archive:
        for relative in ("runtime/serve.toml", "runtime/zenoh.json5", "runtime/demo_map.json", "export/lane_attention.onnx",
                         "export/manifest.json"):
            assert archive.read(f"edge_pred/shipped/{relative}") == (REPO / relative).read_bytes(), relative


def test_the_vehicle_install_has_no_torch(installed):
    _, bin_dir = installed
    probe = subprocess.run([str(bin_dir / "python"), "-c", "import importlib.util; print(importlib.util.find_spec('torch'))"],
                           capture_output=True, text=True, check=True, timeout=60)
    assert probe.stdout.strip() == "None"


def test_serve_sim_and_replay_run_from_another_folder_on_the_packaged_defaults(installed, tmp_path, loopback_zenoh):
    _, bin_dir = installed
    zenoh_config, _ = loopback_zenoh
    edge_pred = str(bin_dir / "edge-pred")
    with serve_process([edge_pred, "serve", "--zenoh-config", str(zenoh_config), "--budget-ms", "1000", "--duration", "300"],
                       cwd=tmp_path) as serve:
        sim = subprocess.run([edge_pred, "sim", "--zenoh-config", str(zenoh_config), "--steps", str(STEPS), "--wait-s", "240"],
                             cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert sim.returncode == 0, sim.stderr
        output = stop_serve(serve)
    assert serve.returncode == 0, output
    assert str(bin_dir.parent) in output  # the model and map it served with are the package's
    logs = sorted((tmp_path / "logs").glob("serve-*.mcap"))  # [log] dir: relative to where serve started
    assert logs, output
    replay = subprocess.run([edge_pred, "replay", *map(str, logs), "--json", "replay.json"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0, replay.stderr
    report = json.loads((tmp_path / "replay.json").read_text())
    assert report["recorded"] > STEPS // 2 and report["matched"] == report["recorded"]
