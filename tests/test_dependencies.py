"""What the runtime's results and the exported model depend on is pinned: constraints.txt (which `make` and CI
install with) lies within pyproject.toml's ranges (its dependencies and extras), and this environment runs
those exact versions."""

from __future__ import annotations

import sys
from importlib.metadata import version
from pathlib import Path

from packaging.requirements import Requirement

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
PINNED = {"numpy", "numba", "llvmlite", "orjson", "onnxruntime", "eclipse-zenoh", "onnx", "onnxscript"}


def constraints() -> list[Requirement]:
    lines = (REPO / "constraints.txt").read_text().splitlines()
    return [Requirement(line) for line in lines if line.strip() and not line.startswith("#")]


def declared() -> dict[str, Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    lines = project["dependencies"] + [line for extra in project["optional-dependencies"].values() for line in extra]
    return {r.name: r for r in map(Requirement, lines)}


def test_every_result_dependency_is_pinned_exactly_within_its_declared_range():
    pins = {r.name: r for r in constraints()}
    assert set(pins) == PINNED
    ranges = declared()
    for name, pin in pins.items():
        (spec,) = pin.specifier
        assert spec.operator == "==", name
        if name in ranges:  # llvmlite comes with numba
            assert "<" in str(ranges[name].specifier), f"{name} has no upper bound in pyproject.toml"
            assert ranges[name].specifier.contains(spec.version), f"{name} {spec.version} outside {ranges[name].specifier}"


def test_this_environment_runs_the_pinned_versions():
    for pin in constraints():
        if pin.marker is None or pin.marker.evaluate():
            assert version(pin.name) == next(iter(pin.specifier)).version, pin.name
