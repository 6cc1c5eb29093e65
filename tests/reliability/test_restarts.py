"""The perception publisher stops and comes back, and its zenoh peer restarts (a new session, its clock
set back): serve keeps running, predicts again within 2 s, and publishes nothing stale in between. On both
interfaces (with `autoware`, the restarted peer is a new ROS 2 node with a new GID and sequence numbers from 1)."""

from __future__ import annotations

import time

import pytest
from serve_harness import WIRES, Client, ServeProcess, Traffic, paced

from edge_pred.runtime.tracks import STEP_NS

FRAMES, PAUSE_S, RESUME_LIMIT_S = 20, 3.0, 2.0


def send_phase(client: Client, traffic: Traffic, first_seq: int, stamp0_ns: int) -> tuple[int, set[int]]:
    """FRAMES frames at 10 Hz from first_seq; returns the first send time (ns) and the stamps sent."""
    start_ns, stamps = time.time_ns(), set()
    for i in paced(10.0, FRAMES):
        seq = first_seq + i
        client.send(seq, traffic.objects(seq), stamp0_ns + seq * STEP_NS)
        stamps.add(stamp0_ns + seq * STEP_NS)
    time.sleep(0.5)
    return start_ns, stamps


def heard_since(client: Client, since_ns: int) -> list[tuple[int, int]]:
    """(receive time, stamp) of the predictions heard since since_ns."""
    return [(t, client.wire.prediction_stamp(raw)) for t, raw in client.heard.predictions if t >= since_ns]


def first_predicted(client: Client, since_ns: int) -> dict:
    """The diagnostics of the first frame predicted since since_ns (the fallback is not on the autoware wire)."""
    return min((d for t, d in client.heard.diagnostics if t >= since_ns and d["status"] == "predicted"), key=lambda d: d["received_ns"])


def resume_s(phase: list[tuple[int, int]], start_ns: int) -> float:
    return (min(t for t, _ in phase) - start_ns) / 1e9


@pytest.fixture
def serve(tmp_path, cv_model, interface):
    with ServeProcess(tmp_path, cv_model, "--budget-ms", "1000", wire=WIRES[interface]) as process:
        yield process


def test_serve_resumes_after_a_pause_and_a_peer_restart_without_stale_predictions(serve):
    traffic = Traffic(8)
    first = Client(serve.zenoh_config, serve.wire)
    stamp0 = time.time_ns()
    start1, stamps1 = send_phase(first, traffic, 0, stamp0)
    pause_ns = time.time_ns()
    time.sleep(PAUSE_S)
    assert heard_since(first, pause_ns) == []  # nothing published while nothing came in

    resume_seq = FRAMES
    stamp0_resumed = time.time_ns() - resume_seq * STEP_NS  # the stamps jump by the pause, as the clock did
    start2, stamps2 = send_phase(first, traffic, resume_seq, stamp0_resumed)
    phase2 = heard_since(first, start2)
    first.close()

    second = Client(serve.zenoh_config, serve.wire)  # a new zenoh peer, its clock a minute behind
    start3, stamps3 = send_phase(second, traffic, 0, stamp0 - 60 * 10**9)
    phase3 = heard_since(second, start3)
    second.close()

    assert serve.process.poll() is None
    figures = {"pause": resume_s(phase2, start2), "peer restart, clock set back": resume_s(phase3, start3)}
    print(f"resume after: {', '.join(f'{k} {v * 1e3:.0f} ms' for k, v in figures.items())}")
    assert all(v < RESUME_LIMIT_S for v in figures.values()), figures
    for phase, stamps, client, start in ((phase2, stamps2, first, start2), (phase3, stamps3, second, start3)):
        assert {stamp for _, stamp in phase} <= stamps  # only this phase's frames are predicted
        assert len(phase) >= FRAMES - 2
        diagnostics = first_predicted(client, start)
        assert diagnostics["objects"] == diagnostics["fallback_agents"] == 8  # no history kept across
    assert len({stamp for _, stamp in heard_since(first, start1)} & stamps1) >= FRAMES - 2


def test_a_late_frame_in_a_running_stream_never_resets_the_tracks_but_a_restarted_clock_does():
    """The track table's rule, after decoding: the same for both interfaces, so run once."""
    from edge_pred.runtime.messages import PerceptionFrame, PerceptionObject
    from edge_pred.runtime.tracks import TrackTable

    def frame(step: int) -> PerceptionFrame:
        return PerceptionFrame(step * STEP_NS, step, "map", [PerceptionObject("a", "vehicle", step, 0.0, 0.0, 10.0, 0.0, 4.5, 1.8)])

    table, t0 = TrackTable(drop_after_steps=10), 10**18
    for step in range(100, 106):
        table.update(frame(step), t0 + step * STEP_NS)
    received = t0 + 106 * STEP_NS
    assert table.classify(frame(95), received) == "late" and table.update(frame(95), received) is None
    assert table.counters.restarts == 0 and "a" in table.tracks
    much_later = t0 + 106 * STEP_NS + 11 * STEP_NS  # 1.1 s without a new frame, then the clock is back at step 3
    assert table.classify(frame(3), much_later) == "new"
    history = table.update(frame(3), much_later)
    assert table.counters.restarts == 1 and history.valid.sum() == 1  # a fresh track
