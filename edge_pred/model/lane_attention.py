"""LaneAttention (paper section "Proposed Algorithm"): trajectory, lane and interaction encoders, lane attention
and a Gaussian decoder: the paper's LSTM, or one MLP emitting every step (`LaneAttentionConfig.decoder`).

`LaneAttention.forward` is the inference path and is exactly the ONNX output contract: mu (A, H, 30, 2),
sigma (A, H, 30, 3), prob (A, H), lane_index (A, H) int64, lane_prob (A, L) over every candidate lane, with
H = D x S for the lane variants (S speed hypotheses per decoded lane; D = L, or the `decode_lanes` most
probable lanes when that is set) and H = S for the lane-free ones. It is written
for `torch.onnx.export(dynamo=True)` with dynamic A, L, M: LSTMs run over right-padded input and are gathered
at hist_len - 1, masks use a large negative instead of -inf, and no Python branch looks at tensor values.
`LaneAttention.forward_train` feeds each target's ground-truth lane instead of every lane.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from edge_pred.baselines import FAN_ACCELERATIONS_MPS2
from edge_pred.contract import DT_S, PRED_STEPS

VARIANTS = ("lstm-vel", "lstm-posvel", "lane", "full", "full-speed")
DECODERS = ("lstm", "mlp")  # the paper's LSTM decoder, or one MLP emitting every step at once (LaneGCN, HiVT)
DEFAULT_SPEEDS = 6  # speed hypotheses per lane of `full-speed`
NEG_LARGE = -1.0e9  # masked logit: exp underflows to exactly 0, never NaN
POS_SCALE_M = 10.0  # inputs are divided by this to keep them O(1)
VEL_SCALE_MPS = 10.0
STEP_SCALE_M = 0.1  # the decoder emits per-step corrections of the prior in units of this


@dataclass
class LaneAttentionConfig:
    """Hyper-parameters of one network; stored as a plain dict in every checkpoint."""

    variant: str = "full"
    hidden: int = 64  # width of each trajectory LSTM, the attention embeddings and the decoder
    lane_dim: int = 128  # lane feature after max-pooling (paper: 128)
    speed_hypotheses: int = 1  # S: trajectories per lane (per agent for the lane-free variants), anchored on
    # the accelerations of `anchor_accelerations`
    sigma_floor_m: float = 0.05
    decode_lanes: int = 0  # `forward` (inference, validation) decodes the D most probable lanes (0: every lane)
    decoder: str = "lstm"  # one of DECODERS

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; use one of {', '.join(VARIANTS)}")
        if self.decoder not in DECODERS:
            raise ValueError(f"unknown decoder {self.decoder!r}; use one of {', '.join(DECODERS)}")
        if self.speed_hypotheses < 1:
            raise ValueError("speed_hypotheses must be >= 1")
        if self.lane_dim < 4:
            raise ValueError("lane_dim must be >= 4 (the lane encoder's convolutions are lane_dim / 4 and / 2 wide)")
        if self.decode_lanes < 0:
            raise ValueError("decode_lanes must be >= 0 (0: every candidate lane)")

    @property
    def uses_position(self) -> bool:
        return self.variant != "lstm-vel"

    @property
    def uses_lanes(self) -> bool:
        return self.variant in ("lane", "full", "full-speed")

    @property
    def uses_interaction(self) -> bool:
        return self.variant in ("full", "full-speed")

    @classmethod
    def for_variant(
        cls,
        variant: str,
        hidden: int = 64,
        speed_hypotheses: int | None = None,
        lane_dim: int = 128,
        decode_lanes: int = 0,
        decoder: str = "lstm",
    ) -> "LaneAttentionConfig":
        """The settings each ablation row uses; `full-speed` has DEFAULT_SPEEDS speed hypotheses per lane."""
        default = DEFAULT_SPEEDS if variant == "full-speed" else 1
        return cls(
            variant=variant,
            hidden=hidden,
            lane_dim=lane_dim,
            speed_hypotheses=speed_hypotheses or default,
            decode_lanes=decode_lanes,
            decoder=decoder,
        )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class DecoderOutput:
    """Gaussian trajectories of N decoded (agent, lane) pairs, S hypotheses each.

    mu: (N, S, PRED_STEPS, 2); sigma: (N, S, PRED_STEPS, 3) (sigma_x, sigma_y, rho); speed_logits: (N, S)
    """

    mu: Tensor
    sigma: Tensor
    speed_logits: Tensor


@dataclass
class DecodedLanes:
    """The D lane slots of each agent that the decoder runs on.

    features: (A, D, lane_dim); prob: (A, D), the lane probabilities of the decoded slots, summing to 1;
    lane_index: (A, D) int64 candidate slot, -1 for a padded slot or an agent's lane-free hypothesis
    """

    features: Tensor
    prob: Tensor
    lane_index: Tensor


@dataclass
class TrainOutput:
    """What the training losses need: lane logits over every candidate and the decoded ground-truth lane.

    lane_logits: (A, L), NEG_LARGE on padded lanes; decoded: one entry per agent (ground-truth lane fed)
    """

    lane_logits: Tensor
    decoded: DecoderOutput


def masked_softmax(logits: Tensor, mask: Tensor) -> Tensor:
    """Softmax over the last axis where mask is True; an all-False row gives all zeros (no NaN)."""
    weights = torch.softmax(torch.where(mask, logits, torch.full_like(logits, NEG_LARGE)), dim=-1)
    return weights * mask.to(weights.dtype)


def gather_last_valid(outputs: Tensor, hist_len: Tensor) -> Tensor:
    """outputs (A, T, C) of an LSTM over right-padded input -> (A, C) at step hist_len - 1."""
    index = (hist_len - 1).clamp(min=0).view(-1, 1, 1).expand(-1, 1, outputs.shape[-1])
    return torch.gather(outputs, 1, index).squeeze(1)


def anchor_accelerations(speed_hypotheses: int) -> tuple[float, ...]:
    """The longitudinal acceleration (m/s^2) each speed hypothesis starts from: 0 for one hypothesis, the
    `cv-fan` baseline's fan for six, an even spread over the same range otherwise."""
    if speed_hypotheses == 1:
        return (0.0,)
    if speed_hypotheses == len(FAN_ACCELERATIONS_MPS2):
        return tuple(FAN_ACCELERATIONS_MPS2)
    low, high = min(FAN_ACCELERATIONS_MPS2), max(FAN_ACCELERATIONS_MPS2)
    return tuple(low + (high - low) * i / (speed_hypotheses - 1) for i in range(speed_hypotheses))


