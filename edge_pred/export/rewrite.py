"""Export-time rewrites of LaneAttention: the same weights and the same function as trained, as a graph that
ONNX Runtime runs faster (torch only; the trained model is never changed).

- `RepeatedInputLSTM` (the paper's LSTM decoder): `GaussianDecoder` feeds its LSTM the same context vector at
  each of the PRED_STEPS steps, so the input projection W_ih x + b is loop-invariant; nn.LSTM (and the ONNX
  LSTM op it exports to) recomputes it at every step, about 85% of that model's FLOPs. This computes it once
  and unrolls the recurrence (h W_hh^T + gates, then the LSTM cell), reading the nn.LSTM's own parameters.
- `GemmLaneEncoder`: `LaneEncoder`'s two 1-D convolutions (kernel 3, padding 1) as GEMMs over the points
  unfolded to their three taps, and its point MLP as a GEMM over (lanes x points) rows, biases and ReLUs
  fused, no transposes: ONNX Runtime's Conv of 4 to 32 channels over 20 points ran at 8 to 20 GFLOP/s in
  its node profile (64 agents), a third or less of its GEMM on this core.
- `BlockedMLPDecoder`: `MLPDecoder`'s output layer as three layers of its rows (every step's mean corrections,
  its two sigmas, its rho), each output contiguous, instead of five values per step split on the trailing axis
  (and no Split copying the three blocks apart); the corrections' rows summed over the steps and scaled at
  export (the cumulative sum and the STEP_SCALE_M multiply are linear in the layer's output, so they fold into
  its weights and bias), which leaves no CumSum or Mul on the (N, S, 30, 2) means; the Gaussians' other
  transforms are `GaussianHead`'s, element for element, the sigmas laid out channel-major so that the
  (sigma_x, sigma_y, rho) triples come from a Concat of whole blocks and one Transpose.
- `LastHiddenTrajectoryEncoder`: `TrajectoryEncoder`'s two history LSTMs, each one ONNX LSTM node given hist_len
  as its sequence_lens, read from its final hidden state Y_h (the state at step hist_len - 1) instead of every
  step's output transposed and gathered there (`gather_last_valid`): the same arithmetic, bit for bit, with the
  Transpose, Expand and GatherElements nodes gone and no step past hist_len computed. torch.onnx exports
  nn.LSTM without sequence_lens, so the node comes from the custom op `lstm_last_hidden` and its translation
  (`CUSTOM_TRANSLATIONS`, which `edge_pred.export.exporter.to_onnx` hands torch.onnx.export).

- `RowsLinear`: the interaction's and the lane attention's layers, applied to (agents, neighbours or lanes, ...)
  inputs, each one Gemm over the rows flattened to 2-D (bias fused, and ONNX Runtime fuses the ReLU after it)
  instead of the MatMul and separate Add that nn.Linear exports to on a 3-D input: the same products, bit for bit.

`export_rewrites` applies each rewrite that fits to a copy of the model and names those applied (the manifest's
`rewrites`). `edge-pred export` validates the rewritten graph against the unmodified torch model, so a rewrite
that stops computing the trained function fails the export check instead of shipping.
"""

from __future__ import annotations

import copy
import logging

import torch
from torch import Tensor, nn

from edge_pred.contract import PRED_STEPS
from edge_pred.model.lane_attention import (
    POS_SCALE_M,
    STEP_SCALE_M,
    VEL_SCALE_MPS,
    DecoderOutput,
    LaneEncoder,
    MLPDecoder,
    TrajectoryEncoder,
    lane_directions,
    stable_softplus,
)

log = logging.getLogger(__name__)

HOIST_REWRITE = "decoder LSTM input projection computed once (edge_pred.export.rewrite.RepeatedInputLSTM)"
LANE_GEMM_REWRITE = "lane encoder convolutions as GEMMs over unfolded points (edge_pred.export.rewrite.GemmLaneEncoder)"
BLOCKED_DECODER_REWRITE = ("MLP decoder outputs as three layers, the step sums folded into the corrections' "
                           "(edge_pred.export.rewrite.BlockedMLPDecoder)")
