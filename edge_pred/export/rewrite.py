"""Export-time rewrite of the LaneAttention decoder: same weights, same outputs, fewer FLOPs (torch only).

`GaussianDecoder` feeds its LSTM the same context vector at each of the PRED_STEPS steps, so the input
projection W_ih x + b is loop-invariant; nn.LSTM (and the ONNX LSTM op it exports to) recomputes it at
every step, which at the shipped sizes is about 85% of the model's FLOPs. `RepeatedInputLSTM` computes it
once and unrolls the recurrence (h W_hh^T + gates, then the LSTM cell), reading the nn.LSTM's own
parameters. `edge-pred export` validates the rewritten graph against the unmodified torch model, so a
decoder that stops feeding a repeated input fails the export check instead of shipping.
"""

from __future__ import annotations

import copy
import logging

import torch
from torch import Tensor, nn

log = logging.getLogger(__name__)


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


def _rewritable(lstm: object) -> bool:
    return (
        isinstance(lstm, nn.LSTM)
        and lstm.num_layers == 1
        and not lstm.bidirectional
        and lstm.batch_first
        and lstm.bias
        and lstm.proj_size == 0
    )


def hoist_decoder_input_projection(model: nn.Module) -> nn.Module:
    """A copy of model whose decoder LSTM is a RepeatedInputLSTM; the model itself when there is none."""
    decoder = getattr(model, "decoder", None)
    if not _rewritable(getattr(decoder, "lstm", None)):
        log.info("decoder has no plain nn.LSTM: exporting the model as it is")
        return model
    rewritten = copy.deepcopy(model).eval()
    rewritten.decoder.lstm = RepeatedInputLSTM(rewritten.decoder.lstm)
    return rewritten
