"""The LaneAttention network in torch: model, losses, checkpoints and a torch predictor (never imported by the runtime)."""