LAST_HIDDEN_REWRITE = ("history LSTMs read at hist_len - 1 through their sequence lengths "
                       "(edge_pred.export.rewrite.LastHiddenTrajectoryEncoder)")
ROWS_LINEAR_REWRITE = ("interaction and lane-key layers as one Gemm over flattened rows, bias fused "
                       "(edge_pred.export.rewrite.RowsLinear)")
ONNX_GATES = (0, 3, 1, 2)  # ONNX LSTM's gate blocks (i, o, f, c) as indices into nn.LSTM's (i, f, g, o)


@torch.library.custom_op("edge_pred_export::lstm_last_hidden", mutates_args=())
def lstm_last_hidden(x: Tensor, lengths: Tensor, weight: Tensor, recurrence: Tensor, bias: Tensor) -> Tensor:
    """Y_h of ONNX LSTM (forward, default activations) over x (N, T, in) batch first, sequence_lens = lengths
    (N,) int32 in [1, T], weights in ONNX's layout: (N, hidden), the hidden state at step lengths - 1."""
    hidden = recurrence.shape[-1]
    gates_x = nn.functional.linear(x, weight[0], bias[0, : 4 * hidden] + bias[0, 4 * hidden :])
    h = c = x.new_zeros(x.shape[0], hidden)
    outputs = []
    for step in range(x.shape[1]):
        i, o, f, g = torch.addmm(gates_x[:, step], h, recurrence[0].t()).chunk(4, dim=-1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        outputs.append(h)
    index = (lengths.long() - 1).view(-1, 1, 1).expand(-1, 1, hidden)
    return torch.gather(torch.stack(outputs, dim=1), 1, index).squeeze(1)


@lstm_last_hidden.register_fake
def _lstm_last_hidden_shape(x: Tensor, lengths: Tensor, weight: Tensor, recurrence: Tensor, bias: Tensor) -> Tensor:
    return x.new_empty(x.shape[0], recurrence.shape[-1])


def _lstm_last_hidden_onnx(x, lengths, weight, recurrence, bias):
    """`lstm_last_hidden` as one ONNX LSTM node (time-major input) and its Y_h."""
    from onnxscript import opset18 as op

    _, last, _ = op.LSTM(op.Transpose(x, perm=[1, 0, 2]), weight, recurrence, bias, lengths,
                         hidden_size=recurrence.shape[-1])  # fmt: skip
    return op.Squeeze(last, op.Constant(value_ints=[0]))


CUSTOM_TRANSLATIONS = {torch.ops.edge_pred_export.lstm_last_hidden.default: _lstm_last_hidden_onnx}


class RepeatedInputLSTM(nn.Module):
    """Drop-in for a 1-layer, unidirectional, batch_first nn.LSTM whose input repeats x[:, 0] at every step."""

    def __init__(self, lstm: nn.LSTM) -> None:
        super().__init__()
        self.weight_ih = lstm.weight_ih_l0
        self.weight_hh = lstm.weight_hh_l0
        self.bias = nn.Parameter((lstm.bias_ih_l0 + lstm.bias_hh_l0).detach())
        self.hidden = lstm.hidden_size

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """x (N, T, in) with x[:, t] == x[:, 0] -> (outputs (N, T, hidden), (h, c) each (1, N, hidden))."""
        return self._run(x[:, 0], x.shape[1])

    def repeated(self, context: Tensor, steps: int) -> Tensor:
        """Outputs (N, steps, hidden) for the input context (N, in) at every step, never expanded."""
        return self._run(context, steps)[0]

    def _run(self, context: Tensor, steps: int) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        gates_x = nn.functional.linear(context, self.weight_ih, self.bias)
        h = c = torch.zeros(context.shape[0], self.hidden, dtype=context.dtype)
        outputs = []
        for _ in range(steps):
            i, f, g, o = torch.addmm(gates_x, h, self.weight_hh.t()).chunk(4, dim=-1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            outputs.append(h)
        return torch.stack(outputs, dim=1), (h.unsqueeze(0), c.unsqueeze(0))


def _unfolded_weight(conv: nn.Conv1d) -> nn.Parameter:
    """The convolution's weight (out, in, 3) as the (3 x in, out) matrix of `_unfold`'s rows."""
    return nn.Parameter(conv.weight.detach().permute(2, 1, 0).reshape(-1, conv.out_channels).clone())


def _unfold(x: Tensor) -> Tensor:
    """(N, P, C) -> (N * P, 3 C): each point's row is the rows of the points before it, itself and after it
    (zeros beyond the ends), the input of a kernel-3, padding-1 convolution at that point."""
    edge = torch.zeros_like(x[:, :1])
    taps = torch.cat([torch.cat([edge, x[:, :-1]], dim=1), x, torch.cat([x[:, 1:], edge], dim=1)], dim=-1)
    return taps.reshape(-1, taps.shape[-1])


class GemmLaneEncoder(nn.Module):
    """Drop-in for `LaneEncoder` (the same parameters, reshaped): every layer one GEMM over (lanes x points) rows."""

    def __init__(self, encoder: LaneEncoder) -> None:
        super().__init__()
        first, second = encoder.convs[0], encoder.convs[2]
        self.weight_1, self.bias_1 = _unfolded_weight(first), first.bias
        self.weight_2, self.bias_2 = _unfolded_weight(second), second.bias
        self.point = encoder.point_mlp[0]
        self.out = encoder.out

    def forward(self, lanes: Tensor, lane_mask: Tensor) -> Tensor:
        """lanes (A, L, P, 2), lane_mask (A, L) -> (A, L, lane_dim), zero on padded lanes (`LaneEncoder.forward`)."""
        count, width, points, _ = lanes.shape
        real = torch.nonzero(lane_mask.reshape(-1)).squeeze(1)
        xy = lanes.reshape(-1, points, 2)[real] / POS_SCALE_M
        x = torch.cat([xy, lane_directions(xy)], dim=-1)
        n = x.shape[0]
        h = torch.relu(torch.addmm(self.bias_1, _unfold(x), self.weight_1)).reshape(n, points, -1)
        h = torch.relu(torch.addmm(self.bias_2, _unfold(h), self.weight_2))
        h = torch.relu(torch.addmm(self.point.bias, h, self.point.weight.t())).reshape(n, points, -1)
        encoded = self.out(h.amax(dim=1))
        slots = torch.zeros(count * width, encoded.shape[-1], dtype=encoded.dtype, device=encoded.device)
        return slots.index_copy(0, real, encoded).reshape(count, width, -1)


class RowsLinear(nn.Module):
    """Drop-in for an nn.Linear (with bias), or an nn.Sequential of such layers and ReLUs, on inputs of any rank:
    each layer one GEMM over the rows flattened to 2-D once, the bias its C input (ONNX Gemm, which ONNX Runtime
    fuses with the ReLU after it), instead of a MatMul over the leading axes and a separate Add."""

    def __init__(self, layers: nn.Linear | nn.Sequential) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers if isinstance(layers, nn.Sequential) else [layers])

    def forward(self, x: Tensor) -> Tensor:
        rows = x.reshape(-1, x.shape[-1])
        for layer in self.layers:
            rows = torch.addmm(layer.bias, rows, layer.weight.t()) if isinstance(layer, nn.Linear) else layer(rows)
        return rows.reshape(*x.shape[:-1], rows.shape[-1])


def _rows_ready(module: nn.Module) -> bool:
    """Whether module is a biased nn.Linear or an nn.Sequential of those and ReLUs."""
    if isinstance(module, nn.Sequential):
        return len(module) > 0 and all(_rows_ready(m) or isinstance(m, nn.ReLU) for m in module)
    return isinstance(module, nn.Linear) and module.bias is not None


def _with_rows_linears(module: nn.Module) -> int:
    """Replace every `_rows_ready` child under module by a `RowsLinear`, in place (a Sequential as a whole);
    how many were replaced."""
    replaced = 0
    for name, child in list(module.named_children()):
        if _rows_ready(child):
            setattr(module, name, RowsLinear(child))
            replaced += 1
        else:
            replaced += _with_rows_linears(child)
    return replaced


def _gemm_ready(encoder: object) -> bool:
    """Whether encoder is a LaneEncoder whose convolutions `GemmLaneEncoder` unfolds (kernel 3, padding 1)."""
    if not isinstance(encoder, LaneEncoder):
        return False
    convs = [encoder.convs[0], encoder.convs[2]]
    return all(c.kernel_size == (3,) and c.padding == (1,) and c.stride == (1,) and c.dilation == (1,) and c.groups == 1
               and c.bias is not None and c.padding_mode == "zeros" for c in convs)


def _rows_of(layer: nn.Linear, rows: Tensor) -> nn.Linear:
    """A Linear computing the given output rows of layer."""
    part = nn.Linear(layer.in_features, len(rows))
    with torch.no_grad():
        part.weight.copy_(layer.weight[rows])
        part.bias.copy_(layer.bias[rows])
    return part


class BlockedMLPDecoder(nn.Module):
    """Drop-in for `MLPDecoder`: its output layer as three layers of its rows, the mean corrections (S, T, 2) with
    their rows summed over the steps and scaled by STEP_SCALE_M (in float64, then float32: each output is the
    anchor's offset itself), the sigmas channel-major (S, 2, T), the rhos (S, T); each reshaped in place, then
    transformed as `GaussianHead` transforms them. The sigmas and rhos are joined as (S, 3, T) blocks and
    transposed to (S, T, 3) (a Concat of whole blocks and one Transpose: a Concat on the trailing axis copies
    2 and 1 values per step, 2 to 3x slower in ONNX Runtime)."""

    def __init__(self, decoder: MLPDecoder) -> None:
        super().__init__()
        self.hypotheses = decoder.hypotheses
        self.body, self.speed = decoder.body, decoder.speed
        self.sigma_floor = decoder.gaussian.sigma_floor
        per_step = torch.arange(decoder.head.out_features).reshape(-1, 5)  # rows of the (S x T) steps, 5 values each
        planar_sigmas = per_step[:, 2:4].reshape(decoder.hypotheses, PRED_STEPS, 2).transpose(1, 2)  # (S, 2, T)
        blocks = (per_step[:, :2].reshape(-1), planar_sigmas.reshape(-1), per_step[:, 4])
        self.corrections, self.sigmas, self.rhos = (_rows_of(decoder.head, rows) for rows in blocks)
        with torch.no_grad():
            for tensor in (self.corrections.weight, self.corrections.bias):
                steps = tensor.reshape(decoder.hypotheses, PRED_STEPS, -1).double()
                tensor.copy_((torch.cumsum(steps, dim=1) * STEP_SCALE_M).reshape(tensor.shape))

    def forward(self, context: Tensor, anchors: Tensor) -> DecoderOutput:
        """context (N, in_dim), anchors (N, S, PRED_STEPS, 2) -> DecoderOutput of N entries (`MLPDecoder.forward`)."""
        shape, hidden = (context.shape[0], self.hypotheses, PRED_STEPS), self.body(context)
        mu = anchors + self.corrections(hidden).reshape(*shape, 2)
        sigmas, rhos = self.sigmas(hidden), self.rhos(hidden)
        planar = (context.shape[0], self.hypotheses, -1, PRED_STEPS)  # (N, S, channels, T)
        sigma_xy = stable_softplus(sigmas.reshape(planar)) + self.sigma_floor
        rho = 0.99 * torch.tanh(rhos.reshape(planar))
        sigma = torch.cat([sigma_xy, rho], dim=2).transpose(2, 3)
        return DecoderOutput(mu=mu, sigma=sigma, speed_logits=self.speed(context))


def _onnx_gates(tensor: Tensor) -> nn.Parameter:
    """nn.LSTM's (4 hidden, ...) gate blocks (i, f, g, o) reordered to ONNX's (i, o, f, c), with a leading axis of 1."""
    blocks = tensor.detach().chunk(4, dim=0)
    return nn.Parameter(torch.cat([blocks[k] for k in ONNX_GATES]).unsqueeze(0).clone())


class LastHiddenLSTM(nn.Module):
    """An nn.LSTM's parameters in ONNX LSTM's layout, run to each sequence's own last step (`lstm_last_hidden`)."""

    def __init__(self, lstm: nn.LSTM) -> None:
        super().__init__()
        self.weight = _onnx_gates(lstm.weight_ih_l0)
        self.recurrence = _onnx_gates(lstm.weight_hh_l0)
        bias = torch.cat([_onnx_gates(lstm.bias_ih_l0).detach(), _onnx_gates(lstm.bias_hh_l0).detach()], dim=1)
        self.bias = nn.Parameter(bias)

    def forward(self, x: Tensor, lengths: Tensor) -> Tensor:
        """x (N, T, in), lengths (N,) int32 in [1, T] -> (N, hidden) at step lengths - 1."""
        return lstm_last_hidden(x, lengths, self.weight, self.recurrence, self.bias)


class LastHiddenTrajectoryEncoder(nn.Module):
    """Drop-in for `TrajectoryEncoder`: each LSTM one ONNX LSTM node given hist_len as its sequence lengths, its
    final hidden state (Y_h) the feature, instead of every step's output transposed and gathered at hist_len - 1."""

    def __init__(self, encoder: TrajectoryEncoder) -> None:
        super().__init__()
        self.vel_lstm = LastHiddenLSTM(encoder.vel_lstm)
        self.pos_lstm = LastHiddenLSTM(encoder.pos_lstm) if encoder.pos_lstm is not None else None

    def forward(self, hist_pos: Tensor, hist_vel: Tensor, hist_len: Tensor) -> Tensor:
        """hist_pos, hist_vel (A, T, 2), hist_len (A,) -> (A, out_dim) (`TrajectoryEncoder.forward`)."""
        lengths = hist_len.clamp(min=1).to(torch.int32)  # gather_last_valid's clamp; ONNX LSTM takes int32
        features = [self.vel_lstm(hist_vel / VEL_SCALE_MPS, lengths)]
        if self.pos_lstm is not None:
            features.insert(0, self.pos_lstm(hist_pos / POS_SCALE_M, lengths))
        return torch.cat(features, dim=-1)


def _last_hidden_ready(encoder: object) -> bool:
    """Whether encoder is a TrajectoryEncoder whose LSTMs `LastHiddenLSTM` reads."""
    return isinstance(encoder, TrajectoryEncoder) and all(
        _hoistable(lstm) for lstm in (encoder.vel_lstm, encoder.pos_lstm) if lstm is not None
    )


def _hoistable(lstm: object) -> bool:
    return (
        isinstance(lstm, nn.LSTM)
        and lstm.num_layers == 1
        and not lstm.bidirectional
        and lstm.batch_first
        and lstm.bias
        and lstm.proj_size == 0
    )


def export_rewrites(model: nn.Module) -> tuple[nn.Module, list[str]]:
    """(a copy of model with every rewrite that fits applied, their names); the model itself and [] when none
    fits."""
    rewritten = copy.deepcopy(model).eval()
    applied = []
    decoder = getattr(rewritten, "decoder", None)
    if _hoistable(getattr(decoder, "lstm", None)):
        decoder.lstm = RepeatedInputLSTM(decoder.lstm)
        applied.append(HOIST_REWRITE)
    if isinstance(decoder, MLPDecoder):
        rewritten.decoder = BlockedMLPDecoder(decoder)
        applied.append(BLOCKED_DECODER_REWRITE)
    if _gemm_ready(getattr(rewritten, "lanes", None)):
        rewritten.lanes = GemmLaneEncoder(rewritten.lanes)
        applied.append(LANE_GEMM_REWRITE)
    per_neighbour = [m for m in (getattr(rewritten, "interaction", None), getattr(rewritten, "attention", None)) if m is not None]
    if sum(_with_rows_linears(m) for m in per_neighbour):
        applied.append(ROWS_LINEAR_REWRITE)
    if _last_hidden_ready(getattr(rewritten, "trajectory", None)):
        rewritten.trajectory = LastHiddenTrajectoryEncoder(rewritten.trajectory)
        applied.append(LAST_HIDDEN_REWRITE)
    if not applied:
        log.info("no export rewrite fits this model: exporting it as it is")
        return model, []
    return rewritten, applied
