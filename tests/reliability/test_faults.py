"""Faults, by the short modes of the tools that measure them for docs/RELIABILITY.md: kill -9 and SIGTERM
during a 10 Hz run (tools/kill_test.py)."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.runtime.conftest import REPO


def run_tool(name: str, tmp_path, *args: str, timeout_s: float = 240.0) -> dict:
    out = tmp_path / f"{name}.json"
    result = subprocess.run([sys.executable, str(REPO / "tools" / name), "--short", "--json", str(out), *args],
                            capture_output=True, text=True, timeout=timeout_s)
    assert out.exists(), result.stdout + result.stderr
    return json.loads(out.read_text())


def test_kill_9_loses_at_most_the_last_second_and_sigterm_loses_nothing(tmp_path):
    report = run_tool("kill_test.py", tmp_path)
    by_mode = {t["mode"]: t for t in report["trials"]}
    assert set(by_mode) == {"kill9-group", "kill9-serve", "sigterm"}
    for trial in report["trials"]:
        assert trial["sent_before_kill"] >= 20 and trial["missing_beyond_margin"] == [], trial
    assert by_mode["kill9-group"]["exit_code"] == -9 and by_mode["kill9-group"]["recovered_files"] == 1
    assert by_mode["kill9-group"]["lost_window_ms"] <= 1000.0
    assert by_mode["kill9-serve"]["recovered_files"] == 0 and by_mode["kill9-serve"]["finished_files"] >= 1
    sigterm = by_mode["sigterm"]
    assert sigterm["exit_code"] == 0 and sigterm["reported_not_logged"] == [] and sigterm["recovered_files"] == 0
    assert report["passed"]
