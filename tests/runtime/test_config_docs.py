"""The config's field metadata (`_field(default, doc, low, high, choices)` in edge_pred/runtime/config.py) is
the one source of its documentation: runtime/serve.toml, runtime/serve-autoware.toml and the README's table
must say what it says.

The rule, for each field `section.key`, with `text` = its doc, then `; range LOW..HIGH` when it is bounded
(numbers as Python's `g` format writes them):
- serve.toml: in `[section]`, every field in the dataclass's order and no other key, each on a line
  `key = DEFAULT   # text`, DEFAULT written as TOML (`"..."` strings and paths, `true`/`false`, Python's repr
  of numbers). A long `text` goes on in comment lines indented past column 0 right below; a comment line at
  column 0 is a free note (what this file's value means, the file's header).
- serve-autoware.toml: the same, with the values of AUTOWARE_DIFFERS instead of the defaults, and its
  header names exactly those (`what differs: [interface] kind, [zenoh] config`).
- README.md, section README_HEADING: one table row per field in the same order, `| \\`section.key\\` |
  \\`DEFAULT\\` | text |`.
Further, a field with choices names each choice in its doc, and a path relative to the working directory
(from_cwd) says "working directory".

`python tests/runtime/test_config_docs.py` prints the README table and the serve.toml lines the metadata
gives (paste them after changing a doc).
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import MISSING, fields
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from edge_pred.runtime.config import ServeConfig  # noqa: E402

README_HEADING = "### `runtime/serve.toml`: every field"
AUTOWARE_DIFFERS = {("interface", "kind"): "autoware", ("zenoh", "config"): "zenoh-autoware.json5"}
KEY_LINE = re.compile(r"^(\w+) = (.*?)\s+# (.*)$")
CONTINUATION = re.compile(r"^\s+# (.*)$")


def specs() -> list[tuple[str, object]]:
    """(section, dataclass field) of every config field, in the order of ServeConfig."""
    out = []
    for section in fields(ServeConfig):
        assert section.default_factory is not MISSING
        out += [(section.name, spec) for spec in fields(section.default_factory())]
    return out


def number(value: float) -> str:
    return str(value) if isinstance(value, int) else f"{value:g}"


def text(spec) -> str:
    """What serve.toml's comment and the README's row say of a field."""
    low, high = spec.metadata["low"], spec.metadata["high"]
    return spec.metadata["doc"] + (f"; range {number(low)}..{number(high)}" if low is not None else "")


def literal(value) -> str:
    """A value as serve.toml writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(str(value))


def parse_toml_docs(path: Path) -> tuple[dict[str, list[tuple[str, str, str]]], list[str]]:
    """{section: [(key, value text, comment text)]} of a serve.toml, and its column-0 comment lines."""
    sections: dict[str, list[tuple[str, str, str]]] = {}
    notes, current = [], None
    for number_, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        if line.startswith("#"):
            notes.append(line)
            continue
        if (header := re.fullmatch(r"\[(\w+)\]", line)) is not None:
            current = sections.setdefault(header[1], [])
            continue
        if (more := CONTINUATION.match(line)) is not None:
            assert current, f"{path.name}:{number_}: a continuation comment without a key line above it"
            key, value, comment = current[-1]
            current[-1] = (key, value, f"{comment} {more[1]}")
            continue
        key_line = KEY_LINE.match(line)
        assert key_line and current is not None, f"{path.name}:{number_}: not `key = value   # doc` in a [section]: {line!r}"
        current.append((key_line[1], key_line[2], key_line[3].strip()))
    return sections, notes


