"""The log disk fills up while serve runs at 10 Hz, then room returns.

    .venv/bin/python tools/disk_full.py [--phase-s 10] [--model M] [--interface autoware] [--json FILE]
    .venv/bin/python tools/disk_full.py --short   # CI: 4 s per phase

The log folder is a 32 MiB tmpfs, mounted in a private user + mount namespace (`unshare -rm`: no root
needed where unprivileged user namespaces are allowed; the tool re-runs itself inside one). Phases of 16
moving objects at 10 Hz: `room` (logging works), `full` (a filler file takes every free byte of the
tmpfs), `room-again` (the filler is deleted). Pass: every frame of every phase is predicted, by its
prediction or by serve's diagnostics heard (or, at most MAX_STALE of them, superseded by a newer frame
while serve was busy and counted as stale); serve's diagnostics count log errors during `full` only
(`log_errors`); after room returns, logging resumes in a new file by itself, and that file, finished at
SIGTERM, holds every frame sent more than RESUME_S after the filler went away. `--interface autoware`:
serve speaks TrackedObjects / PredictedObjects over rmw_zenoh's wire and its log is a ROS 2 bag.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_harness import (  # noqa: E402
    WIRES, Client, ServeProcess, Traffic, default_model, finish_report, finished, logged_seqs, model_label, paced,
)

from edge_pred.runtime.recorder import RETRY_S  # noqa: E402
from edge_pred.runtime.tracks import STEP_NS  # noqa: E402

INSIDE = "EDGE_PRED_DISK_FULL_NAMESPACE"
TMPFS_SIZE = "32m"
RESUME_S = RETRY_S + 0.5
MAX_STALE = 2  # frames a busy CI machine may let a newer frame supersede (counted drops, not losses)


def fill(folder: Path) -> int:
    """Write a filler file until the file system is full; its size in bytes."""
    written, block = 0, b"\0" * 65536
    with open(folder / "filler", "wb", buffering=0) as handle:
        while True:
            try:
                written += handle.write(block)
            except OSError:
                return written


def last_counter(client: Client, name: str, seqs: range | None = None) -> int:
    """Serve's counter `name` as its diagnostics last reported it (for frames in seqs); -1 if never heard."""
    counts = [d["counters"][name] for _, d in client.heard.diagnostics if seqs is None or d.get("source_seq") in seqs]
    return max(counts, default=-1)


def run_inside(args: argparse.Namespace, tmp: Path) -> dict:
    disk = tmp / "disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE}", "tmpfs", str(disk)], check=True)
    model = args.model or default_model(tmp / "model")
    traffic, stamp0, per_phase = Traffic(16), time.time_ns(), int(args.phase_s * 10)
    phases, freed_ns, filler = {}, 0, 0
    with (ServeProcess(tmp, model, "--log-dir", str(disk / "logs"), "--budget-ms", "1000", wire=WIRES[args.interface]) as serve,
          Client(serve.zenoh_config, serve.wire) as client):
        for k, name in enumerate(("room", "full", "room-again")):
            if name == "full":
                filler = fill(disk)
            if name == "room-again":
                (disk / "filler").unlink()
                freed_ns = time.time_ns()
            first = k * per_phase
            for i in paced(10.0, per_phase):
                client.send(first + i, traffic.objects(first + i), stamp0 + (first + i) * STEP_NS)
            phases[name] = range(first, first + per_phase)
        time.sleep(1.0)
        code = serve.stop()
        heard = client.predicted_seqs()
        # serve's own word as well: zenoh drops a sample under congestion (default CongestionControl.DROP)
        predicted = heard | {d["source_seq"] for _, d in client.heard.diagnostics if d["status"] == "predicted"}
        errors = {name: last_counter(client, "log_errors", seqs) for name, seqs in phases.items()}
        stale = max(last_counter(client, "stale"), 0)
    files = sorted((disk / "logs").glob("serve-*.mcap"))
    done = [f for f in files if finished(f)]
    logged = logged_seqs(done[-1:], client) if done else set()
    after_room = [s for s in phases["room-again"] if client.sent[s] > freed_ns + RESUME_S * 1e9]
    subprocess.run(["umount", str(disk)], check=True)
    report = {
        "model": model_label(model), "interface": args.interface, "tmpfs": TMPFS_SIZE, "phase_s": args.phase_s, "filler_bytes": filler, "exit_code": code,
        "predicted_per_phase": {name: len(predicted & set(seqs)) for name, seqs in phases.items()}, "frames_per_phase": per_phase,
        "prediction_not_heard": sorted(predicted - heard),  # predicted by serve's diagnostics, its sample lost
        "stale_dropped": stale,  # superseded by a newer frame while serve was busy (freshest-frame rule), counted
        "log_errors_at_end_of": errors, "files": len(files), "finished_files": len(done),
        "last_file_frames": len(logged), "sent_after_room_plus_resume": len(after_room),
        "missing_after_room": sorted(set(after_room) - logged),
    }
    report["passed"] = bool(
        code == 0 and 3 * per_phase - sum(report["predicted_per_phase"].values()) <= stale <= MAX_STALE
        and all(v >= per_phase - stale for v in report["predicted_per_phase"].values())
        and errors["room"] == 0 and errors["full"] > 0 and errors["room-again"] - errors["full"] <= RESUME_S * 10 * 2
        and done and done[-1] == files[-1] and not report["missing_after_room"] and after_room)
    if not report["passed"]:
        report["serve_output_tail"] = serve.output.read_text().splitlines()[-15:]
    return report


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phase-s", type=float, default=10.0, help="seconds per phase")
    parser.add_argument("--short", action="store_true", help="CI: 4 s per phase")
    parser.add_argument("--model", type=Path, help="ONNX model (default: the export, else the fixture model)")
    parser.add_argument("--interface", choices=sorted(WIRES), default="edge_pred", help="what serve speaks (default: %(default)s)")
    parser.add_argument("--json", type=Path, help="write the figures as JSON")
    args = parser.parse_args()
    if args.short:
        args.phase_s = 4.0
    if not os.environ.get(INSIDE):
        if shutil.which("unshare") is None:
            print("unshare is not installed: cannot mount a private tmpfs", file=sys.stderr)
            return 3
        return subprocess.call(["unshare", "-rm", sys.executable, str(Path(__file__).resolve()), *sys.argv[1:]],
                               env={**os.environ, INSIDE: "1"})
    with tempfile.TemporaryDirectory() as tmp:
        report = run_inside(args, Path(tmp))
    return finish_report(report, args.json)


if __name__ == "__main__":
    sys.exit(main())
