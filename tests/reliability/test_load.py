"""Load, by tools/soak.py's short mode: 20 s at 10 Hz x 64 moving objects, then 4 s bursts of 20 Hz and of
256 objects. Pinned in CI: every frame accounted for, memory flat, the bursts degrade by rule (duplicates
at 20 Hz, the fallback beyond 64 agents), on both interfaces of serve (with `autoware`, TrackedObjects over
rmw_zenoh's wire: 256 objects are about 277 kB of CDR a frame). Latency and deadline misses depend on the
machine: they are measured by the long mode on a known machine (docs/RELIABILITY.md), not asserted on a
shared CI runner."""

from __future__ import annotations

from tests.reliability.test_faults import run_tool


def test_a_short_soak_accounts_for_every_frame_with_flat_memory(tmp_path, cv_model, interface):
    report = run_tool("soak.py", tmp_path, "--model", str(cv_model), "--interface", interface, timeout_s=300)
    steady, burst20, burst256 = report["phases"]
    assert report["exit_code"] == 0 and report["interface"] == interface
    for phase in report["phases"]:
        assert phase["unaccounted"] == 0 and sum(phase["statuses"].values()) == phase["sent"], phase
    # at 10 Hz every steady frame is predicted, or superseded by a newer one while serve was busy (stale, by
    # rule: a loaded runner's doing, so a few are allowed); never a duplicate, late or malformed frame
    assert set(steady["statuses"]) <= {"predicted", "stale"}, steady["statuses"]
    assert steady["statuses"].get("predicted", 0) >= 0.95 * steady["sent"], steady["statuses"]
    assert burst20["statuses"].get("duplicate", 0) >= 0.4 * burst20["sent"]  # two frames per 10 Hz step
    assert burst256["fallback_objects_mean"] >= 256 - 64  # over max_agents: constant velocity
    memory = report["memory"]
    assert memory["serve_growth_mb"] <= report["memory_bound_mb"] and memory["writer_growth_mb"] <= report["memory_bound_mb"], memory
