"""Shared fixtures: the real NGSIM data in ../shared, read in place (never copied into the repository)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NGSIM = REPO.parent / "shared" / "data" / "commonroad-ngsim"
INTERACTION = REPO.parent / "shared" / "data" / "interaction"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--model",
        type=Path,
        default=None,
        help="ONNX model that tests/export validates (default: export/lane_attention.onnx when present, "
        "else a model exported from a tiny checkpoint in the test)",
    )


def _shared_data(path: Path, what: str) -> Path:
    """The folder of ../shared data; a failure in CI when it is missing, a skip elsewhere."""
    if not path.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"CI must have the shared {what} data at {path}")
        pytest.skip(f"the shared {what} data is not at {path}")
    return path


@pytest.fixture(scope="session")
def ngsim_dir() -> Path:
    return _shared_data(NGSIM, "NGSIM")


@pytest.fixture(scope="session")
def interaction_dir() -> Path:
    return _shared_data(INTERACTION, "INTERACTION")


@pytest.fixture(scope="session")
def lankershim_scene(ngsim_dir):
    from edge_pred.data.commonroad import load_commonroad

    return load_commonroad(ngsim_dir / "Lankershim" / "USA_Lanker-2_10_T-1.xml")
