"""The manifest that travels beside an exported model (`export/manifest.json`), and its verification.

Torch-free and onnx-free: the runtime calls `verify_manifest` before it opens a model, and refuses a model
whose bytes do not hash to the manifest's sha256 or that was built for another feature contract.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from edge_pred.contract import FEATURE_CONTRACT_VERSION
from edge_pred.features import MODEL_INPUTS

MANIFEST_NAME = "manifest.json"
MODEL_OUTPUTS = ("mu", "sigma", "prob", "lane_index", "lane_prob")


class ManifestError(Exception):
    """The manifest is missing, unreadable, or does not describe the model beside it."""


class ModelIntegrityError(ManifestError):
    """The model file's sha256 differs from its manifest's: the file was changed, truncated or replaced."""


class FeatureContractMismatch(ManifestError):
    """The model was exported for another FEATURE_CONTRACT_VERSION than this code builds."""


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
        return Manifest.from_json(path.read_text())
    except FileNotFoundError as exc:
        raise ManifestError(f"no manifest beside {model_path}: expected {path}") from exc
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ManifestError(f"malformed manifest {path}: {exc}") from exc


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