def speed_anchors(hist_vel: Tensor, hist_len: Tensor, accelerations: Tensor) -> Tensor:
    """Anchor paths (A, S, PRED_STEPS, 2): along the last observed velocity, under each acceleration (S,),
    stopping (never reversing) when braking; acceleration 0 is the constant-velocity path."""
    velocity = gather_last_valid(hist_vel, hist_len)
    speed = torch.linalg.norm(velocity, dim=-1, keepdim=True).clamp(min=1e-3)  # (A, 1)
    times = torch.arange(1, PRED_STEPS + 1, dtype=hist_vel.dtype, device=hist_vel.device) * DT_S
    accel = accelerations.view(1, -1, 1)
    stop = speed.unsqueeze(-1) / (-accel).clamp(min=1e-6)  # (A, S, 1); huge when not braking
    t = torch.minimum(times.view(1, 1, -1), stop)
    distance = speed.unsqueeze(-1) * t + 0.5 * accel * t**2  # (A, S, T)
    heading = (velocity / speed).view(-1, 2, 1, 1)  # x and y per component: no broadcast over a trailing axis of 1
    return torch.stack([heading[:, 0] * distance, heading[:, 1] * distance], dim=-1)


def stable_softplus(x: Tensor) -> Tensor:
    """softplus(x) = log(1 + e^x) as max(x, 0) + log(1 + e^-|x|): the same function (no overflow), exported as
    element-wise Relu/Abs/Exp/Log nodes: ONNX Runtime's own Softplus kernel is several times slower than
    Exp + Add + Log on the decoder's sigmas (`tools/bench_onnx_ops.py`)."""
    return torch.relu(x) + torch.log1p(torch.exp(-x.abs()))


def repeated_input_outputs(lstm: nn.Module, context: Tensor, steps: int) -> Tensor:
    """Outputs (N, steps, hidden) of an LSTM fed context (N, in) at every step. A module with a `repeated`
    method (the export rewrite `RepeatedInputLSTM`) takes the context once instead of an expanded copy."""
    if hasattr(lstm, "repeated"):
        return lstm.repeated(context, steps)
    return lstm(context.unsqueeze(1).expand(-1, steps, -1))[0]


