"""Faults, by the short modes of the tools that measure them for docs/RELIABILITY.md: kill -9 and SIGTERM
during a 10 Hz run (tools/kill_test.py), a full log disk (tools/disk_full.py), each on both interfaces of
serve (with `autoware`, the client publishes TrackedObjects over rmw_zenoh's wire and the log is a ROS 2 bag)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.runtime.conftest import REPO


def run_tool(name: str, tmp_path, *args: str, timeout_s: float = 240.0) -> dict:
    out = tmp_path / f"{name}.json"
    result = subprocess.run([sys.executable, str(REPO / "tools" / name), "--short", "--json", str(out), *args],
                            capture_output=True, text=True, timeout=timeout_s)
    assert out.exists(), result.stdout + result.stderr
    return json.loads(out.read_text())


def test_kill_9_loses_at_most_the_last_second_and_sigterm_loses_nothing(tmp_path, interface):
    report = run_tool("kill_test.py", tmp_path, "--interface", interface)
    by_mode = {t["mode"]: t for t in report["trials"]}
    assert set(by_mode) == {"kill9-group", "kill9-serve", "sigterm"}
    for trial in report["trials"]:
        assert trial["sent_before_kill"] >= 20 and trial["missing_beyond_margin"] == [], trial
    assert by_mode["kill9-group"]["exit_code"] == -9 and by_mode["kill9-group"]["recovered_files"] == 1
    assert by_mode["kill9-group"]["lost_window_ms"] <= 1000.0
    assert by_mode["kill9-serve"]["recovered_files"] == 0 and by_mode["kill9-serve"]["finished_files"] >= 1
    sigterm = by_mode["sigterm"]
    assert sigterm["exit_code"] == 0 and sigterm["reported_not_logged"] == [] and sigterm["recovered_files"] == 0
    assert all(t["profiles"] == ["ros2" if interface == "autoware" else ""] for t in report["trials"])  # recovered too
    assert report["interface"] == interface and report["passed"]


def user_namespaces_work() -> bool:
    return subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode == 0 if shutil.which("unshare") else False


@pytest.mark.skipif(not user_namespaces_work(), reason="no unprivileged user + mount namespaces here: no private tmpfs")
def test_a_full_log_disk_never_stops_predicting_and_logging_resumes_when_room_returns(tmp_path, interface):
    report = run_tool("disk_full.py", tmp_path, "--interface", interface)
    frames = report["frames_per_phase"]
    predicted = report["predicted_per_phase"]  # every frame predicted, or superseded and counted (busy CPU)
    assert 3 * frames - sum(predicted.values()) <= report["stale_dropped"] <= 2, json.dumps(report)
    assert min(predicted.values()) >= frames - report["stale_dropped"], json.dumps(report)
    errors = report["log_errors_at_end_of"]
    assert errors["room"] == 0 and errors["full"] > 0, json.dumps(report)  # the failure shows in serve's diagnostics
    assert report["finished_files"] >= 1 and report["missing_after_room"] == [], json.dumps(report)
    assert report["sent_after_room_plus_resume"] > 0, json.dumps(report)
    assert report["interface"] == interface and report["passed"], json.dumps(report)


FAILING_RECORDER = textwrap.dedent(
    """
    import json, os, resource, sys, time
    from pathlib import Path
    from edge_pred.runtime.recorder import LogTopics, McapRecorder, RosTopics, Rotation
    _, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, hard))  # a write past 300 kB fails (EFBIG)
    ros = RosTopics("/tracked", "/predicted") if sys.argv[2] == "autoware" else None  # a ROS 2 bag, as serve's
    topics = LogTopics("edge_pred/perception/objects", "edge_pred/prediction/objects", "edge_pred/diagnostics", ros)
    recorder = McapRecorder(Path(sys.argv[1]), topics, {}, {}, Rotation(10**9, 3600.0, 0.05), scene=False)
    failed = []
    for i in range(80):
        try:
            recorder.write("tracked" if ros else "perception", os.urandom(16_000), time.time_ns(), i)  # 16 kB, incompressible
        except OSError:
            failed.append(i)
        if i == 40:
            resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))  # room again
        time.sleep(0.05)
    recorder.close()
    print(json.dumps({"failed": failed, "files": [str(f) for f in recorder.files]}))
    """
)


def test_a_recorder_whose_writes_fail_drops_counts_and_resumes_in_a_new_file(tmp_path, interface):
    """The disk-full rule without a tmpfs (RLIMIT_FSIZE in a child process): runs where namespaces do not."""
    from mcap.reader import make_reader

    result = subprocess.run([sys.executable, "-c", FAILING_RECORDER, str(tmp_path), interface], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    failed, files = report["failed"], [Path(f) for f in report["files"]]
    assert failed and max(failed) < 60 and len(files) >= 2  # failures, then a retry that worked
    with open(files[-1], "rb") as stream:
        sequences = [m.sequence for _, _, m in make_reader(stream).iter_messages(log_time_order=False)]
    assert sequences and sequences[-1] == 79 and set(range(max(failed) + 1, 80)) <= set(sequences)
