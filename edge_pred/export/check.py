"""Validation of an exported model: ONNX checker, symbolic axes, ONNX Runtime against torch on many shapes.

`VALIDATION_CASES` covers 1 agent and 1 lane, 1 agent and many lanes, up to 128 agents, padded lanes and
neighbours, agents without any lane, agents without neighbours, one-step and stationary histories.
`case_inputs` turns a case into realistic model inputs (kinematic histories ending at the agent-frame
origin, smooth lanes ahead, neighbours within the feature radius), laid out exactly as
`edge_pred.features.build_features` lays them out (right-padded histories, zeros and self-indices where
masked). The torch reference is imported lazily: without torch, `check_model_file` still checks the file,
its axes and that ONNX Runtime returns finite, well-formed outputs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge_pred.contract import LANE_POINTS, MODEL_INPUTS, NEIGHBOUR_RADIUS_M, OBS_STEPS, PRED_STEPS
from edge_pred.errors import InvalidModelError
from edge_pred.export.manifest import MODEL_OUTPUTS

TOLERANCE = 2e-4  # max abs difference between ONNX Runtime and torch, on every output ...
MU_RELATIVE_TOLERANCE = 1e-5  # ... plus this x |mu| on positions: 30 recurrent decoder steps accumulate float32
# rounding along the path (measured up to 1.1e-4 m on 60 m paths of an earlier model; the R3 model shipped
# since: 1.19e-4 m at |mu| 0.31 m in case agents_64 with torch on 2 threads, 8.3e-5 m on 1 thread)


def abs_error(onnx_value: np.ndarray, torch_value: np.ndarray) -> np.ndarray:
    """|onnx - torch| element by element, in float64."""
    return np.abs(onnx_value.astype(np.float64) - torch_value)


def _tolerated(name: str, error: np.ndarray, torch_value: np.ndarray) -> bool:
    relative = MU_RELATIVE_TOLERANCE if name == "mu" else 0.0
    return bool((error <= TOLERANCE + relative * np.abs(torch_value)).all())


def within_tolerance(name: str, onnx_value: np.ndarray, torch_value: np.ndarray) -> bool:
    """Whether one output of ONNX Runtime matches torch: |onnx - torch| <= TOLERANCE (+ a relative part on mu)."""
    return _tolerated(name, abs_error(onnx_value, torch_value), torch_value)

# Each model input and output axis by axis: ints are fixed, names are symbolic (A agents, L lanes,
# M neighbours, H hypotheses per agent).
INPUT_AXES: dict[str, tuple[int | str, ...]] = {
    "hist_pos": ("A", OBS_STEPS, 2),
    "hist_vel": ("A", OBS_STEPS, 2),
    "hist_len": ("A",),
    "lanes": ("A", "L", LANE_POINTS, 2),
    "lane_mask": ("A", "L"),
    "nbr_idx": ("A", "M"),
    "nbr_rel": ("A", "M", 4),
    "nbr_mask": ("A", "M"),
}
OUTPUT_RANKS = {"mu": 4, "sigma": 4, "prob": 2, "lane_index": 2, "lane_prob": 2}
OUTPUT_FIXED_TAIL = {"mu": (PRED_STEPS, 2), "sigma": (PRED_STEPS, 3)}


@dataclass(frozen=True)
class ValidationCase:
    """One input shape to compare on: A agents, L lane slots, M neighbour slots and how they are filled.

    lane_counts / nbr_counts: "full", "ragged" (random 0..max per agent, some padding) or "none".
    hist: "full" (20 observed steps), "ragged" (1..20) or "one" (a single step). stationary: zero speed.
    """

    name: str
    agents: int
    lanes: int
    neighbours: int
    lane_counts: str = "full"
    nbr_counts: str = "full"
    hist: str = "full"
    stationary: bool = False


VALIDATION_CASES = (
    ValidationCase("one_agent_one_lane", 1, 1, 1, nbr_counts="none"),
    ValidationCase("one_agent_eight_lanes", 1, 8, 1, nbr_counts="none"),
    ValidationCase("one_agent_no_lane", 1, 1, 1, lane_counts="none", nbr_counts="none"),
    ValidationCase("two_agents_two_lanes", 2, 2, 1),
    ValidationCase("padded_lanes", 6, 8, 5, lane_counts="ragged"),
    ValidationCase("some_agents_without_lanes", 7, 4, 6, lane_counts="ragged", nbr_counts="ragged"),
    ValidationCase("no_agent_has_a_lane", 3, 2, 2, lane_counts="none"),
    ValidationCase("zero_neighbour_agents", 4, 3, 3, nbr_counts="none"),
    ValidationCase("padded_neighbours", 10, 3, 9, nbr_counts="ragged"),
    ValidationCase("ragged_histories", 9, 5, 8, lane_counts="ragged", nbr_counts="ragged", hist="ragged"),
    ValidationCase("one_step_histories", 5, 3, 4, hist="one"),
    ValidationCase("stationary_agents", 4, 2, 3, stationary=True),
    ValidationCase("agents_32", 32, 8, 16, lane_counts="ragged", nbr_counts="ragged", hist="ragged"),
    ValidationCase("agents_64", 64, 5, 16, lane_counts="ragged", nbr_counts="ragged"),
    ValidationCase("agents_128", 128, 8, 16, lane_counts="ragged", nbr_counts="ragged", hist="ragged"),
)


def _counts(kind: str, size: int, maximum: int, rng: np.random.Generator) -> np.ndarray:
    """Per agent how many of `maximum` slots are filled; "ragged" always pads some and fills some."""
    if kind == "full":
        return np.full(size, maximum)
    if kind == "none":
        return np.zeros(size, dtype=int)
    counts = rng.integers(0, maximum + 1, size)
    counts[0], counts[-1] = maximum, max(0, maximum - 1) if size > 1 else counts[-1]
    return counts


def _histories(case: ValidationCase, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right-padded agent-frame kinematic histories: hist_pos, hist_vel (A, OBS_STEPS, 2), hist_len (A,)."""
    count = case.agents
    lengths = {"full": np.full(count, OBS_STEPS), "one": np.ones(count, dtype=int)}.get(
        case.hist, rng.integers(1, OBS_STEPS + 1, count)
    )
    speed = np.zeros(count) if case.stationary else rng.uniform(0.5, 18.0, count)
    yaw_rate = rng.uniform(-0.3, 0.3, count)
    ago = np.arange(OBS_STEPS)[None, :] - (lengths[:, None] - 1)  # 0 at "now", negative before, padding > 0
    heading = yaw_rate[:, None] * ago * 0.1
    vel = speed[:, None, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    pos = np.cumsum(vel * 0.1, axis=1)
    pos -= np.take_along_axis(pos, (lengths - 1)[:, None, None].repeat(2, axis=2), axis=1)
    valid = (ago <= 0)[..., None]
    return (
        np.where(valid, pos, 0.0).astype(np.float32),
        np.where(valid, vel, 0.0).astype(np.float32),
        lengths.astype(np.int64),
    )


def _lanes(case: ValidationCase, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Smooth centerlines from behind to ahead of each agent: lanes (A, L, LANE_POINTS, 2), lane_mask (A, L)."""
    counts = _counts(case.lane_counts, case.agents, case.lanes, rng)
    mask = np.arange(case.lanes)[None, :] < counts[:, None]
    length = rng.uniform(30.0, 90.0, mask.shape)
    offset = rng.normal(0.0, 3.5, mask.shape)
    curvature = rng.uniform(-0.02, 0.02, mask.shape)
    s = np.linspace(-10.0, 1.0, LANE_POINTS)[None, None, :] * length[..., None] / 10.0
    theta = curvature[..., None] * np.clip(s, 0.0, None)
    x = s * np.cos(theta)
    y = offset[..., None] + s * np.sin(theta)
    lanes = np.where(mask[..., None, None], np.stack([x, y], axis=-1), 0.0)
    return lanes.astype(np.float32), mask


def _neighbours(case: ValidationCase, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """nbr_idx (A, M) other agents (self where padded), nbr_rel (A, M, 4) poses within the radius, nbr_mask."""
    count = case.agents
    possible = min(case.neighbours, count - 1)
    counts = np.minimum(_counts(case.nbr_counts, count, case.neighbours, rng), possible)
    mask = np.arange(case.neighbours)[None, :] < counts[:, None]
    idx = np.repeat(np.arange(count)[:, None], case.neighbours, axis=1)
    for a in range(count):
        others = np.delete(np.arange(count), a)
        idx[a, : counts[a]] = rng.choice(others, counts[a], replace=False)
    radius = rng.uniform(2.0, NEIGHBOUR_RADIUS_M, mask.shape)
    bearing = rng.uniform(-np.pi, np.pi, mask.shape)
    rel_yaw = rng.normal(0.0, 0.3, mask.shape)
    rel = np.stack([radius * np.cos(bearing), radius * np.sin(bearing), np.cos(rel_yaw), np.sin(rel_yaw)], axis=-1)
    return idx.astype(np.int64), np.where(mask[..., None], rel, 0.0).astype(np.float32), mask


def case_inputs(case: ValidationCase, seed: int = 0) -> dict[str, np.ndarray]:
    """Model inputs by name (MODEL_INPUTS) for one validation case."""
    rng = np.random.default_rng(seed)
    hist_pos, hist_vel, hist_len = _histories(case, rng)
    lanes, lane_mask = _lanes(case, rng)
    nbr_idx, nbr_rel, nbr_mask = _neighbours(case, rng)
    arrays = dict(hist_pos=hist_pos, hist_vel=hist_vel, hist_len=hist_len, lanes=lanes, lane_mask=lane_mask,
                  nbr_idx=nbr_idx, nbr_rel=nbr_rel, nbr_mask=nbr_mask)  # fmt: skip
    return {name: arrays[name] for name in MODEL_INPUTS}


def load_onnx(path: str | Path):
    """onnx.ModelProto of path; InvalidModelError when the file is missing, truncated or not ONNX."""
    import onnx

    try:
        return onnx.load(str(path))
    except FileNotFoundError as exc:
        raise InvalidModelError(f"no model file at {path}") from exc
    except Exception as exc:  # onnx raises DecodeError and friends from protobuf
        raise InvalidModelError(f"{path} is not a readable ONNX model (truncated or corrupt?): {exc}") from exc


def run_checker(path: str | Path) -> None:
    """onnx.checker with full_check (shape inference included); InvalidModelError on failure."""
    import onnx

    load_onnx(path)
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except onnx.checker.ValidationError as exc:
        raise InvalidModelError(f"{path} fails the ONNX checker: {exc}") from exc


def graph_axes(model) -> dict[str, tuple[int | str, ...]]:
    """Each graph input and output name -> its shape, ints for fixed and names for symbolic axes."""
    shapes = {}
    for value in list(model.graph.input) + list(model.graph.output):
        dims = value.type.tensor_type.shape.dim
        shapes[value.name] = tuple(d.dim_param if d.dim_param else d.dim_value for d in dims)
    return shapes


def assert_symbolic_axes(model) -> None:
    """Raise InvalidModelError unless the inputs match INPUT_AXES (A, L, M symbolic, the rest fixed) and
    every output keeps A symbolic and the fixed horizon and coordinate sizes."""
    shapes = graph_axes(model)
    problems = []
    if tuple(n for n in shapes if n in INPUT_AXES) != MODEL_INPUTS:
        problems.append(f"inputs are {[v.name for v in model.graph.input]}, expected {list(MODEL_INPUTS)}")
    for name, expected in INPUT_AXES.items():
        got = shapes.get(name)
        if got is None or len(got) != len(expected):
            problems.append(f"input {name} has shape {got}, expected {expected}")
            continue
        for axis, (g, e) in enumerate(zip(got, expected)):
            if isinstance(e, str) != isinstance(g, str) or (isinstance(e, int) and g != e):
                problems.append(f"input {name} axis {axis} is {g!r}, expected {'symbolic ' if isinstance(e, str) else ''}{e!r}")
        if isinstance(got[0], str) and got[0] != shapes["hist_pos"][0]:
            problems.append(f"input {name} axis 0 is {got[0]!r}, not the agents axis {shapes['hist_pos'][0]!r}")
    for name, rank in OUTPUT_RANKS.items():
        got = shapes.get(name)
        tail = OUTPUT_FIXED_TAIL.get(name, ())
        if got is None or len(got) != rank or not isinstance(got[0], str) or got[rank - len(tail):] != tail:
            problems.append(f"output {name} has shape {got}, expected rank {rank}, symbolic A first, then ...{tail}")
    if problems:
        raise InvalidModelError("exported graph has the wrong axes: " + "; ".join(problems))


def ort_session(path: str | Path, threads: int = 1):
    """An ONNX Runtime CPU session with the runtime's options (pinned threads, all graph optimisations)."""
    import onnxruntime as ort

    from edge_pred.runtime.predictor import session_options

    return ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])


