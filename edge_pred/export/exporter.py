"""`edge-pred export`: a trained checkpoint -> one self-contained ONNX file + manifest, validated.

The graph holds the whole inference path (trajectory and lane encoders, lane attention, interaction,
the decoder over every candidate lane or the `decode_lanes` most probable ones, lane probabilities) with
symbolic agents (A), lanes (L) and neighbours (M) axes. Top-K selection and the Gaussian draws for missing
modes stay out of the graph, in numpy (`edge_pred.prediction.select_modes`): they are data-dependent
control flow (how many valid hypotheses an agent has decides how many modes are drawn, from which
hypothesis, with a seeded RNG), which ONNX expresses poorly and ONNX Runtime would not speed up, and
keeping them in one numpy function means torch, ONNX Runtime and the runtime select modes identically by
construction.

`edge-pred export --check MODEL.onnx [--checkpoint C]` runs the validation alone (`edge_pred.export.check`).
"""

from __future__ import annotations

import argparse
import logging
import warnings
from datetime import datetime, timezone
from pathlib import Path

from edge_pred.contract import FEATURE_CONTRACT_VERSION, MODEL_INPUTS
from edge_pred.export import DEFAULT_OPSET
from edge_pred.export.check import INPUT_AXES, CheckReport, assert_symbolic_axes, check_model_file, graph_axes
from edge_pred.export.manifest import (
    MODEL_OUTPUTS,
    Manifest,
    ModelScope,
    Provenance,
    TensorSpec,
    file_sha256,
    load_manifest,
    manifest_path_for,
)

log = logging.getLogger(__name__)

# Example sizes for tracing: distinct and >= 2, so no axis is specialised to 1 or merged with another.
EXAMPLE_SIZES = {"A": 3, "L": 4, "M": 5}


def example_inputs():
    """Torch tensors shaped by EXAMPLE_SIZES, in MODEL_INPUTS order, with valid masks and indices."""
    import torch

    from edge_pred.export.check import ValidationCase, case_inputs

    case = ValidationCase("trace", EXAMPLE_SIZES["A"], EXAMPLE_SIZES["L"], EXAMPLE_SIZES["M"], lane_counts="ragged")
    inputs = case_inputs(case)
    return tuple(torch.from_numpy(inputs[name]) for name in MODEL_INPUTS)


def dynamic_shapes() -> dict[str, dict[int, object]]:
    """torch.export Dims for every symbolic axis of INPUT_AXES, one Dim per axis name."""
    from torch.export import Dim

    dims = {name: Dim(name, min=1) for name in EXAMPLE_SIZES}
    return {
        name: {axis: dims[size] for axis, size in enumerate(axes) if isinstance(size, str)}
        for name, axes in INPUT_AXES.items()
    }


def strip_debug_metadata(model) -> None:
    """Drop the exporter's per-node doc strings and metadata (source lines, fx nodes), in place."""
    graphs = [model.graph]
    while graphs:
        graph = graphs.pop()
        graph.doc_string = ""
        del graph.metadata_props[:]
        for value in list(graph.input) + list(graph.output) + list(graph.value_info):
            del value.metadata_props[:]
        for node in graph.node:
            node.doc_string = ""
            del node.metadata_props[:]
            graphs.extend(attr.g for attr in node.attribute if attr.HasField("g"))
            graphs.extend(sub for attr in node.attribute for sub in attr.graphs)


def drop_unused_optional_outputs(model) -> list[str]:
    """Unname every node output that no node reads, the graph does not return and the op's schema marks optional
    (the LSTM nodes' Y of every step, of which the graph reads only Y_h), in place, so that ONNX Runtime neither
    allocates nor writes it; the names dropped. Only the top-level graph (this export has no subgraphs)."""
    import onnx

    graph = model.graph
    read = {name for node in graph.node for name in node.input} | {value.name for value in graph.output}
    opsets = {o.domain or "ai.onnx": o.version for o in model.opset_import}
    dropped = []
    for node in graph.node:
        domain = node.domain or "ai.onnx"
        if domain != "ai.onnx" or not onnx.defs.has(node.op_type):
            continue
        schema = onnx.defs.get_schema(node.op_type, opsets[domain])
        for index, name in enumerate(node.output):
            if name and name not in read and index < len(schema.outputs) and schema.outputs[index].option == \
                    onnx.defs.OpSchema.FormalParameterOption.Optional:
                node.output[index] = ""
                dropped.append(name)
        while node.output and not node.output[-1]:
            node.output.pop()
    kept = [value for value in graph.value_info if value.name not in set(dropped)]
    del graph.value_info[:]
    graph.value_info.extend(kept)
    return dropped


