"""Every error edge-pred raises on purpose, one class per kind of bad input, each message naming what is wrong.

Each is caught by name where it is handled (a command that cannot start says why and exits 2; a malformed
frame is counted and dropped). A model's errors (ManifestError, InvalidModelError) are not ValueError, so
that a caller's `except ValueError` around its own parsing never hides a model that fails its checks.
"""

from __future__ import annotations


class MapError(ValueError):
    """A lane map that cannot be used; the message names the lane and the problem."""


class SceneError(ValueError):
    """A scene file or frame that cannot be read; the message names the file and element."""


class MalformedFrame(ValueError):
    """A received payload that is not a usable frame; `reason` says why (counted, logged, dropped)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class ConfigError(ValueError):
    """A serve configuration that cannot be used; the message names the field."""


class ManifestError(Exception):
    """The manifest is missing, unreadable, or does not describe the model beside it."""


class ModelIntegrityError(ManifestError):
    """The model file's sha256 differs from its manifest's: the file was changed, truncated or replaced."""


class FeatureContractMismatch(ManifestError):
    """The model was exported for another FEATURE_CONTRACT_VERSION than this code builds."""


class ModelLoadError(ValueError):
    """ONNX Runtime cannot open the model file (truncated, not ONNX, unsupported operators)."""


class InvalidModelError(Exception):
    """The file is not a usable model: unreadable or truncated ONNX, failed checker, wrong axes."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be used with this code (wrong feature contract, missing fields)."""
