"""The vehicle runtime: perception frames in over zenoh, tracks, lanes, features, ONNX Runtime, predictions
out, every input and output into MCAP. No module of this package imports torch.

- `messages`: the perception / prediction / diagnostics frames of DESIGN.md (strict decode, compact encode).
- `tracks`: per-object history buffers on the 10 Hz grid -> `edge_pred.features.AgentHistory`.
- `predictor`: `OnnxPredictor`, one warmed-up ONNX Runtime session.
- `pipeline/`: the hot path, shared by `node` (serve) and `replay`: its records, budget policies, stages
  (one function per stage) and construction (`make_pipeline`).
- `json_codec`: the `edge_pred` interface's codec (JSON frames in and out); `autoware/messages` has the other.
- `config`: `runtime/serve.toml`, typed and validated.
- `recorder`: the MCAP audit log (chunks flushed every second, rotation), `recover`: `edge-pred log recover`.
- `node` (`edge-pred serve`), `replay` (`edge-pred replay`), `sim` (`edge-pred sim`).
- `autoware/`: the `autoware` interface (TrackedObjects in, PredictedObjects out over rmw_zenoh);
  `projector_info`: Autoware's map_projector_info.yaml.
- `plots/`: `edge-pred replay --plot` pictures (scene, one object up close, timing, accuracy) and their index.
"""
