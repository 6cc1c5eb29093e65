"""The network's inference contract on real NGSIM features: shapes, masking, no NaN, ONNX-ready outputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from edge_pred.contract import PRED_STEPS
from edge_pred.model.batch import model_tensors
from edge_pred.model.lane_attention import DECODERS, VARIANTS, LaneAttention, LaneAttentionConfig, speed_anchors


def _model(variant: str, decoder: str = "lstm") -> LaneAttention:
    torch.manual_seed(0)
    return LaneAttention(LaneAttentionConfig.for_variant(variant, hidden=16, decoder=decoder)).eval()


def _run(model: LaneAttention, inputs: dict[str, np.ndarray]):
    with torch.no_grad():
        return [t.numpy() for t in model(**{k: torch.from_numpy(v) for k, v in inputs.items()})]


@pytest.mark.parametrize("decoder", DECODERS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_outputs_follow_the_onnx_contract_for_many_agents_and_lanes(variant, decoder, busy_frame):
    feats = busy_frame.features
    model = _model(variant, decoder)
    mu, sigma, prob, lane_index, lane_prob = _run(model, feats.model_inputs())
    count, width = feats.lane_mask.shape
    assert count > 10 and width > 1
    hyps = model.config.speed_hypotheses * (width if model.config.uses_lanes else 1)
    assert mu.shape == (count, hyps, PRED_STEPS, 2) and sigma.shape == (count, hyps, PRED_STEPS, 3)
    assert prob.shape == (count, hyps) and lane_index.shape == (count, hyps) and lane_index.dtype == np.int64
    assert lane_prob.shape == (count, width)
    np.testing.assert_allclose(prob.sum(axis=1), 1.0, atol=1e-5)
    assert (sigma[..., :2] > 0).all() and (np.abs(sigma[..., 2]) < 1).all()
    if model.config.uses_lanes:
        # prob 0 exactly on padded lanes, lane_index names the lane slot of each hypothesis
        expanded_mask = np.repeat(feats.lane_mask, model.config.speed_hypotheses, axis=1)
        has_lane = feats.lane_mask.any(axis=1)
        assert (prob[has_lane][~expanded_mask[has_lane]] == 0).all()
        np.testing.assert_allclose(lane_prob[has_lane].sum(axis=1), 1.0, atol=1e-5)
        assert (lane_index[expanded_mask] >= 0).all() and (lane_index[~expanded_mask] == -1).all()
    else:
        assert (lane_index == -1).all()


@pytest.mark.parametrize("variant", ["lstm-posvel", "full", "full-speed"])
def test_a_single_agent_with_a_single_lane(variant, busy_frame):
    agent = int(np.flatnonzero(busy_frame.features.lane_mask[:, 0])[0])
    inputs = {k: v[agent : agent + 1] for k, v in busy_frame.features.model_inputs().items()}
    inputs["lanes"], inputs["lane_mask"] = inputs["lanes"][:, :1], inputs["lane_mask"][:, :1]
    inputs["nbr_idx"] = np.zeros_like(inputs["nbr_idx"])  # its only possible neighbour is itself, masked
    inputs["nbr_mask"] = np.zeros_like(inputs["nbr_mask"])
    mu, sigma, prob, lane_index, lane_prob = _run(_model(variant), inputs)
    assert np.isfinite(mu).all() and np.isfinite(sigma).all()
    np.testing.assert_allclose(prob.sum(), 1.0, atol=1e-6)
    if variant != "lstm-posvel":
        assert lane_prob.tolist() == [[1.0]] and (lane_index == 0).all()


def _padded(inputs: dict[str, np.ndarray], extra_lanes: int, extra_nbrs: int, extra_agents: int, seed: int = 1):
    """The same agents with padding appended: masked-out lanes and neighbours with garbage values, and extra
    agents that nobody has as a neighbour."""
    rng = np.random.default_rng(seed)
    out = dict(inputs)
    count = inputs["hist_len"].shape[0]
    out["lanes"] = np.concatenate([inputs["lanes"], rng.normal(0, 30, (count, extra_lanes) + inputs["lanes"].shape[2:]).astype(np.float32)], 1)
    out["lane_mask"] = np.concatenate([inputs["lane_mask"], np.zeros((count, extra_lanes), bool)], 1)
    out["nbr_idx"] = np.concatenate([inputs["nbr_idx"], rng.integers(0, count, (count, extra_nbrs))], 1)
    out["nbr_rel"] = np.concatenate([inputs["nbr_rel"], rng.normal(0, 30, (count, extra_nbrs, 4)).astype(np.float32)], 1)
    out["nbr_mask"] = np.concatenate([inputs["nbr_mask"], np.zeros((count, extra_nbrs), bool)], 1)
    for name, arr in list(out.items()):
        if name == "hist_len":
            extra = np.full(extra_agents, 20, dtype=np.int64)
        elif name == "nbr_idx":
            extra = np.zeros((extra_agents,) + arr.shape[1:], dtype=np.int64)
        else:
            extra = rng.normal(0, 10, (extra_agents,) + arr.shape[1:]).astype(arr.dtype) if arr.dtype != bool else np.ones((extra_agents,) + arr.shape[1:], bool)
        out[name] = np.concatenate([arr, extra])
    return out


@pytest.mark.parametrize(
    ("variant", "decoder"), [("lstm-vel", "lstm"), ("lane", "lstm"), ("full", "lstm"), ("full-speed", "lstm"), ("full-speed", "mlp")]
)
def test_padding_never_changes_a_prediction(variant, decoder, busy_frame):
    inputs = busy_frame.features.model_inputs()
    count, width = inputs["lane_mask"].shape
    model = _model(variant, decoder)
    plain = _run(model, inputs)
    padded = _run(model, _padded(inputs, extra_lanes=3, extra_nbrs=5, extra_agents=4))
    hyps = plain[0].shape[1]
    speeds = model.config.speed_hypotheses
    for name, a, b in zip(("mu", "sigma", "prob", "lane_index"), plain[:4], padded[:4]):
        if model.config.uses_lanes:  # hypotheses are lane-major: the first width * S are the original lanes
            b = b[:count, : width * speeds]
        else:
            b = b[:count, :hyps]
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4, err_msg=name)
    np.testing.assert_allclose(plain[4], padded[4][:count, :width], atol=1e-6)
    if model.config.uses_lanes:
        assert (padded[2][:count, width * speeds :] == 0).all()


def test_no_valid_lane_gives_lane_slot_zero_all_the_probability_and_no_nan(busy_frame):
    inputs = dict(busy_frame.features.model_inputs())
    mask = inputs["lane_mask"].copy()
    assert mask[:, 1].sum() >= 2
    first, second = np.flatnonzero(mask[:, 1])[:2]  # agents with two lanes or more
    mask[first] = False  # no lane at all
    mask[second, 1:] = False  # exactly one lane
    inputs["lane_mask"] = mask
    for variant in ("lane", "full", "full-speed"):
        mu, sigma, prob, lane_index, lane_prob = _run(_model(variant), inputs)
        assert np.isfinite(mu).all() and np.isfinite(sigma).all() and np.isfinite(prob).all()
        speeds = LaneAttentionConfig.for_variant(variant).speed_hypotheses
        np.testing.assert_allclose(prob[first, :speeds].sum(), 1.0, atol=1e-6)
        assert (prob[first, speeds:] == 0).all() and (lane_index[first] == -1).all() and (lane_prob[first] == 0).all()
        assert lane_prob[second, 0] == 1.0 and (lane_index[second, :speeds] == 0).all()


def test_model_tensors_take_every_model_input(busy_frame):
    tensors = model_tensors(busy_frame.features)
    assert tensors["hist_len"].dtype == torch.int64 and tensors["lane_mask"].dtype == torch.bool
    assert set(tensors) == set(busy_frame.features.model_inputs())


def test_decoding_the_two_most_probable_lanes_keeps_their_hypotheses_and_renormalises(busy_frame):
    inputs = dict(busy_frame.features.model_inputs())
    mask = inputs["lane_mask"].copy()
    mask[np.flatnonzero(mask.sum(axis=1) > 2)[0], 1:] = False  # one agent with a single lane
    inputs["lane_mask"] = mask
    model = _model("full-speed")
    every = _run(model, inputs)
    model.config.decode_lanes = 2
    top = _run(model, inputs)
    speeds = model.config.speed_hypotheses
    assert top[0].shape[1] == top[2].shape[1] == 2 * speeds
    np.testing.assert_allclose(top[4], every[4], atol=1e-6)  # lane probabilities over every lane, as before
    np.testing.assert_allclose(top[2].sum(axis=1), 1.0, atol=1e-5)
    counts = mask.sum(axis=1)
    assert counts.max() > 2 and (counts == 1).any() and (counts == 0).any()
    for agent in range(mask.shape[0]):
        real = [int(s) for s in np.argsort(-every[4][agent], kind="stable") if mask[agent, s]][:2]
        ranked = real or [0]  # an agent without lanes decodes its lane-free slot 0
        lane_mass = every[2][agent].reshape(-1, speeds).sum(axis=1)[ranked].sum()
        kept = top[3][agent, ::speeds]
        assert kept[: len(real)].tolist() == real and (kept[len(real) :] == -1).all()
        for block, slot in enumerate(ranked):
            mine, theirs = slice(block * speeds, (block + 1) * speeds), slice(slot * speeds, (slot + 1) * speeds)
            np.testing.assert_allclose(top[0][agent, mine], every[0][agent, theirs], atol=1e-5)
            np.testing.assert_allclose(top[1][agent, mine], every[1][agent, theirs], atol=1e-5)
            np.testing.assert_allclose(top[2][agent, mine], every[2][agent, theirs] / lane_mass, atol=1e-5)
        assert (top[2][agent, len(ranked) * speeds :] == 0).all()


def test_lane_encoder_encodes_only_real_lanes_and_gives_padding_zeros(busy_frame):
    torch.manual_seed(0)
    encoder = _model("full").lanes
    lanes = torch.from_numpy(busy_frame.features.lanes)
    mask = torch.from_numpy(busy_frame.features.lane_mask)
    with torch.no_grad():
        got = encoder(lanes, mask)
        every = encoder(lanes, torch.ones_like(mask))  # the same network on every slot, padding included
    assert (~mask).any() and mask.any()
    np.testing.assert_allclose(got[mask].numpy(), every[mask].numpy(), atol=1e-6)
    assert (got[~mask] == 0).all() and (every[~mask] != 0).any()


@pytest.mark.parametrize("decoder", DECODERS)
def test_an_untrained_decoder_starts_exactly_on_its_speed_anchors(decoder, busy_frame):
    inputs = busy_frame.features.model_inputs()
    model = _model("full-speed", decoder)
    mu = _run(model, inputs)[0]
    tensors = {k: torch.from_numpy(v) for k, v in inputs.items()}
    anchors = speed_anchors(tensors["hist_vel"], tensors["hist_len"], model.accelerations).numpy()
    speeds, lanes = model.config.speed_hypotheses, inputs["lane_mask"].shape[1]
    by_lane = mu.reshape(-1, lanes, speeds, PRED_STEPS, 2)  # hypotheses are lane-major
    np.testing.assert_array_equal(by_lane, np.broadcast_to(anchors[:, None], by_lane.shape))


def test_an_unknown_decoder_is_refused():
    with pytest.raises(ValueError, match="decoder"):
        LaneAttentionConfig(variant="full-speed", decoder="transformer")


def test_decode_lanes_must_not_be_negative():
    with pytest.raises(ValueError, match="decode_lanes"):
        LaneAttentionConfig(variant="full-speed", decode_lanes=-1)
