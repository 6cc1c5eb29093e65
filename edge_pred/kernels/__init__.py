"""Compiled loops (numba): one pass over the rows instead of many small numpy calls, one module per consumer,
so that importing one compiles only its own kernels.

- `compile`: the shared `compiled` decorator (explicit signatures: compiled, or loaded from numba's on-disk
  cache, at import, never during a frame) and the signature spellings;
- `lanes`: the lane lookup and lane resampling (`edge_pred.maps`);
- `agents`: agent-frame histories and nearest neighbours (`edge_pred.features`);
- `tracks`: a frame's observations into the track table and its objects' windows out of it (`edge_pred.runtime.tracks`);
- `kalman`: the constant-velocity filter's means and paths (`edge_pred.baselines`, serve's fallback);
- `modes`: the top-K mode selection's plan and gather (`edge_pred.prediction.select_modes`);
- `map_frame`: each mode's lane, predicted path and Gaussians to the map frame, the model's straight from its
  hypotheses (the selection in the same pass), the fallback's extrapolated there (the runtime's output stage);
- `paths`: the predicted objects' JSON text (the runtime's output stage);
- `cdr`: the walk over Autoware's TrackedObjects, PredictedObject records (carried parts and predicted
  paths) written as CDR (`edge_pred.runtime.autoware.messages`).

Each kernel computes the float64 operations of the numpy expressions it replaced (no fast-math, so no
reassociation or fused multiply-add), without copying numpy's internals: where numpy sums in another order
(its pairwise mean) the result differs by a few ulp. tests/test_maps.py compares the lookup with its
per-lane reference, tests/test_kernels.py the others with those expressions (tests/runtime/test_tracks.py
`tracks.observe` with the track rules, tests/test_baselines.py the filter with its per-agent reference).
Transcendental functions (cos, sin, atan2) stay in numpy, but for the `cdr` kernels' headings and yaws and
the `map_frame` kernels given yaws: libm's atan2, sin and cos, which numpy's float64 loops call too on the hosts measured (AVX2), so their bytes
are the former numpy code's there (numpy may use SVML on AVX-512 hosts, a few ulp apart);
tests/runtime/test_autoware_messages.py compares them byte for byte with that code run on libm itself. `paths.objects_json` writes a batch of predicted objects as the
JSON text orjson writes for them, for speed (the publish stage, docs/PERFORMANCE.md), and tests compare
them with orjson.
"""
