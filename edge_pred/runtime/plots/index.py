"""index.md of the plot folder: the replay's summary figures in one table, then every picture (relative
links, so that the folder can be moved or opened on any Markdown viewer)."""

from __future__ import annotations

from pathlib import Path


def _number(value, digits: int = 3) -> str:
    """A figure as the report has it, without trailing zeros (n/a for None)."""
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}f}".rstrip("0").rstrip(".") or "0"
    return str(value)


def summary_rows(report) -> list[tuple[str, str]]:
    """(figure, value) rows of a replay.ReplayReport."""
    k6, latency, serve, counters = report.k6, report.latency_ms, report.recorded_latency_ms, report.counters
    shares = sorted(report.stage_share.items(), key=lambda x: -x[1])
    reasons = sorted((counters.get("fallback_reasons") or {}).items(), key=lambda x: -x[1])
    return [
        ("frames received / predicted / recorded", f"{report.frames} / {report.predicted} / {report.recorded}"),
        ("replayed predictions matching the recorded ones", f"{report.matched} of {report.recorded}, max abs diff {_number(report.max_abs_diff, 6)}"),
        ("k6 minADE / minFDE (m)", f"{_number(k6.get('minade'))} / {_number(k6.get('minfde'))}"),
        ("k6 miss rate (minFDE > 2 m)", _number(k6.get("mr"))),
        ("objects scored (observed for the next 3 s)", _number(k6.get("n"))),
        ("serve latency p50 / p99 (ms)", f"{_number(serve.get('p50'), 1)} / {_number(serve.get('p99'), 1)}"),
        ("replay pipeline latency p50 / p99 (ms)", f"{_number(latency.get('p50'), 1)} / {_number(latency.get('p99'), 1)}"),
        ("replay time by stage", ", ".join(f"{stage} {share:.0%}" for stage, share in shares if share >= 0.005) or "n/a"),
        ("replay speed, x real time (pipeline / whole replay)", f"{_number(report.speed_x)} / {_number(report.overall_speed_x)}"),
        ("frames over budget in serve", _number(counters.get("over_budget_frames"))),
        ("fallback objects by reason", ", ".join(f"{reason} {n}" for reason, n in reasons) or "none"),
        ("model sha256 (replayed / recorded)", f"`{report.model_sha256[:12]}` / `{report.recorded_model_sha256[:12]}`"),
    ]


def write_index(path: Path, report, scenes: list[tuple[int, Path]], objects: dict[str, Path | None], timing: Path,
                accuracy: Path) -> Path:
    """scenes: (frame seq, picture); objects: each --plot-object id and its picture (None: not predicted)."""
    link = lambda title, p: [f"![{title}]({Path(p).relative_to(path.parent).as_posix()})", ""]
    lines = ["# Replay", "", "| figure | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in summary_rows(report)]
    lines += ["", "## Where the time went", ""] + link("timing", timing)
    lines += ["## Accuracy over the log", ""] + link("accuracy", accuracy)
    lines += ["## Scenes", ""]
    for seq, p in scenes:
        lines += [f"### frame seq {seq}", ""] + link(f"scene, frame seq {seq}", p)
    if not scenes:
        lines += ["No frame with a predicted object.", ""]
    if objects:
        lines += ["## Objects up close", ""]
        for object_id, p in objects.items():
            lines += [f"### object {object_id}", ""] + (link(f"object {object_id}", p) if p else ["Not predicted in this log.", ""])
    path.write_text("\n".join(lines).rstrip("\n") + "\n")
    return path
