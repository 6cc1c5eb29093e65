"""The hot path, perception payload -> published prediction, shared by `serve` (node) and `replay`.

- `records`: what the stages hand each other and the sink (received payloads, agent plans, outcomes,
  diagnostics and counters), the fallback reasons, and the protocols of the collaborators;
- `budget`: the budget policies (serve's deadline, replay's recorded decisions);
- `stages`: `process_frame` (its halves `prepare_frame` and `complete_frame`), one function per stage, each timed;
- `build`: `make_pipeline`, the hot path's state for a serve config (serve and replay build it alike).
"""
