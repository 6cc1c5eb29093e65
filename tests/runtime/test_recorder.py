"""MCAP log: rotation by size and age, every file self-contained, recovery of a writer killed mid-run."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.reader import make_reader

from edge_pred.cli import main
from edge_pred.data.synthetic import generate_scene
from edge_pred.runtime.recorder import METADATA_NAME, LogTopics, McapRecorder, Rotation
from edge_pred.runtime.scene_update import lane_centerlines

TOPICS = LogTopics("edge_pred/perception/objects", "edge_pred/prediction/objects", "edge_pred/diagnostics")


@pytest.fixture(scope="module")
def lane_map():
    return lane_centerlines(generate_scene(0, 0).lane_map)


def read_all(path):
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        messages = [(channel.topic, message) for _, channel, message in reader.iter_messages(log_time_order=False)]
    return metadata, messages


def test_size_rotation_gives_several_complete_files_that_keep_every_message(tmp_path, lane_map):
    recorder = McapRecorder(tmp_path, TOPICS, {"model_sha256": "abc"}, lane_map, Rotation(300_000, 3600.0, 0.5))
    for i in range(120):
        recorder.write("perception", os.urandom(8_000).hex().encode(), time.time_ns(), i)  # 16 kB, incompressible
    recorder.close()
    assert len(recorder.files) >= 3
    sequences = []
    for path in recorder.files:
        metadata, messages = read_all(path)
        assert metadata[METADATA_NAME] == {"model_sha256": "abc"}
        assert [t for t, _ in messages].count("/map") == 1  # each file carries the lanes for Foxglove
        sequences += [m.sequence for t, m in messages if t == TOPICS.perception]
        assert path.stat().st_size < 300_000 + 2 * 256 * 1024
    assert sequences == list(range(120))


def test_age_rotation_starts_a_new_file(tmp_path, lane_map):
    recorder = McapRecorder(tmp_path, TOPICS, {}, lane_map, Rotation(10**9, 0.2, 0.05), scene=False)
    recorder.write("diagnostics", b"{}", time.time_ns(), 0)
    time.sleep(0.25)
    recorder.write("diagnostics", b"{}", time.time_ns(), 1)
    recorder.write("diagnostics", b"{}", time.time_ns(), 2)
    recorder.close()
    assert len(recorder.files) == 2
    assert [m.sequence for _, m in read_all(recorder.files[1])[1]] == [2]


KILLED_RECORDER = textwrap.dedent(
    """
    import os, signal, sys, time
    import numpy as np
    from pathlib import Path
    from edge_pred.runtime.recorder import LogTopics, McapRecorder, Rotation
    topics = LogTopics("edge_pred/perception/objects", "edge_pred/prediction/objects", "edge_pred/diagnostics")
    recorder = McapRecorder(Path(sys.argv[1]), topics, {"model_sha256": "abc"}, {"1": np.array([[0.0, 0.0], [1.0, 0.0]])},
                            Rotation(10**9, 3600.0, 0.2))
    for i in range(int(sys.argv[2])):
        recorder.write("perception", b'{"seq": %d}' % i, time.time_ns(), i)
        time.sleep(0.01)
    time.sleep(0.3)
    recorder.flush_if_due()  # what the writer loop does when idle for flush_s
    recorder.write("perception", b'{"seq": -1}', time.time_ns(), 999)  # still in the open chunk
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_a_recorder_killed_before_finish_loses_only_its_last_flush_interval(tmp_path, capsys):
    result = subprocess.run([sys.executable, "-c", KILLED_RECORDER, str(tmp_path), "60"], timeout=60)
    assert result.returncode == -9
    (broken,) = tmp_path.glob("serve-*.mcap")
    fixed = tmp_path / "fixed.mcap"
    assert main(["log", "recover", str(broken), "-o", str(fixed)]) == 0
    assert "stopped at the cut" in capsys.readouterr().out
    metadata, messages = read_all(fixed)
    assert metadata[METADATA_NAME] == {"model_sha256": "abc"}
    sequences = [m.sequence for t, m in messages if t == "edge_pred/perception/objects"]
    assert sequences[:60] == list(range(60))  # every message flushed before the kill is back
    assert {t for t, _ in messages} >= {"edge_pred/perception/objects", "/map"}


KILLED_SERVE = textwrap.dedent(
    """
    import os, signal, sys, time
    import numpy as np
    from pathlib import Path
    from edge_pred.runtime.recorder import LogTopics, LogWriter, RecorderSpec, Rotation
    topics = LogTopics("edge_pred/perception/objects", "edge_pred/prediction/objects", "edge_pred/diagnostics")
    spec = RecorderSpec(Path(sys.argv[1]), topics, {"model_sha256": "abc"}, {"1": np.array([[0.0, 0.0], [1.0, 0.0]])},
                        Rotation(10**9, 3600.0, 0.2), True)
    writer = LogWriter(spec, 256)
    for i in range(50):
        writer.submit_frame(b'{"seq": %d}' % i, time.time_ns(), i, None, 0)
        writer.submit_diagnostics(b'{}', time.time_ns(), i)
    time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_when_serve_is_killed_its_writer_process_still_finishes_the_log(tmp_path):
    result = subprocess.run([sys.executable, "-c", KILLED_SERVE, str(tmp_path)], timeout=60)
    assert result.returncode == -9
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        files = list(tmp_path.glob("serve-*.mcap"))
        if files and files[0].read_bytes()[-8:] == b"\x89MCAP0\r\n":  # the closing magic: finished
            break
        time.sleep(0.2)
    metadata, messages = read_all(files[0])
    assert metadata[METADATA_NAME] == {"model_sha256": "abc"}
    assert [m.sequence for t, m in messages if t == "edge_pred/perception/objects"] == list(range(50))
    assert len([t for t, _ in messages if t == "edge_pred/diagnostics"]) == 50


def test_the_writer_process_imports_no_lane_lookup():
    """The MCAP writer child imports the recorder alone: no maps, so no numba (about 100 MB of its memory)."""
    probe = "import sys, edge_pred.runtime.recorder; print(sorted(m for m in ('numba', 'edge_pred.maps') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
