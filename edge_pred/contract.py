"""The fixed time base and model-input contract shared by training, evaluation and the runtime."""

DT_S = 0.1  # 10 Hz
OBS_STEPS = 20  # 2 s of history
PRED_STEPS = 30  # 3 s of future
WINDOW_STEPS = OBS_STEPS + PRED_STEPS
MAX_MODES = 6
LANE_POINTS = 20  # points per candidate lane after resampling
MAX_LANES = 8  # candidate lane sequences per agent
LANE_HORIZON_S = 3.0  # candidate lanes reach ahead HORIZON_MARGIN (edge_pred.maps) x the distance driven in this time
MAX_NEIGHBOURS = 16  # neighbour agents per target for the interaction attention
NEIGHBOUR_RADIUS_M = 50.0
# The network's inputs, in the order of its signature (edge_pred.features.FeatureBatch holds them).
MODEL_INPUTS = ("hist_pos", "hist_vel", "hist_len", "lanes", "lane_mask", "nbr_idx", "nbr_rel", "nbr_mask")
# What training takes as targets (edge_pred.data.windows): objects of these classes, observed at every one of
# the OBS_STEPS history steps. A model's manifest records them (with the --max-lanes it was trained with) and
# serve gives any other object the constant-velocity fallback; a manifest without them gets these values.
TARGET_CLASSES = ("vehicle",)
MIN_MODEL_HISTORY = OBS_STEPS  # fewer observed steps than this: constant-velocity fallback

# Bump whenever the meaning or layout of any model input changes.
FEATURE_CONTRACT_VERSION = 1