def to_onnx(torch_model, opset: int = DEFAULT_OPSET, rewrite: bool = True):
    """(onnx.ModelProto of the model's inference path with symbolic A, L, M (asserted), no debug metadata
    and no unread optional output (`drop_unused_optional_outputs`), the names of the rewrites applied).
    rewrite: apply `edge_pred.export.rewrite.export_rewrites`
    (False: the model as trained)."""
    import torch

    from edge_pred.export.rewrite import CUSTOM_TRANSLATIONS, export_rewrites

    if opset < 18:
        raise ValueError(f"opset {opset} < 18: the dynamo exporter and this contract need opset 18 or newer")
    exported, rewrites = export_rewrites(torch_model) if rewrite else (torch_model.eval(), [])
    for chatty in ("onnx_ir", "onnxscript"):  # one INFO line per rewritten node otherwise
        logging.getLogger(chatty).setLevel(logging.WARNING)
    with warnings.catch_warnings():
        # "The axis name: A will not be used, since it shares the same shape constraints": A stays A.
        warnings.filterwarnings("ignore", message=".*axis name.*will not be used", category=UserWarning)
        warnings.filterwarnings("ignore", message=".*were assigned during export", category=UserWarning)  # LSTM flat weights
        warnings.filterwarnings("ignore", category=FutureWarning)  # torch.export internals
        program = torch.onnx.export(
            exported,
            example_inputs(),
            dynamo=True,
            dynamic_shapes=dynamic_shapes(),
            custom_translation_table=CUSTOM_TRANSLATIONS,
            input_names=list(MODEL_INPUTS),
            output_names=list(MODEL_OUTPUTS),
            opset_version=opset,
            external_data=False,
            verbose=False,
        )
    model = program.model_proto
    strip_debug_metadata(model)
    drop_unused_optional_outputs(model)
    assert_symbolic_axes(model)
    return model, rewrites


def tensor_specs(model, names: tuple[str, ...]) -> list[TensorSpec]:
    """Name, dtype and shape (symbolic names kept) of graph inputs or outputs, in `names` order."""
    import onnx

    shapes = graph_axes(model)
    values = {v.name: v for v in list(model.graph.input) + list(model.graph.output)}
    return [
        TensorSpec(
            name=name,
            dtype=onnx.helper.tensor_dtype_to_np_dtype(values[name].type.tensor_type.elem_type).name,
            shape=list(shapes[name]),
        )
        for name in names
    ]


def flat_metrics(metrics: dict, prefix: str = "") -> dict[str, float]:
    """{"k6": {"minfde": 0.9}} -> {"k6.minfde": 0.9}: a nested metrics report as dotted numeric keys."""
    flat = {}
    for key, value in metrics.items():
        if isinstance(value, dict):
            flat.update(flat_metrics(value, f"{prefix}{key}."))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            flat[f"{prefix}{key}"] = float(value)
    return flat


def provenance(checkpoint: Path, meta: dict, config) -> Provenance:
    """Training data, split and validation metrics ("k6.minfde", "ns.k6.minfde", ...) from a checkpoint's meta,
    the variant and the decoded lanes from its (export-time) LaneAttentionConfig."""
    data = meta.get("data", "unknown")
    return Provenance(
        checkpoint=str(checkpoint),
        checkpoint_sha256=file_sha256(checkpoint),
        variant=config.variant,
        decode_lanes=config.decode_lanes,
        training_data=", ".join(data) if isinstance(data, list) else str(data),
        training_split=str(meta.get("train_split", meta.get("split", "unknown"))),
        val_metrics={**flat_metrics(meta.get("val", {})), **flat_metrics(meta.get("val_ns", {}), "ns.")},
        train_command=str(meta.get("command", "")),
    )


def code_version() -> str:
    """`git describe --always --dirty` of the code that traced the graph, "unknown" outside a git checkout."""
    import subprocess

    try:
        done = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=10, check=True)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return done.stdout.strip()


