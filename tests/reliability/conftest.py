"""Reliability fixtures: the runtime suite's fixture model and loopback zenoh, the demo map, a pipeline factory,
and `interface`: a test that takes it runs once per interface of serve (edge_pred JSON, autoware CDR)."""

from __future__ import annotations

import sys

import pytest

from edge_pred.runtime.config import DEFAULT_CONFIG, load_config
from edge_pred.runtime.mapfile import load_map
from edge_pred.runtime.pipeline.budget import RecordedBudget
from edge_pred.runtime.pipeline.build import make_pipeline
from edge_pred.runtime.predictor import OnnxPredictor
from edge_pred.runtime.replay import CollectingSink
from tests.runtime.conftest import REPO, cv_model, free_port, loopback_zenoh, served_model, write_zenoh_config  # noqa: F401

SHIPPED = load_config(DEFAULT_CONFIG)
AUTOWARE = load_config(DEFAULT_CONFIG.parent / "serve-autoware.toml")
INTERFACES = {"edge_pred": SHIPPED, "autoware": AUTOWARE}


@pytest.fixture(scope="session")
def demo_map():
    return load_map(SHIPPED.map.path)


@pytest.fixture(scope="session")
def cv_predictor(cv_model):  # noqa: F811
    return OnnxPredictor(cv_model)


@pytest.fixture(scope="session", params=sorted(INTERFACES))
def interface(request) -> str:
    """The name of an interface of serve ([interface] kind): each test that takes it runs once per interface."""
    return request.param


@pytest.fixture(scope="session")
def new_pipeline(demo_map, cv_predictor):
    """A fresh pipeline (the shipped config of an interface, default edge_pred; demo map, fixture model, no
    budget overruns) per call."""
    return lambda kind="edge_pred": make_pipeline(INTERFACES[kind], demo_map, cv_predictor, RecordedBudget(set()), CollectingSink())


sys.path.insert(0, str(REPO / "tools"))  # the reliability tools' serve harness (tools/serve_harness.py)
