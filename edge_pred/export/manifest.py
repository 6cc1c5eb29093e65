"""The manifest that travels beside an exported model (`export/manifest.json`), and its verification.

Torch-free and onnx-free: the runtime calls `verify_manifest` before it opens a model, and refuses a model
whose bytes do not hash to the manifest's sha256 or that was built for another feature contract.

The manifest also says what the model was trained for (`ModelScope`: `classes`, `min_history`,
`max_lanes`, `velocities`, `lane_horizon_s`, copied by export from the checkpoint's meta), which the runtime
enforces: objects of other classes or with fewer observed steps get the constant-velocity fallback, lanes are
looked up with the model's `max_lanes` and `lane_horizon_s`, and a model trained on `backward` velocities gets
the backward differences of the tracked positions in place of the frames' `vx`/`vy`
(`edge_pred.runtime.tracks`). A manifest (or checkpoint) written before these fields existed gets the defaults
TARGET_CLASSES ("vehicle"), MIN_MODEL_HISTORY (= OBS_STEPS, 20), MAX_LANES (8), `given` and LANE_HORIZON_S
(3 s): what every model trained until then saw (vehicle targets with full 20-step histories, `edge-pred
train`'s default lanes, the data's own velocities).
The fields sit beside `sha256` and do not enter it, so that adding them to an old manifest by hand leaves
its model file, and the model's check, as they are.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from edge_pred.contract import (
    FEATURE_CONTRACT_VERSION,
    LANE_HORIZON_S,
    MAX_LANES,
    MIN_MODEL_HISTORY,
    MODEL_INPUTS,
    OBS_STEPS,
    TARGET_CLASSES,
)
from edge_pred.errors import FeatureContractMismatch, ManifestError, ModelIntegrityError

MANIFEST_NAME = "manifest.json"
VELOCITY_RULES = ("given", "backward")  # `edge-pred train --velocities`: the data's own, or causal backward differences
MODEL_OUTPUTS = ("mu", "sigma", "prob", "lane_index", "lane_prob")


@dataclass
class TensorSpec:
    """One graph input or output: shape entries are ints (fixed) or axis names (symbolic, e.g. "A")."""

    name: str
    dtype: str
    shape: list[int | str]


@dataclass
class Provenance:
    """Where the exported weights came from: the checkpoint, its training data and validation metrics."""

    checkpoint: str
    checkpoint_sha256: str
    variant: str
    training_data: str
    training_split: str
    val_metrics: dict[str, float] = field(default_factory=dict)  # e.g. "k6.minfde", "ns.k6.minfde"
    train_command: str = ""
    decode_lanes: int = 0  # lanes the graph decodes per agent, most probable first (0: every candidate lane)


@dataclass(frozen=True)
class ModelScope:
    """What a model was trained for, and so what the runtime may give it (see the module docstring).

    classes: object classes training took as targets; min_history: observed steps (of the OBS_STEPS window)
    every target had; max_lanes: candidate lanes per agent in training (`--max-lanes`); velocities: the rule
    of VELOCITY_RULES its inputs' velocities followed (`--velocities`); lane_horizon_s: the time at the agent's
    speed its candidate lanes covered ahead (`--lane-horizon`).
    """

    classes: tuple[str, ...] = TARGET_CLASSES
    min_history: int = MIN_MODEL_HISTORY
    max_lanes: int = MAX_LANES
    velocities: str = "given"
    lane_horizon_s: float = LANE_HORIZON_S

    def __post_init__(self) -> None:
        if not isinstance(self.classes, tuple) or not self.classes or not all(isinstance(c, str) and c for c in self.classes):
            raise ValueError(f"classes must be a non-empty list of class names, got {list(self.classes)!r}")
        if isinstance(self.min_history, bool) or not isinstance(self.min_history, int) or not 1 <= self.min_history <= OBS_STEPS:
            raise ValueError(f"min_history must be an integer in [1, {OBS_STEPS}], got {self.min_history!r}")
        if isinstance(self.max_lanes, bool) or not isinstance(self.max_lanes, int) or self.max_lanes < 1:
            raise ValueError(f"max_lanes must be an integer >= 1, got {self.max_lanes!r}")
        if self.velocities not in VELOCITY_RULES:
            raise ValueError(f"velocities must be one of {', '.join(VELOCITY_RULES)}, got {self.velocities!r}")
        if isinstance(self.lane_horizon_s, bool) or not isinstance(self.lane_horizon_s, (int, float)) or not self.lane_horizon_s > 0:
            raise ValueError(f"lane_horizon_s must be a number of seconds > 0, got {self.lane_horizon_s!r}")

    @classmethod
    def from_meta(cls, meta: dict) -> "ModelScope":
        """The scope a checkpoint's meta records (`edge-pred train`), defaults for what it lacks."""
        default = cls()
        return cls(classes=_tuple(meta.get("classes", default.classes)),
                   min_history=meta.get("min_history", default.min_history),
                   max_lanes=meta.get("max_lanes", default.max_lanes),
                   velocities=meta.get("velocities", default.velocities),
                   lane_horizon_s=meta.get("lane_horizon_s", default.lane_horizon_s))


