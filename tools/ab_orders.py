"""The change between two commits from two `tools/ab_compare.py` outputs, one in each order of the sides.

    .venv/bin/python tools/ab_compare.py A B --runs 3 -- profile_frame ... > ab.txt
    .venv/bin/python tools/ab_compare.py B A --runs 3 -- profile_frame ... > ab_swapped.txt
    .venv/bin/python tools/ab_orders.py ab.txt ab_swapped.txt [--ending .mean] [--difference 'outside=total - session.run']

The side that runs second in a pair can read faster or slower for no fault of its code, so a change is read
from both orders: per numeric row whose path ends with `--ending`, A's and B's values (each the median over
its runs, as ab_compare prints them) averaged over the two outputs, and the change as the geometric mean of
the two outputs' B / A ratios. `--difference 'NAME=X - Y'` adds, per prefix that has both, the row
`PREFIX.NAME` = `PREFIX.X` - `PREFIX.Y` of the same runs (the work outside the model: the frame less
`session.run`). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

ROW = re.compile(r"^\| (\S+) \| (-?[\d.e+-]+) \([^)]*\) \| (-?[\d.e+-]+) \([^)]*\) \|$")


def read_medians(text: str) -> dict[str, tuple[float, float]]:
    """{path: (before, after)} of an ab_compare output's numeric rows (their medians)."""
    rows = {}
    for line in text.splitlines():
        match = ROW.match(line.strip())
        if match:
            rows[match[1]] = (float(match[2]), float(match[3]))
    return rows


def add_difference(rows: dict[str, tuple[float, float]], name: str, minuend: str, subtrahend: str, ending: str) -> None:
    """rows[PREFIX.name + ending] = rows[PREFIX.minuend + ending] - rows[PREFIX.subtrahend + ending], each side,
    for every PREFIX holding both."""
    tail = f".{minuend}{ending}"
    for path in [p for p in rows if p.endswith(tail)]:
        prefix = path[: -len(tail)]
        other = rows.get(f"{prefix}.{subtrahend}{ending}")
        if other is not None:
            rows[f"{prefix}.{name}{ending}"] = (rows[path][0] - other[0], rows[path][1] - other[1])


def both_orders(ab: dict[str, tuple[float, float]], ba: dict[str, tuple[float, float]],
                ending: str) -> list[tuple[str, float, float, float]]:
    """(path, A, B, B / A) per path in both outputs that ends with ending: A and B averaged over the two orders,
    the ratio the geometric mean of the two (NaN where a side is 0)."""
    out = []
    for path, (a1, b1) in ab.items():
        if not path.endswith(ending) or path not in ba:
            continue
        b2, a2 = ba[path]
        ratio = math.sqrt(b1 / a1 * b2 / a2) if a1 and a2 else math.nan
        out.append((path, (a1 + a2) / 2, (b1 + b2) / 2, ratio))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ab", type=Path, help="ab_compare A B's output")
    parser.add_argument("ba", type=Path, help="ab_compare B A's output (the same tool and arguments)")
    parser.add_argument("--ending", default=".mean", help="rows whose path ends so (default .mean)")
    parser.add_argument("--difference", action="append", default=[], metavar="NAME=X - Y", help="a derived row, per prefix")
    args = parser.parse_args()
    ab, ba = read_medians(args.ab.read_text()), read_medians(args.ba.read_text())
    for spec in args.difference:
        name, _, terms = spec.partition("=")
        minuend, _, subtrahend = terms.partition(" - ")
        if not (name and minuend and subtrahend):
            parser.error(f"--difference {spec!r}: give 'NAME=X - Y'")
        for rows in (ab, ba):
            add_difference(rows, name, minuend, subtrahend, args.ending)
    print("| value | A | B | change |\n|---|---|---|---|")
    for path, a, b, ratio in both_orders(ab, ba, args.ending):
        change = "-" if math.isnan(ratio) else f"{(ratio - 1) * 100:+.0f}%"
        print(f"| {path} | {a:.4g} | {b:.4g} | {change} |")


if __name__ == "__main__":
    main()