def run_ort(session, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Outputs by name (MODEL_OUTPUTS) of one ONNX Runtime call."""
    return dict(zip(MODEL_OUTPUTS, session.run(list(MODEL_OUTPUTS), inputs)))


def run_torch(model, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Outputs by name of the torch model (eval mode, no grad) on the same numpy inputs."""
    import torch

    with torch.no_grad():
        outputs = model(*(torch.from_numpy(inputs[name]) for name in MODEL_INPUTS))
    return {name: out.numpy() for name, out in zip(MODEL_OUTPUTS, outputs)}


def output_problems(outputs: dict[str, np.ndarray], inputs: dict[str, np.ndarray]) -> list[str]:
    """What is wrong with one call's outputs on their own: NaN/inf, shapes, probabilities, lane indices."""
    count, width = inputs["lane_mask"].shape
    problems = [f"{name} has non-finite values" for name, out in outputs.items() if not np.isfinite(out).all()]
    prob, lane_index = outputs["prob"], outputs["lane_index"]
    hyps = prob.shape[1]
    expected = {"mu": (count, hyps, PRED_STEPS, 2), "sigma": (count, hyps, PRED_STEPS, 3), "prob": (count, hyps),
                "lane_index": (count, hyps), "lane_prob": (count, width)}  # fmt: skip
    problems += [f"{n} has shape {outputs[n].shape}, expected {s}" for n, s in expected.items() if outputs[n].shape != s]
    if problems:
        return problems
    if not np.allclose(prob.sum(axis=1), 1.0, atol=1e-4) or (prob < 0).any():
        problems.append(f"prob rows sum to {prob.sum(axis=1).min():.6f}..{prob.sum(axis=1).max():.6f}, not 1")
    if (outputs["sigma"][..., :2] <= 0).any() or (np.abs(outputs["sigma"][..., 2]) >= 1).any():
        problems.append("sigma has a non-positive spread or |rho| >= 1")
    valid_slot = np.take_along_axis(inputs["lane_mask"], np.clip(lane_index, 0, width - 1), axis=1)
    if ((lane_index >= 0) & ~valid_slot).any() or (lane_index >= width).any() or (lane_index < -1).any():
        problems.append("lane_index points at a padded or missing lane")
    return problems


@dataclass
class CaseResult:
    """One validation case: its shape, the max abs ORT-torch difference per output (None without torch)."""

    case: ValidationCase
    max_abs_diff: dict[str, float] | None
    problems: list[str]

    @property
    def passed(self) -> bool:
        return not self.problems


def compare_case(session, case: ValidationCase, torch_model=None, seed: int = 0) -> CaseResult:
    """Run one case through ONNX Runtime (and torch when given); collect differences above TOLERANCE."""
    inputs = case_inputs(case, seed)
    ort_out = run_ort(session, inputs)
    problems = [f"onnxruntime: {p}" for p in output_problems(ort_out, inputs)]
    if torch_model is None:
        return CaseResult(case, None, problems)
    torch_out = run_torch(torch_model, inputs)
    diffs = {}
    for name in MODEL_OUTPUTS:
        if ort_out[name].shape != torch_out[name].shape:
            problems.append(f"{name}: onnx shape {ort_out[name].shape} != torch {torch_out[name].shape}")
            continue
        error = abs_error(ort_out[name], torch_out[name])
        diffs[name] = float(error.max(initial=0.0))
        if not _tolerated(name, error, torch_out[name]):
            problems.append(f"{name}: max |onnx - torch| = {diffs[name]:.3g}, over {TOLERANCE:g} (mu: + {MU_RELATIVE_TOLERANCE:g} |mu|)")
    return CaseResult(case, diffs, problems)


@dataclass
class CheckReport:
    """The outcome of `check_model_file`: what was checked, each case, and what could not be checked."""

    model_path: Path
    sha256_ok: bool
    cases: list[CaseResult]
    skipped: list[str]
    problems: list[str]

    @property
    def passed(self) -> bool:
        return self.sha256_ok and not self.problems and all(c.passed for c in self.cases)

    def table(self) -> str:
        """Markdown table: one row per case with its shape and the largest difference per output."""
        head = "| case | A | L | M | " + " | ".join(MODEL_OUTPUTS) + " | ok |"
        rows = [head, "|" + "---|" * (5 + len(MODEL_OUTPUTS))]
        for r in self.cases:
            diffs = [f"{r.max_abs_diff[n]:.1e}" if r.max_abs_diff and n in r.max_abs_diff else "-" for n in MODEL_OUTPUTS]
            c = r.case
            rows.append(f"| {c.name} | {c.agents} | {c.lanes} | {c.neighbours} | " + " | ".join(diffs) + f" | {'yes' if r.passed else 'NO'} |")
        return "\n".join(rows)


def check_model_file(model_path: str | Path, torch_model=None, cases=VALIDATION_CASES) -> CheckReport:
    """The whole validation: manifest sha256, checker, symbolic axes, then every case (vs torch if given).

    A manifest failure is recorded (sha256_ok False) and the file is still checked, so that one run says
    everything that is wrong. Raises InvalidModelError only when the file cannot be read at all.
    """
    from edge_pred.errors import ManifestError
    from edge_pred.export.manifest import verify_manifest

    model_path = Path(model_path)
    problems, skipped = [], []
    try:
        verify_manifest(model_path)
        sha256_ok = True
    except ManifestError as exc:
        sha256_ok = False
        problems.append(f"manifest: {exc}")
    run_checker(model_path)
    try:
        assert_symbolic_axes(load_onnx(model_path))
    except InvalidModelError as exc:
        problems.append(str(exc))
    if torch_model is None:
        skipped.append("ONNX Runtime vs torch (no torch model given): only finite, well-formed outputs checked")
    session = ort_session(model_path)
    results = [compare_case(session, case, torch_model, seed=i) for i, case in enumerate(cases)]
    return CheckReport(model_path, sha256_ok, results, skipped, problems)