def check_toml(path: Path, differs: dict[tuple[str, str], object]) -> list[str]:
    """Every disagreement of a serve.toml with the metadata, as readable lines (none: it agrees)."""
    sections, _ = parse_toml_docs(path)
    problems = []
    expected_sections = [section.name for section in fields(ServeConfig)]
    if list(sections) != expected_sections:
        problems.append(f"{path.name}: sections {list(sections)}, the config's are {expected_sections}")
    for name in expected_sections:
        want = [spec for section, spec in specs() if section == name]
        have = sections.get(name, [])
        if [key for key, _, _ in have] != [spec.name for spec in want]:
            problems.append(f"{path.name} [{name}]: keys {[key for key, _, _ in have]}, the config's {[s.name for s in want]}")
        for key, value, comment in have:
            spec = next((spec for spec in want if spec.name == key), None)
            if spec is None:
                continue
            default = differs.get((name, key), spec.default)
            if value != literal(default):
                problems.append(f"{path.name} {name}.{key} = {value}, expected {literal(default)}")
            if comment != text(spec):
                problems.append(f"{path.name} {name}.{key}: the comment\n    {comment!r}\n  is not the metadata's\n    {text(spec)!r}")
    return problems


def readme_rows() -> list[str]:
    return [f"| `{section}.{spec.name}` | `{literal(spec.default)}` | {text(spec)} |" for section, spec in specs()]


def readme_table(readme: str) -> list[str]:
    """The table rows of README_HEADING's section (header and separator left out)."""
    assert README_HEADING in readme, f"README.md has no section {README_HEADING!r}"
    section = readme.split(README_HEADING, 1)[1].split("\n#", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    return rows[2:]


def test_serve_toml_writes_every_field_with_its_default_and_its_doc():
    assert check_toml(REPO / "runtime" / "serve.toml", {}) == []


def test_serve_autoware_toml_differs_only_where_its_header_says():
    path = REPO / "runtime" / "serve-autoware.toml"
    assert check_toml(path, AUTOWARE_DIFFERS) == []
    _, notes = parse_toml_docs(path)
    said = " ".join(notes)
    named = ", ".join(f"[{section}] {key}" for section, key in AUTOWARE_DIFFERS)
    assert f"what differs: {named}" in said, f"serve-autoware.toml's header must say `what differs: {named}`"


def test_the_readme_table_lists_every_field_with_its_default_and_its_doc():
    have, want = readme_table((REPO / "README.md").read_text()), readme_rows()
    assert [row.split("|")[1].strip() for row in have] == [row.split("|")[1].strip() for row in want], "fields or their order"
    for got, expected in zip(have, want):
        assert got == expected


@pytest.mark.parametrize(("section", "spec"), specs(), ids=[f"{section}.{spec.name}" for section, spec in specs()])
def test_each_doc_names_what_the_field_accepts(section, spec):
    assert spec.metadata["doc"] and "|" not in spec.metadata["doc"], "a doc is needed, and no | (it is a table cell)"
    for choice in spec.metadata["choices"] or ():
        assert choice in spec.metadata["doc"], f"{section}.{spec.name}'s doc does not name the choice {choice!r}"
    if spec.metadata["from_cwd"]:
        assert "working directory" in spec.metadata["doc"]


def test_the_check_finds_a_changed_comment_a_changed_default_and_a_missing_key(tmp_path):
    shipped = (REPO / "runtime" / "serve.toml").read_text()
    cases = {
        "comment": shipped.replace("# ONNX Runtime intra-op threads", "# ONNX Runtime threads", 1),
        "default": shipped.replace("budget_ms = 50.0 ", "budget_ms = 40.0 ", 1),
        "missing": "\n".join(line for line in shipped.splitlines() if not line.startswith("queue =")),
    }
    for name, changed in cases.items():
        assert changed != shipped, name
        path = tmp_path / f"{name}.toml"
        path.write_text(changed)
        assert check_toml(path, {}), name


if __name__ == "__main__":
    print("| field | default | what it is |\n|---|---|---|")
    print("\n".join(readme_rows()))
    print()
    for section, spec in specs():
        print(f"[{section}] {spec.name} = {literal(spec.default)}   # {text(spec)}")
