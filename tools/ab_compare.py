"""A/B of two commits with one of the repository's benchmark tools: runs alternate on the same machine.

    .venv/bin/python tools/ab_compare.py BEFORE AFTER [--runs 6] [--keys lanes,total] -- profile_frame [tool args]

Each commit is unpacked with `git archive` into a temporary folder (one folder when both name the same
commit); a side that names a folder holding `tools/` (a worktree, uncommitted changes included) is used as
it is. The tool (`tools/<name>.py` of that tree) is run from there with this Python, `--json FILE` added,
`runs` times per side, BEFORE then AFTER in turn, so that the machine's load hits both alike. A tool
started from its tree imports that tree's `edge_pred`, and so do the processes it starts with
`python -m edge_pred.cli` (the tree is their working folder and first on PYTHONPATH). Prints the load
average at the start of every run, then one row per number of the tools' JSON (flattened paths; `--keys`:
only paths containing one of these words): the median over the runs of each side and its range; for other
values (a digest of the outputs, say) the distinct values of each side's runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def unpack(commit: str, folder: Path) -> Path:
    """The tree of commit, unpacked into folder (created)."""
    folder.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    return folder


def resolve(commit: str) -> str:
    """The commit's full hash."""
    return subprocess.run(["git", "-C", str(REPO), "rev-parse", commit], check=True, capture_output=True, text=True).stdout.strip()


def is_worktree(side: str) -> bool:
    """Whether side names a folder of the repository's layout rather than a commit."""
    return (Path(side) / "tools").is_dir()


def trees(before: str, after: str, tmp: Path) -> dict[str, Path]:
    """{'before': folder, 'after': folder}: worktrees as they are, commits unpacked; one folder when both sides
    are the same (the second side's runs then reuse numba's cache)."""
    key = {side: str(Path(side).resolve()) if is_worktree(side) else resolve(side) for side in (before, after)}
    folders: dict[str, Path] = {}
    for name, side in (("before", before), ("after", after)):
        if key[side] not in folders:
            folders[key[side]] = Path(side).resolve() if is_worktree(side) else unpack(side, tmp / name)
    return {"before": folders[key[before]], "after": folders[key[after]]}


def run_tool(tree: Path, tool: str, args: list[str], out: Path) -> dict:
    """One run of tree's tools/<tool>.py with --json out; its JSON, with `exit_code` added. A tool that
    wrote its JSON but found its goals missed (exit code 1, as soak.py does) is a measurement like another."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    command = [sys.executable, str(tree / "tools" / f"{tool}.py"), *args, "--json", str(out)]
    done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True)
    if done.returncode not in (0, 1) or not out.exists():
        raise SystemExit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return {**json.loads(out.read_text()), "exit_code": done.returncode}


def flatten(value, prefix: str = "") -> dict[str, object]:
    """{'a.b.0.c': leaf} of nested dicts and lists."""
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return {prefix: value}
    out: dict[str, object] = {}
    for key, item in items:
        out.update(flatten(item, f"{prefix}.{key}" if prefix else str(key)))
    return out


def summary_rows(runs: dict[str, list[dict]], keys: list[str]) -> list[str]:
    """Markdown rows: per numeric path, median (min to max) of each side; per other value, the runs' values
    (one when all runs agree)."""
    flat = {side: [flatten(r) for r in results] for side, results in runs.items()}
    paths = [p for p in flat["before"][0] if not keys or any(k in p for k in keys)]
    rows = ["| value | before: median (min to max) | after: median (min to max) |", "|---|---|---|"]
    for path in paths:
        values = {side: [f.get(path) for f in flats] for side, flats in flat.items()}
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for vs in values.values() for v in vs):
            cells = [f"{statistics.median(vs):.4g} ({min(vs):.4g} to {max(vs):.4g})" for vs in values.values()]
            rows.append(f"| {path} | {cells[0]} | {cells[1]} |")
        else:
            cells = [", ".join(dict.fromkeys(map(str, vs))) for vs in values.values()]
            rows.append(f"| {path} | {cells[0]} | {cells[1]} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before")
    parser.add_argument("after")
    parser.add_argument("--runs", type=int, default=6, help="runs of each commit (default 6)")
    parser.add_argument("--keys", default="", help="comma-separated words: only JSON paths containing one")
    parser.add_argument("tool", help="a tools/ script that takes --json FILE, e.g. profile_frame, bench_serve")
    parser.add_argument("tool_args", nargs=argparse.REMAINDER, help="its arguments (after --)")
    args = parser.parse_args()
    tool_args = args.tool_args[1:] if args.tool_args[:1] == ["--"] else args.tool_args
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory(prefix="ab_") as tmp:
        folders = trees(args.before, args.after, Path(tmp))
        for i in range(args.runs):
            for side, tree in folders.items():
                load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
                print(f"run {i + 1} {side} ({getattr(args, side)}), load average {load}", flush=True)
                runs[side].append(run_tool(tree, args.tool, tool_args, Path(tmp) / f"{side}-{i}.json"))
    print(f"load average at the end {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"{args.tool} {' '.join(tool_args)}: {args.runs} runs of {args.before} (before) and {args.after} (after)")
    print("\n".join(summary_rows(runs, [k for k in args.keys.split(",") if k])))


if __name__ == "__main__":
    main()