def _tuple(value):
    """A JSON list (or a tuple) as a tuple; anything else as it is, for ModelScope to refuse."""
    return tuple(value) if isinstance(value, (list, tuple)) else value


@dataclass
class Manifest:
    """Everything a consumer needs to trust and feed `model_file` (a name in the manifest's folder)."""

    model_file: str
    sha256: str
    size_bytes: int
    opset: int
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    feature_contract_version: int
    provenance: Provenance
    torch_version: str
    onnx_version: str
    exported_at: str  # ISO 8601, UTC
    rewrites: list[str] = field(default_factory=list)  # export-time graph rewrites (same outputs, fewer FLOPs)
    code_version: str = "unknown"  # git describe of the model code that was traced (the graph freezes it)
    # what the model was trained for (ModelScope; the defaults for a manifest written before these fields)
    classes: list[str] = field(default_factory=lambda: list(TARGET_CLASSES))
    min_history: int = MIN_MODEL_HISTORY
    max_lanes: int = MAX_LANES
    velocities: str = "given"
    lane_horizon_s: float = LANE_HORIZON_S

    @property
    def scope(self) -> ModelScope:
        """classes, min_history, max_lanes, velocities and lane_horizon_s as a ModelScope (validated: ValueError
        when out of range)."""
        return ModelScope(_tuple(self.classes), self.min_history, self.max_lanes, self.velocities, self.lane_horizon_s)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str) -> "Manifest":
        raw = json.loads(text)
        return cls(
            **{
                **raw,
                "inputs": [TensorSpec(**spec) for spec in raw["inputs"]],
                "outputs": [TensorSpec(**spec) for spec in raw["outputs"]],
                "provenance": Provenance(**raw["provenance"]),
            }
        )


def manifest_path_for(model_path: str | Path) -> Path:
    """The manifest beside a model file."""
    return Path(model_path).parent / MANIFEST_NAME


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_manifest(model_path: str | Path) -> Manifest:
    """The manifest beside model_path, parsed; ManifestError when missing or malformed."""
    path = manifest_path_for(model_path)
    try:
        manifest = Manifest.from_json(path.read_text())
    except FileNotFoundError as exc:
        raise ManifestError(f"no manifest beside {model_path}: expected {path}") from exc
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ManifestError(f"malformed manifest {path}: {exc}") from exc
    try:
        manifest.scope  # validates classes, min_history, max_lanes and velocities
    except (TypeError, ValueError) as exc:
        raise ManifestError(f"malformed manifest {path}: {exc}") from None
    return manifest


def verify_manifest(model_path: str | Path) -> Manifest:
    """Check model_path against its manifest and return the manifest.

    Raises ManifestError (missing/malformed manifest, another file's manifest, unexpected input or output
    names), ModelIntegrityError (sha256 mismatch) or FeatureContractMismatch.
    """
    model_path = Path(model_path)
    manifest = load_manifest(model_path)
    if manifest.model_file != model_path.name:
        raise ManifestError(f"{manifest_path_for(model_path)} describes {manifest.model_file!r}, not {model_path.name!r}")
    if not model_path.is_file():
        raise ManifestError(f"model file {model_path} does not exist")
    actual = file_sha256(model_path)
    if actual != manifest.sha256:
        size = model_path.stat().st_size
        raise ModelIntegrityError(
            f"refusing {model_path}: sha256 {actual} ({size} bytes) does not match its manifest's "
            f"{manifest.sha256} ({manifest.size_bytes} bytes); the file was modified, truncated or replaced"
        )
    if manifest.feature_contract_version != FEATURE_CONTRACT_VERSION:
        raise FeatureContractMismatch(
            f"{model_path} was exported for feature contract {manifest.feature_contract_version}, "
            f"this code builds version {FEATURE_CONTRACT_VERSION}: re-export the model"
        )
    names = (tuple(s.name for s in manifest.inputs), tuple(s.name for s in manifest.outputs))
    if names != (MODEL_INPUTS, MODEL_OUTPUTS):
        raise ManifestError(f"{model_path} has inputs/outputs {names}, expected {(MODEL_INPUTS, MODEL_OUTPUTS)}")
    return manifest
