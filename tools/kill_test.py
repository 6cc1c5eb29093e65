"""Kill serve during a 10 Hz run and count what its MCAP log kept.

    .venv/bin/python tools/kill_test.py [--trials 10] [--objects 2] [--model M] [--interface autoware] [--json FILE]
    .venv/bin/python tools/kill_test.py --short   # CI: one trial per mode

Modes, each trial after a random 2..5 s of 10 Hz frames:
- `kill9-group`: SIGKILL to serve and its writer child at once (a crash of the whole service); the file is
  left unfinished and `edge-pred log recover` rewrites it. Pass: every frame published more than 1 s
  before the kill is in the recovered file.
- `kill9-serve`: SIGKILL to serve alone; its writer child notices and finishes the file by itself.
  Same pass rule, without recovery.
- `sigterm`: SIGTERM while frames keep coming; serve finishes the log. Pass: the file is finished and holds
  every frame serve reported in its diagnostics, and every frame published 0.2 s or more before the signal.
Few objects are the hard case: the log's chunks then fill slowly and only the flush timer (log.flush_s)
puts them on disk; with 16 objects and the scene view on, every frame fills a chunk and is on disk at once.
`lost_window_ms`: kill time minus the publish time of the newest frame such that it and every earlier one
are in the log (what the kill cost, in time). `--interface autoware`: serve speaks TrackedObjects /
PredictedObjects over rmw_zenoh's wire and logs a ROS 2 bag, which must stay one after recovery (`profiles`).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from edge_pred.runtime.tracks import STEP_NS  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from serve_harness import WIRES, Client, ServeProcess, Traffic, default_model, finished, logged_seqs, model_label, paced  # noqa: E402

MODES = ("kill9-group", "kill9-serve", "sigterm")
MAX_LOSS_S = 1.0
SIGTERM_MARGIN_S = 0.2


def readable_files(log_dir: Path, folder: Path, wait_s: float) -> tuple[list[Path], int]:
    """The log's files, finished (waiting up to wait_s for a writer that finishes them) or recovered."""
    deadline = time.monotonic() + wait_s
    files = sorted(log_dir.glob("serve-*.mcap"))
    while time.monotonic() < deadline and not all(finished(f) for f in files):
        time.sleep(0.2)
    out, recovered = [], 0
    for path in files:
        if not finished(path):
            fixed = folder / f"recovered-{path.name}"
            subprocess.run([sys.executable, "-m", "edge_pred.cli", "log", "recover", str(path), "-o", str(fixed)],
                           check=True, capture_output=True)
            path, recovered = fixed, recovered + 1
        out.append(path)
    return out, recovered


def profile(path: Path) -> str:
    with open(path, "rb") as stream:
        return make_reader(stream).get_header().profile


def trial(mode: str, model: Path, objects: int, seed: int, folder: Path, wire) -> dict:
    rng = random.Random(seed)
    run_s = rng.uniform(2.0, 5.0)
    traffic, stamp0 = Traffic(objects, seed), time.time_ns()
    with ServeProcess(folder, model, "--budget-ms", "1000", wire=wire) as serve, Client(serve.zenoh_config, wire) as client:
        start = time.monotonic()
        kill_ns = 0
        for seq in paced(10.0, int((run_s + 1.0) * 10)):
            if not kill_ns and time.monotonic() - start >= run_s:
                kill_ns = time.time_ns()
                if mode == "kill9-group":
                    os.killpg(serve.process.pid, signal.SIGKILL)
                else:
                    serve.process.send_signal(signal.SIGKILL if mode == "kill9-serve" else signal.SIGTERM)
                if mode != "sigterm":
                    break
            client.send(seq, traffic.objects(seq), stamp0 + seq * STEP_NS)
        code = serve.stop(None, timeout_s=60)  # the mode's signal was sent: a second SIGTERM could land after serve's handler
    files, recovered = readable_files(serve.log_dir, folder, 0.0 if mode == "kill9-group" else 20.0)
    logged = logged_seqs(files, client)
    before = sorted(s for s, t in client.sent.items() if t < kill_ns)
    contiguous = next((i for i, s in enumerate(before) if s not in logged), len(before))
    newest_kept_ns = client.sent[before[contiguous - 1]] if contiguous else stamp0
    margin_s = SIGTERM_MARGIN_S if mode == "sigterm" else MAX_LOSS_S
    missing = [s for s in before if client.sent[s] < kill_ns - margin_s * 1e9 and s not in logged]
    reported = {d["source_seq"] for _, d in client.heard.diagnostics if d.get("source_seq") is not None}
    result = {
        "mode": mode, "seed": seed, "run_s": round(run_s, 2), "exit_code": code, "sent_before_kill": len(before),
        "logged": len(logged), "recovered_files": recovered, "finished_files": sum(finished(f) for f in files),
        "lost_window_ms": round((kill_ns - newest_kept_ns) / 1e6, 1), "missing_beyond_margin": missing,
        "reported_not_logged": sorted(reported - logged), "profiles": sorted({profile(f) for f in files}),
    }
    result["passed"] = not missing and (mode != "sigterm" or (code == 0 and not result["reported_not_logged"] and not recovered))
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10, help="trials per mode")
    parser.add_argument("--short", action="store_true", help="one trial per mode (CI)")
    parser.add_argument("--objects", type=int, default=2, help="moving objects per frame (few: the worst case)")
    parser.add_argument("--model", type=Path, help="ONNX model (default: the export, else the fixture model)")
    parser.add_argument("--interface", choices=sorted(WIRES), default="edge_pred", help="what serve speaks (default: %(default)s)")
    parser.add_argument("--json", type=Path, help="write the trials as JSON")
    args = parser.parse_args()
    trials = 1 if args.short else args.trials
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model or default_model(Path(tmp) / "model")
        for mode in MODES:
            for k in range(trials):
                folder = Path(tmp) / f"{mode}-{k}"
                folder.mkdir()
                results.append(trial(mode, model, args.objects, k * len(MODES) + MODES.index(mode), folder, WIRES[args.interface]))
                print(json.dumps(results[-1]), flush=True)
    report = {"model": model_label(model), "interface": args.interface, "trials": results,
              "load_average": os.getloadavg(), "passed": all(r["passed"] for r in results)}
    for mode in MODES:
        windows = [r["lost_window_ms"] for r in results if r["mode"] == mode]
        print(f"{mode}: {sum(r['passed'] for r in results if r['mode'] == mode)}/{len(windows)} passed, "
              f"lost window max {max(windows)} ms, mean {sum(windows) / len(windows):.0f} ms")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
