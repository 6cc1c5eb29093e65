"""Markdown rows of `edge-pred eval --json` reports, for the tables of docs/RESULTS.md.

    .venv/bin/python tools/report_rows.py [--ns] LABEL=REPORT.json [LABEL=REPORT.json ...]

One row per report (and one for its NS subset with --ns): label, n, K=1 ADE/FDE/MR, minADE6, minFDE6, MR6,
DAC, brier-minFDE6, each to three decimals as `edge-pred eval` prints them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HEADER = "| evaluated on | predictor | subset | n | ADE | FDE | MR | minADE6 | minFDE6 | MR6 | DAC | brier-minFDE6 |"


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def rows(label: str, report: dict, with_ns: bool) -> list[str]:
    """The Markdown rows of one report: all targets, then NS when asked."""
    where = report["data"].split(":", 1)[0] + f" {report['split']}"
    if report.get("holdout_locations"):
        where = "held out: " + ", ".join(report["holdout_locations"])
    out = []
    for subset, n, metrics in (("all", report["n"], report["all"]), ("NS", report["n_ns"], report["ns"]))[: 1 + with_ns]:
        k1, k6 = metrics["k1"], metrics["k6"]
        cells = [k1["ade"], k1["fde"], k1["mr"], k6["minade"], k6["minfde"], k6["mr"], k6["dac"], k6["brier_minfde"]]
        out.append(f"| {where} | {label} | {subset} | {n} | " + " | ".join(_cell(c) for c in cells) + " |")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ns", action="store_true", help="also the non-straight subset's row")
    parser.add_argument("reports", nargs="+", metavar="LABEL=REPORT.json")
    args = parser.parse_args()
    print(HEADER + "\n|" + "---|" * (HEADER.count("|") - 1))
    for item in args.reports:
        label, _, path = item.partition("=")
        print("\n".join(rows(label, json.loads(Path(path).read_text()), args.ns)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