def write_model(model, out: Path, source: Provenance, rewrites: list[str], scope: ModelScope) -> Manifest:
    """Save the ModelProto as one file and its manifest beside it (with the scope the model was trained for:
    classes, min_history, max_lanes, velocities, lane_horizon_s); return the manifest."""
    import onnx
    import torch

    version = code_version()  # before the files are written: a re-export into the checkout would mark it dirty
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, str(out), save_as_external_data=False)
    manifest = Manifest(
        model_file=out.name,
        sha256=file_sha256(out),
        size_bytes=out.stat().st_size,
        opset=next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")),
        inputs=tensor_specs(model, MODEL_INPUTS),
        outputs=tensor_specs(model, MODEL_OUTPUTS),
        feature_contract_version=FEATURE_CONTRACT_VERSION,
        provenance=source,
        torch_version=torch.__version__,
        onnx_version=onnx.__version__,
        exported_at=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        rewrites=rewrites,
        code_version=version,
        classes=list(scope.classes),
        min_history=scope.min_history,
        max_lanes=scope.max_lanes,
        velocities=scope.velocities,
        lane_horizon_s=scope.lane_horizon_s,
    )
    manifest_path_for(out).write_text(manifest.to_json())
    return manifest


def export_checkpoint(
    checkpoint: Path, out: Path, opset: int = DEFAULT_OPSET, rewrite: bool = True, decode_lanes: int | None = None
) -> CheckReport:
    """Export, write the manifest (the checkpoint meta's classes, min_history, max_lanes, velocities and
    lane_horizon_s copied into it, `edge_pred.export.manifest`'s defaults for a checkpoint without them), then validate the written
    file against the checkpoint's unmodified torch model (decode_lanes, when given, replaces the checkpoint's
    setting in both)."""
    from edge_pred.model.checkpoint import load_checkpoint

    torch_model, _, meta = load_checkpoint(checkpoint)
    if decode_lanes is not None:
        torch_model = with_decode_lanes(torch_model, decode_lanes)
    model, rewrites = to_onnx(torch_model, opset, rewrite)
    manifest = write_model(model, out, provenance(checkpoint, meta, torch_model.config), rewrites, ModelScope.from_meta(meta))
    log.info("wrote %s (%d bytes, sha256 %s) and %s", out, manifest.size_bytes, manifest.sha256, manifest_path_for(out))
    return check_model_file(out, torch_model)


def with_decode_lanes(torch_model, decode_lanes: int):
    """The model set to decode the `decode_lanes` most probable lanes (0: all), its config validated."""
    from dataclasses import replace

    torch_model.config = replace(torch_model.config, decode_lanes=decode_lanes)
    return torch_model


def reference_checkpoint(model_path: Path, given: Path | None) -> Path | None:
    """The checkpoint to compare against: --checkpoint, else the manifest's when that file exists."""
    if given is not None:
        return given
    recorded = Path(load_manifest(model_path).provenance.checkpoint)
    return recorded if recorded.is_file() else None


def reference_model(model_path: Path, checkpoint: Path):
    """The checkpoint's torch model set up as the manifest of model_path says the graph was exported
    (decode_lanes), the reference the graph is compared with."""
    from edge_pred.model.checkpoint import load_checkpoint

    return with_decode_lanes(load_checkpoint(checkpoint)[0], load_manifest(model_path).provenance.decode_lanes)


def check_only(model_path: Path, checkpoint: Path | None) -> CheckReport:
    """Validate an existing model file; compare with torch when torch and a checkpoint are available."""
    from edge_pred.errors import ManifestError

    try:
        checkpoint = reference_checkpoint(model_path, checkpoint)
    except ManifestError:
        checkpoint = None  # check_model_file reports the manifest problem itself
    torch_model = None
    try:
        if checkpoint is not None:
            torch_model = reference_model(model_path, checkpoint)
    except ImportError:
        log.warning("torch is not installed: ONNX Runtime outputs are checked, not compared with torch")
    report = check_model_file(model_path, torch_model)
    if checkpoint is None:
        report.skipped.append("no checkpoint (give --checkpoint, or keep the manifest's checkpoint file)")
    return report


def print_report(report: CheckReport) -> None:
    print(report.table())
    for line in report.problems + [p for c in report.cases for p in (f"{c.case.name}: {q}" for q in c.problems)]:
        print(f"FAIL {line}")
    for line in report.skipped:
        print(f"SKIPPED {line}")
    print(f"{report.model_path}: {'PASSED' if report.passed else 'FAILED'} "
          f"(sha256 {'matches' if report.sha256_ok else 'DOES NOT MATCH'} the manifest, {len(report.cases)} cases)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from edge_pred.errors import InvalidModelError

    if args.check is None and args.checkpoint is None:
        raise SystemExit("edge-pred export: give --checkpoint PATH (to export) or --check MODEL.onnx")
    try:
        if args.check:
            report = check_only(args.check, args.checkpoint)
        else:
            report = export_checkpoint(args.checkpoint, args.out, args.opset, not args.plain, args.decode_lanes)
    except InvalidModelError as exc:
        print(f"FAIL {exc}")
        return 1
    print_report(report)
    return 0 if report.passed else 1