class TrajectoryEncoder(nn.Module):
    """One LSTM over positions and one over velocities (paper eq. 1), features concatenated."""

    def __init__(self, hidden: int, use_position: bool) -> None:
        super().__init__()
        self.vel_lstm = nn.LSTM(2, hidden, batch_first=True)
        self.pos_lstm = nn.LSTM(2, hidden, batch_first=True) if use_position else None
        self.out_dim = hidden * (2 if use_position else 1)

    def forward(self, hist_pos: Tensor, hist_vel: Tensor, hist_len: Tensor) -> Tensor:
        """hist_pos, hist_vel (A, T, 2), hist_len (A,) -> (A, out_dim)."""
        features = [gather_last_valid(self.vel_lstm(hist_vel / VEL_SCALE_MPS)[0], hist_len)]
        if self.pos_lstm is not None:
            features.insert(0, gather_last_valid(self.pos_lstm(hist_pos / POS_SCALE_M)[0], hist_len))
        return torch.cat(features, dim=-1)


def lane_directions(xy: Tensor) -> Tensor:
    """(N, P, 2) scaled lane points -> the step to the next point (the last repeats the one before), unscaled."""
    return torch.cat([xy[:, 1:] - xy[:, :-1], xy[:, -1:] - xy[:, -2:-1]], dim=1) * POS_SCALE_M


