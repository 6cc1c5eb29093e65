"""The fixed time base and model-input contract shared by training, evaluation and the runtime."""

DT_S = 0.1  # 10 Hz
OBS_STEPS = 20  # 2 s of history
PRED_STEPS = 30  # 3 s of future
WINDOW_STEPS = OBS_STEPS + PRED_STEPS
MAX_MODES = 6
LANE_POINTS = 20  # points per candidate lane after resampling
MAX_LANES = 8  # candidate lane sequences per agent
MAX_NEIGHBOURS = 16  # neighbour agents per target for the interaction attention
NEIGHBOUR_RADIUS_M = 50.0
MIN_MODEL_HISTORY = 10  # fewer observed steps than this: constant-velocity fallback

# Bump whenever the meaning or layout of any model input changes.
FEATURE_CONTRACT_VERSION = 1
