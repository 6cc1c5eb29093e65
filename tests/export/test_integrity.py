"""A changed or truncated model file is refused with a clear, named error."""

from __future__ import annotations

import argparse
import json
import shutil

import pytest

from edge_pred.cli import export_arguments
from edge_pred.errors import FeatureContractMismatch, InvalidModelError, ManifestError, ModelIntegrityError
from edge_pred.export import exporter as export
from edge_pred.export.check import load_onnx, run_checker
from edge_pred.export.manifest import verify_manifest


@pytest.fixture
def model_copy(exported_tiny, tmp_path):
    """A private copy of the tiny export (model + manifest) that a test may damage."""
    for name in ("lane_attention.onnx", "manifest.json"):
        shutil.copy(exported_tiny.model_path.parent / name, tmp_path / name)
    return tmp_path / "lane_attention.onnx"


def _check_command(model_path, checkpoint=None) -> int:
    parser = argparse.ArgumentParser()
    export_arguments(parser)
    argv = ["--check", str(model_path)] + (["--checkpoint", str(checkpoint)] if checkpoint else [])
    return export.run(parser.parse_args(argv))


def test_an_intact_copy_verifies_and_passes_the_check_command(model_copy, exported_tiny, capsys):
    assert verify_manifest(model_copy).model_file == "lane_attention.onnx"
    assert _check_command(model_copy, exported_tiny.checkpoint) == 0
    assert "PASSED" in capsys.readouterr().out


def test_one_changed_byte_is_refused_by_the_sha256_check(model_copy, exported_tiny, capsys):
    data = bytearray(model_copy.read_bytes())
    data[len(data) // 2] ^= 0x01
    model_copy.write_bytes(bytes(data))
    with pytest.raises(ModelIntegrityError, match=r"refusing .*lane_attention.onnx: sha256 .* does not match its manifest"):
        verify_manifest(model_copy)
    assert _check_command(model_copy, exported_tiny.checkpoint) == 1
    assert "DOES NOT MATCH" in capsys.readouterr().out


def test_a_truncated_model_is_refused_by_the_manifest_and_by_the_loader(model_copy, capsys):
    size = model_copy.stat().st_size
    model_copy.write_bytes(model_copy.read_bytes()[: size // 3])
    with pytest.raises(ModelIntegrityError, match=f"{size // 3} bytes.*{size} bytes"):
        verify_manifest(model_copy)
    with pytest.raises(InvalidModelError, match="not a readable ONNX model"):
        load_onnx(model_copy)
    with pytest.raises(InvalidModelError):
        run_checker(model_copy)
    assert _check_command(model_copy) == 1
    assert "FAIL" in capsys.readouterr().out


def test_a_missing_or_foreign_manifest_is_refused(model_copy):
    renamed = model_copy.with_name("other.onnx")
    model_copy.rename(renamed)
    with pytest.raises(ManifestError, match="describes 'lane_attention.onnx', not 'other.onnx'"):
        verify_manifest(renamed)
    (renamed.parent / "manifest.json").unlink()
    with pytest.raises(ManifestError, match="no manifest beside"):
        verify_manifest(renamed)


def test_a_model_for_another_feature_contract_is_refused(model_copy):
    manifest_path = model_copy.parent / "manifest.json"
    raw = json.loads(manifest_path.read_text())
    raw["feature_contract_version"] += 1
    manifest_path.write_text(json.dumps(raw))
    with pytest.raises(FeatureContractMismatch, match="re-export the model"):
        verify_manifest(model_copy)