class LaneEncoder(nn.Module):
    """Per lane two 1-D convolutions over its points and an MLP whose hidden layer is max-pooled over the points
    (paper fig. 2b); the input per point is its position and the direction to the next point. The convolutions
    are lane_dim / 4 and lane_dim / 2 channels wide (32 and 64 at the paper's 128)."""

    def __init__(self, lane_dim: int) -> None:
        super().__init__()
        narrow, wide = lane_dim // 4, lane_dim // 2
        self.convs = nn.Sequential(
            nn.Conv1d(4, narrow, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv1d(narrow, wide, kernel_size=3, padding=1),
            nn.ReLU(),
        )
        self.point_mlp = nn.Sequential(nn.Linear(wide, lane_dim), nn.ReLU())
        self.out = nn.Linear(lane_dim, lane_dim)

    def forward(self, lanes: Tensor, lane_mask: Tensor) -> Tensor:
        """lanes (A, L, P, 2), lane_mask (A, L) -> (A, L, lane_dim), zero on padded lanes.

        Only the real lanes are encoded (gathered by the mask, scattered back): padding costs nothing."""
        count, width, points, _ = lanes.shape
        real = torch.nonzero(lane_mask.reshape(-1)).squeeze(1)
        xy = lanes.reshape(-1, points, 2)[real] / POS_SCALE_M
        x = self.convs(torch.cat([xy, lane_directions(xy)], dim=-1).transpose(1, 2)).transpose(1, 2)
        encoded = self.out(self.point_mlp(x).amax(dim=1))
        slots = torch.zeros(count * width, encoded.shape[-1], dtype=encoded.dtype, device=encoded.device)
        return slots.index_copy(0, real, encoded).reshape(count, width, -1)


class LaneAttentionHead(nn.Module):
    """Goal-oriented lane attention: embedded target feature dot embedded lane features (paper fig. 2c)."""

    def __init__(self, traj_dim: int, lane_dim: int, hidden: int) -> None:
        super().__init__()
        self.query = nn.Sequential(nn.Linear(traj_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.key = nn.Sequential(nn.Linear(lane_dim + traj_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.scale = hidden**-0.5

    def forward(self, target: Tensor, lane_features: Tensor) -> Tensor:
        """target (A, D), lane_features (A, L, C) -> logits (A, L), unmasked."""
        context = target.unsqueeze(1).expand(-1, lane_features.shape[1], -1)
        keys = self.key(torch.cat([lane_features, context], dim=-1))
        return (keys * self.query(target).unsqueeze(1)).sum(-1) * self.scale


class InteractionAttention(nn.Module):
    """Dot-product attention of the target over its neighbours' trajectory features and relative poses."""

    def __init__(self, traj_dim: int, hidden: int) -> None:
        super().__init__()
        self.query = nn.Linear(traj_dim, hidden)
        self.neighbour = nn.Sequential(nn.Linear(traj_dim + 4, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.key = nn.Linear(hidden, hidden)
        self.value = nn.Linear(hidden, hidden)
        self.scale = hidden**-0.5
        self.out_dim = hidden

    def forward(self, traj: Tensor, nbr_idx: Tensor, nbr_rel: Tensor, nbr_mask: Tensor) -> Tensor:
        """traj (A, D) of every agent, nbr_idx (A, M), nbr_rel (A, M, 4), nbr_mask (A, M) -> (A, hidden)."""
        rel = torch.cat([nbr_rel[..., :2] / POS_SCALE_M, nbr_rel[..., 2:]], dim=-1)
        nbr = self.neighbour(torch.cat([traj[nbr_idx], rel], dim=-1))
        logits = (self.key(nbr) * self.query(traj).unsqueeze(1)).sum(-1) * self.scale
        weights = masked_softmax(logits, nbr_mask)
        return (weights.unsqueeze(-1) * self.value(nbr)).sum(1)


class GaussianHead(nn.Module):
    """Per-step outputs (N, S, PRED_STEPS, 5) -> S bivariate Gaussians per step.

    Means are the hypotheses' anchor paths (`speed_anchors`) plus cumulative sums of the per-step corrections;
    sigma = softplus + floor; rho = 0.99 tanh.
    """

    def __init__(self, sigma_floor: float) -> None:
        super().__init__()
        self.sigma_floor = sigma_floor

    def forward(self, out: Tensor, anchors: Tensor, speed_logits: Tensor) -> DecoderOutput:
        mu = anchors + torch.cumsum(out[..., :2] * STEP_SCALE_M, dim=2)
        sigma_xy = stable_softplus(out[..., 2:4]) + self.sigma_floor
        rho = (0.99 * torch.tanh(out[..., 4])).unsqueeze(-1)  # ONNX Runtime's Mul is far slower on a trailing axis of 1
        return DecoderOutput(mu=mu, sigma=torch.cat([sigma_xy, rho], dim=-1), speed_logits=speed_logits)


def speed_classifier(in_dim: int, hidden: int, hypotheses: int) -> nn.Module:
    """Logits (N, S) of the speed hypotheses from the decoder's context."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hypotheses))


def zero_mean_rows(head: nn.Linear, rows: int) -> None:
    """Start exactly on the anchors: the output layer's mean corrections (the first 2 of every 5) are zero."""
    with torch.no_grad():
        head.weight.view(rows, 5, -1)[:, :2].zero_()
        head.bias.view(rows, 5)[:, :2].zero_()


class GaussianDecoder(nn.Module):
    """An LSTM fed the same context at every step, emitting S bivariate Gaussians per step (`GaussianHead`)."""

    def __init__(self, in_dim: int, hidden: int, hypotheses: int, sigma_floor: float) -> None:
        super().__init__()
        self.hypotheses = hypotheses
        self.lstm = nn.LSTM(in_dim, hidden, batch_first=True)
        self.head = nn.Linear(hidden, hypotheses * 5)
        zero_mean_rows(self.head, hypotheses)
        self.speed = speed_classifier(in_dim, hidden, hypotheses)
        self.gaussian = GaussianHead(sigma_floor)

    def forward(self, context: Tensor, anchors: Tensor) -> DecoderOutput:
        """context (N, in_dim), anchors (N, S, PRED_STEPS, 2) -> DecoderOutput of N entries."""
        steps = repeated_input_outputs(self.lstm, context, PRED_STEPS)
        out = self.head(steps).reshape(context.shape[0], PRED_STEPS, self.hypotheses, 5).transpose(1, 2)
        return self.gaussian(out, anchors, self.speed(context))


class MLPDecoder(nn.Module):
    """One MLP emitting all PRED_STEPS steps of S Gaussians at once (as LaneGCN's and HiVT's decoders do): three
    GEMMs per decoded lane instead of PRED_STEPS recurrent steps. Its hidden layers are 4 x hidden wide."""

    def __init__(self, in_dim: int, hidden: int, hypotheses: int, sigma_floor: float) -> None:
        super().__init__()
        self.hypotheses = hypotheses
        width = 4 * hidden
        self.body = nn.Sequential(nn.Linear(in_dim, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.head = nn.Linear(width, hypotheses * PRED_STEPS * 5)
        zero_mean_rows(self.head, hypotheses * PRED_STEPS)
        self.speed = speed_classifier(in_dim, hidden, hypotheses)
        self.gaussian = GaussianHead(sigma_floor)

    def forward(self, context: Tensor, anchors: Tensor) -> DecoderOutput:
        """context (N, in_dim), anchors (N, S, PRED_STEPS, 2) -> DecoderOutput of N entries."""
        out = self.head(self.body(context)).reshape(context.shape[0], self.hypotheses, PRED_STEPS, 5)
        return self.gaussian(out, anchors, self.speed(context))


class LaneAttention(nn.Module):
    """The whole network; `config.variant` switches the ablation components off."""

    def __init__(self, config: LaneAttentionConfig) -> None:
        super().__init__()
        self.config = config
        self.trajectory = TrajectoryEncoder(config.hidden, config.uses_position)
        context_dim = self.trajectory.out_dim
        self.lanes = LaneEncoder(config.lane_dim) if config.uses_lanes else None
        self.attention = (
            LaneAttentionHead(self.trajectory.out_dim, config.lane_dim, config.hidden) if config.uses_lanes else None
        )
        self.interaction = InteractionAttention(self.trajectory.out_dim, config.hidden) if config.uses_interaction else None
        context_dim += config.lane_dim if config.uses_lanes else 0
        context_dim += config.hidden if config.uses_interaction else 0
        decoder = MLPDecoder if config.decoder == "mlp" else GaussianDecoder
        self.decoder = decoder(context_dim, config.hidden, config.speed_hypotheses, config.sigma_floor_m)
        accelerations = torch.tensor(anchor_accelerations(config.speed_hypotheses), dtype=torch.float32)
        self.register_buffer("accelerations", accelerations, persistent=False)

    def _agent_context(self, hist_pos, hist_vel, hist_len, nbr_idx, nbr_rel, nbr_mask) -> tuple[Tensor, Tensor]:
        """(trajectory feature (A, D), agent context (A, D + interaction))."""
        traj = self.trajectory(hist_pos, hist_vel, hist_len)
        if self.interaction is None:
            return traj, traj
        return traj, torch.cat([traj, self.interaction(traj, nbr_idx, nbr_rel, nbr_mask)], dim=-1)

    def forward(
        self,
        hist_pos: Tensor,
        hist_vel: Tensor,
        hist_len: Tensor,
        lanes: Tensor,
        lane_mask: Tensor,
        nbr_idx: Tensor,
        nbr_rel: Tensor,
        nbr_mask: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Inference -> (mu, sigma, prob, lane_index, lane_prob), the ONNX contract: lane probabilities over every
        candidate lane, paths on the decoded ones (`_decoded_lanes`)."""
        traj, agent = self._agent_context(hist_pos, hist_vel, hist_len, nbr_idx, nbr_rel, nbr_mask)
        count, width = lane_mask.shape
        hyps = self.config.speed_hypotheses
        anchors = speed_anchors(hist_vel, hist_len, self.accelerations)
        if self.lanes is None:
            decoded = self.decoder(agent, anchors)
            prob = torch.softmax(decoded.speed_logits, dim=-1)
            lane_index = torch.full_like(prob, -1, dtype=torch.int64)
            return decoded.mu, decoded.sigma, prob, lane_index, torch.zeros_like(lane_mask, dtype=prob.dtype)
        lane_features = self.lanes(lanes, lane_mask)
        slots = torch.arange(width, device=lane_mask.device).unsqueeze(0)
        has_lane = lane_mask.any(dim=1, keepdim=True)
        # An agent without lanes keeps lane slot 0 (zero lane feature) as its one hypothesis.
        usable = lane_mask | ((slots == 0) & ~has_lane)
        lane_prob = masked_softmax(self.attention(traj, lane_features), usable)
        chosen = self._decoded_lanes(lane_prob, usable, lane_mask, lane_features)
        lanes_decoded = chosen.features.shape[1]
        context = torch.cat([agent.unsqueeze(1).expand(-1, lanes_decoded, -1), chosen.features], dim=-1)
        anchors = anchors.unsqueeze(1).expand(-1, lanes_decoded, -1, -1, -1).reshape(-1, hyps, PRED_STEPS, 2)
        decoded = self.decoder(context.reshape(count * lanes_decoded, -1), anchors)
        speed_prob = torch.softmax(decoded.speed_logits, dim=-1).reshape(count, lanes_decoded, hyps)
        prob = (chosen.prob.unsqueeze(-1) * speed_prob).reshape(count, lanes_decoded * hyps)
        lane_index = chosen.lane_index.unsqueeze(-1).expand(-1, -1, hyps).reshape(count, lanes_decoded * hyps)
        mu = decoded.mu.reshape(count, lanes_decoded * hyps, PRED_STEPS, 2)
        sigma = decoded.sigma.reshape(count, lanes_decoded * hyps, PRED_STEPS, 3)
        return mu, sigma, prob, lane_index, lane_prob * lane_mask.to(lane_prob.dtype)

    def _decoded_lanes(self, lane_prob: Tensor, usable: Tensor, lane_mask: Tensor, lane_features: Tensor) -> DecodedLanes:
        """The lanes the decoder runs on: every slot, or the `decode_lanes` most probable usable ones.

        With decode_lanes = D the lane axis is padded by D empty slots (so that D exist for any L) and the D
        most probable usable slots are kept (top-k; the order among equal probabilities is unspecified); their
        probabilities are renormalised to sum to 1, and a padded or unusable slot gets probability 0 (and,
        like every such slot, a zero lane feature).
        """
        count, width = lane_mask.shape
        slots = torch.arange(width, device=lane_mask.device).unsqueeze(0).expand(count, -1)
        keep = self.config.decode_lanes
        if keep == 0:
            return DecodedLanes(lane_features, lane_prob, torch.where(lane_mask, slots, torch.full_like(slots, -1)))
        no_slot = torch.zeros(count, keep, dtype=torch.bool, device=lane_mask.device)
        usable, lane_mask = torch.cat([usable, no_slot], dim=1), torch.cat([lane_mask, no_slot], dim=1)
        lane_prob = torch.cat([lane_prob, torch.zeros(count, keep, dtype=lane_prob.dtype, device=lane_prob.device)], dim=1)
        padding = torch.zeros(count, keep, lane_features.shape[-1], dtype=lane_features.dtype, device=lane_features.device)
        lane_features = torch.cat([lane_features, padding], dim=1)
        score = torch.where(usable, lane_prob, torch.full_like(lane_prob, -1.0))
        top = torch.topk(score, keep, dim=1).indices  # (A, D) slots in [0, L + D)
        prob = torch.gather(lane_prob, 1, top) * torch.gather(usable, 1, top).to(lane_prob.dtype)
        features = torch.gather(lane_features, 1, top.unsqueeze(-1).expand(-1, -1, lane_features.shape[-1]))
        lane_index = torch.where(torch.gather(lane_mask, 1, top), top, torch.full_like(top, -1))
        return DecodedLanes(features, prob / prob.sum(dim=1, keepdim=True), lane_index)

    def forward_train(
        self,
        hist_pos: Tensor,
        hist_vel: Tensor,
        hist_len: Tensor,
        lanes: Tensor,
        lane_mask: Tensor,
        nbr_idx: Tensor,
        nbr_rel: Tensor,
        nbr_mask: Tensor,
        target_lane: Tensor,
        targets: Tensor,
    ) -> TrainOutput:
        """Decode each target agent (indices `targets` (N,)) with its ground-truth lane target_lane (N,), -1 none.

        All A agents are encoded (they are each other's neighbours); only the N targets are decoded.
        lane_logits is (N, L); the lane-free variants return an (N, L) tensor of NEG_LARGE.
        """
        traj, agent = self._agent_context(hist_pos, hist_vel, hist_len, nbr_idx, nbr_rel, nbr_mask)
        traj, agent = traj[targets], agent[targets]
        mask = lane_mask[targets]
        anchors = speed_anchors(hist_vel[targets], hist_len[targets], self.accelerations)
        if self.lanes is None:
            return TrainOutput(lane_logits=torch.full(mask.shape, NEG_LARGE), decoded=self.decoder(agent, anchors))
        lane_features = self.lanes(lanes[targets], mask)
        chosen = lane_features[torch.arange(len(targets)), target_lane.clamp(min=0)]
        chosen = chosen * (target_lane >= 0).unsqueeze(-1).to(chosen.dtype)
        return TrainOutput(
            lane_logits=torch.where(mask, self.attention(traj, lane_features), NEG_LARGE),
            decoded=self.decoder(torch.cat([agent, chosen], dim=-1), anchors),
        )
