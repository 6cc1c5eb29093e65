"""Real NGSIM frames for the model tests, and a two-file NGSIM folder (one train, one val file) for training."""

from __future__ import annotations

import pytest

from edge_pred.data.windows import extract_frames

TINY_TRAIN = "Peachtree/USA_Peach-4_3_T-1.xml"  # the split rule puts it in train
TINY_VAL = "US101/USA_US101-1_1_T-1.xml"  # and this one in val


@pytest.fixture(scope="session")
def lankershim_frames(lankershim_scene):
    return list(extract_frames(lankershim_scene, stride=20))


@pytest.fixture(scope="session")
def busy_frame(lankershim_frames):
    """The frame with the most agents: many agents, several lanes each, real neighbours."""
    return max(lankershim_frames, key=lambda f: f.features.num_agents)


@pytest.fixture(scope="session")
def tiny_ngsim(ngsim_dir, tmp_path_factory):
    """A folder of links to two small real NGSIM files (nothing copied)."""
    root = tmp_path_factory.mktemp("tiny-ngsim")
    for rel in (TINY_TRAIN, TINY_VAL):
        (root / rel.split("/")[1]).symlink_to(ngsim_dir / rel)
    return root
