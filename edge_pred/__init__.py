"""edge-pred: LaneAttention trajectory prediction that runs on the vehicle's CPU."""

__version__ = "0.1.0"
