"""`OnnxPredictor`: the exported LaneAttention graph in one ONNX Runtime session, verified, warmed up.

The model file is checked against its manifest (`edge_pred.export.manifest.verify_manifest`: sha256,
feature contract, input/output names) before the session is opened; a mismatch raises and nothing runs.
The thread count is pinned (intra-op from the config, inter-op 1) and the session is warmed up at load
on a few batch shapes, so that the first real frame does not pay for allocation.

`run_frames` is one `session.run` for several frames (replay's batches): their inputs joined on the agent
axis as training joins frames (`joined_inputs`, the model inputs of `concat_batches`: neighbour indices
offset per frame, lanes and neighbours padded to the widest with their masks False), the outputs split back
per frame. Each agent's outputs are the same bits as in a call of its frame alone
(`tests/runtime/test_predictor.py`; a model with a hypothesis per lane slot gets the padded slots too, of
probability 0, which `select_modes` never takes), and the call's CPU and wall time are split between the
frames by their agent counts, the model's cost being nearly linear in agents.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from edge_pred.contract import LANE_POINTS, MAX_MODES, MODEL_INPUTS, OBS_STEPS
from edge_pred.errors import ModelLoadError
from edge_pred.export.manifest import verify_manifest
from edge_pred.features import FeatureBatch
from edge_pred.prediction import Hypotheses, HypothesisModes, Prediction

WARMUP_SHAPES = ((1, 1, 1), (16, 4, 8), (64, 8, 16))  # (agents, lanes, neighbours)
SELECT_OUTPUTS = ("mu", "sigma", "prob", "lane_index")


def session_options(threads: int) -> ort.SessionOptions:
    """Pinned threads, sequential execution, every graph optimisation."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return options


def dummy_features(agents: int, lanes: int, neighbours: int) -> FeatureBatch:
    """A valid all-straight batch of the given shape (warm-up and benchmarks)."""
    hist_pos = np.zeros((agents, OBS_STEPS, 2), dtype=np.float32)
    hist_pos[..., 0] = np.linspace(-19.0, 0.0, OBS_STEPS, dtype=np.float32)
    lanes_xy = np.zeros((agents, lanes, LANE_POINTS, 2), dtype=np.float32)
    lanes_xy[..., 0] = np.linspace(-5.0, 40.0, LANE_POINTS, dtype=np.float32)
    return FeatureBatch(
        hist_pos=hist_pos,
        hist_vel=np.tile(np.array([10.0, 0.0], dtype=np.float32), (agents, OBS_STEPS, 1)),
        hist_len=np.full(agents, OBS_STEPS, dtype=np.int64),
        lanes=lanes_xy,
        lane_mask=np.ones((agents, lanes), dtype=bool),
        nbr_idx=np.tile(np.arange(agents, dtype=np.int64)[:, None], (1, neighbours)),
        nbr_rel=np.zeros((agents, neighbours, 4), dtype=np.float32),
        nbr_mask=np.zeros((agents, neighbours), dtype=bool),
        origin=np.zeros((agents, 2)),
        yaw=np.zeros(agents),
        first_lane=np.zeros((agents, lanes), dtype=np.int64),
        lane_names=["0"],
    )


def joined_inputs(batches: list[FeatureBatch]) -> dict[str, np.ndarray]:
    """The model inputs of several frames joined on the agent axis, as `concat_batches` joins them (neighbour
    indices offset per frame; lanes and neighbours padded to the widest: masks False, a padded neighbour the
    agent itself, zeros elsewhere), each written once into its joined array (concat_batches pads every array
    first and joins lane names the model does not read: 13x the time)."""
    first, agents = batches[0], sum(b.num_agents for b in batches)
    lanes, neighbours = max(b.lanes.shape[1] for b in batches), max(b.nbr_idx.shape[1] for b in batches)
    joined = {
        "hist_pos": np.empty((agents, *first.hist_pos.shape[1:]), dtype=first.hist_pos.dtype),
        "hist_vel": np.empty((agents, *first.hist_vel.shape[1:]), dtype=first.hist_vel.dtype),
        "hist_len": np.empty(agents, dtype=first.hist_len.dtype),
        "lanes": np.zeros((agents, lanes, *first.lanes.shape[2:]), dtype=first.lanes.dtype),
        "lane_mask": np.zeros((agents, lanes), dtype=first.lane_mask.dtype),
        "nbr_idx": np.empty((agents, neighbours), dtype=np.int64),
        "nbr_rel": np.zeros((agents, neighbours, *first.nbr_rel.shape[2:]), dtype=first.nbr_rel.dtype),
        "nbr_mask": np.zeros((agents, neighbours), dtype=first.nbr_mask.dtype),
    }
    start = 0
    for b in batches:
        end, width, count = start + b.num_agents, b.lanes.shape[1], b.nbr_idx.shape[1]
        for name in ("hist_pos", "hist_vel", "hist_len"):
            joined[name][start:end] = getattr(b, name)
        joined["lanes"][start:end, :width] = b.lanes
        joined["lane_mask"][start:end, :width] = b.lane_mask
        np.add(b.nbr_idx, start, out=joined["nbr_idx"][start:end, :count])
        joined["nbr_idx"][start:end, count:] = np.arange(start, end)[:, None]
        joined["nbr_rel"][start:end, :count] = b.nbr_rel
        joined["nbr_mask"][start:end, :count] = b.nbr_mask
        start = end
    return joined


