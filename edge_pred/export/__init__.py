"""From a trained checkpoint to the shipped model, and the checks that let the runtime trust it.

- `exporter`: `edge-pred export`, a checkpoint -> one self-contained ONNX file + manifest (torch);
- `rewrite`: the graph rewrites applied before export (torch);
- `check`: the validation of an ONNX file against its manifest and torch (`edge-pred export --check`);
- `manifest`: `manifest.json` beside the model (sha256, tensors, scope, provenance), which the runtime
  verifies before it opens the model (no torch).
"""

from __future__ import annotations

from pathlib import Path

DEFAULT_MODEL = Path("export/lane_attention.onnx")  # where `edge-pred export` writes (the shipped model's path)
DEFAULT_OPSET = 18