@dataclass
class ModelOutputs:
    """One frame's part of a model call made for several frames (`OnnxPredictor.run_frames`): its rows of the
    graph's outputs (mu, sigma, prob, lane_index, views into the call's), and its agents' share of the call's
    `session.run` CPU (model_cpu_ms), of the whole call's CPU (cpu_ms: also joining the inputs) and wall ms."""

    outputs: list[np.ndarray]
    model_cpu_ms: float
    cpu_ms: float
    wall_ms: float


class OnnxPredictor:
    """The predictor protocol over an exported model: `predict(FeatureBatch) -> Prediction`."""

    def __init__(self, model_path: str | Path, threads: int = 1, seed: int = 0) -> None:
        self.model_path = Path(model_path)
        self.manifest = verify_manifest(self.model_path)
        self.sha256 = self.manifest.sha256
        self.name = f"onnx:{self.model_path}"
        self.seed = seed
        try:
            self.session = ort.InferenceSession(
                str(self.model_path), session_options(threads), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # ONNX Runtime's pybind errors (InvalidProtobuf, Fail, ...) share no narrower base
            raise ModelLoadError(f"{self.model_path}: ONNX Runtime cannot load the model ({exc})") from None
        names = tuple(i.name for i in self.session.get_inputs())
        if set(names) != set(MODEL_INPUTS):
            raise ValueError(f"{self.model_path} takes inputs {names}, expected {MODEL_INPUTS}")
        for shape in WARMUP_SHAPES:
            self.raw_outputs(dummy_features(*shape))

    def raw_outputs(self, features: FeatureBatch) -> list[np.ndarray]:
        """mu (A, H, 30, 2), sigma (A, H, 30, 3), prob (A, H), lane_index (A, H) of the graph."""
        return self.session.run(list(SELECT_OUTPUTS), features.model_inputs())

    def predict(self, features: FeatureBatch) -> Prediction:
        """The graph's hypotheses, their MAX_MODES modes selected (`select_modes`) when read (`HypothesisModes`)."""
        start = time.thread_time_ns()
        outputs = self.raw_outputs(features)
        return self.select(outputs, (time.thread_time_ns() - start) / 1e6)

    def select(self, outputs: list[np.ndarray], model_cpu_ms: float) -> Prediction:
        """The graph's outputs as hypotheses whose MAX_MODES modes are selected (`select_modes`, this predictor's
        seed) when read (`HypothesisModes`), and the CPU ms of the session.run that made them."""
        mu, sigma, prob, lane_index = outputs
        return HypothesisModes(Hypotheses(mu, sigma, prob, lane_index, MAX_MODES, self.seed), model_cpu_ms)

    def run_frames(self, batches: list[FeatureBatch]) -> list[ModelOutputs]:
        """The graph's outputs of several frames' inputs in one session.run (see the module docstring)."""
        wall_start, cpu_start = time.perf_counter_ns(), time.thread_time_ns()
        joined = joined_inputs(batches)
        run_start = time.thread_time_ns()
        outputs = self.session.run(list(SELECT_OUTPUTS), joined)
        run_end = time.thread_time_ns()
        model_cpu_ms, cpu_ms = (run_end - run_start) / 1e6, (run_end - cpu_start) / 1e6
        wall_ms = (time.perf_counter_ns() - wall_start) / 1e6
        counts = [b.num_agents for b in batches]
        ends = np.cumsum(counts).tolist()
        total = ends[-1]
        return [ModelOutputs([o[end - count:end] for o in outputs], model_cpu_ms * count / total, cpu_ms * count / total,
                             wall_ms * count / total) for count, end in zip(counts, ends)]
