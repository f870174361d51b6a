"""What `cell build --live` costs: the main job (`cell build --twin --seed S`, perception in every
scan) built side by side in one run without --live, with --live and no viewer, with one viewer
reading every channel, and with one viewer that subscribes to everything and never reads; build
time and the recorder's CPU (its own threads, the live sink's logging included) per row, and
the ratios to the row without --live (goal: under 5 % slower with a viewer).

    python -m cell.bench.live [--seed 1] [--repeats 1] [--json]
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
import threading
import time

MODES = ("off", "live", "live + viewer", "live + stalled viewer")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _viewer(port: int, read: bool, stop: threading.Event, counts: dict):
    from cell.bench.live_viewer import Viewer
    try:
        v = Viewer.when_up("127.0.0.1", port, wait=120)
    except (ConnectionError, OSError):
        return
    try:
        v.wait_for_topics(["/scene", "/tf"], timeout=30)
        v.subscribe([c["topic"] for c in v.channels.values()])
        while not stop.is_set():
            if not read:                          # subscribed, never reads: the server must drop, not wait
                stop.wait(0.1)
                continue
            try:
                kind, _ = v.next()
            except (ConnectionError, OSError):
                return
            counts[kind] = counts.get(kind, 0) + 1
    finally:
        v.close()


def one(mode: str, seed: int, out_dir) -> dict:
    from cell.core.paths import default_policy
    from cell.core.tasks import HEADLINE, TaskConfig, task_from_seed
    from cell.runtime.build import BuildOptions, run_build
    scene = task_from_seed(seed, TaskConfig(n_choices=(HEADLINE["n_blocks"],), gap_range=HEADLINE["gap_range"]))
    port = _free_port() if mode != "off" else None
    stop, counts, viewer = threading.Event(), {}, None
    if mode in ("live + viewer", "live + stalled viewer"):
        viewer = threading.Thread(target=_viewer, args=(port, mode == "live + viewer", stop, counts), daemon=True)
        viewer.start()
    t0 = time.perf_counter()
    r = run_build(scene, BuildOptions(policy=default_policy(None), seed=seed, live=port, display=None,
                                      out=str(out_dir / f"{mode.replace(' ', '-').replace('+', 'and')}-{seed}.mcap")))
    wall = time.perf_counter() - t0
    stop.set()
    if viewer is not None:
        viewer.join(timeout=10)
    return dict(mode=mode, seed=seed, build_s=wall, recorder_cpu_s=r.recorder_cpu_s, messages=r.recorded_messages,
                verified=r.verified, fault=r.report.fault, viewer_messages=counts.get("message", 0))


def main(argv=None) -> int:
    import tempfile
    from pathlib import Path
    ap = argparse.ArgumentParser(prog="python -m cell.bench.live", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=1, help="rounds over the four rows (interleaved)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.repeats < 1 or a.seed < 0:
        print("--repeats: at least 1; --seed: 0 or more", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for _ in range(a.repeats):
            for mode in MODES:
                rows.append(one(mode, a.seed, Path(d)))
                if not a.json:
                    r = rows[-1]
                    print(f"{mode:22s} build {r['build_s']:6.1f} s  recorder CPU {r['recorder_cpu_s']:5.2f} s  "
                          f"{r['messages']} messages  viewer got {r['viewer_messages']}"
                          f"{'' if r['verified'] else '  NOT VERIFIED'}{'  fault: ' + r['fault'] if r['fault'] else ''}",
                          flush=True)
    base = [r for r in rows if r["mode"] == "off"]
    summary = {}
    for mode in MODES:
        rs = [r for r in rows if r["mode"] == mode]
        summary[mode] = dict(build_s=sum(r["build_s"] for r in rs) / len(rs),
                             recorder_cpu_s=sum(r["recorder_cpu_s"] for r in rs) / len(rs),
                             build_ratio=sum(r["build_s"] for r in rs) / sum(r["build_s"] for r in base),
                             recorder_cpu_ratio=(sum(r["recorder_cpu_s"] for r in rs) /
                                                 max(1e-9, sum(r["recorder_cpu_s"] for r in base))))
    if not a.json:
        for mode, s in summary.items():
            print(f"{mode:22s} x{s['build_ratio']:.3f} build time, x{s['recorder_cpu_ratio']:.2f} recorder CPU")
    print(json.dumps(dict(bench="live", seed=a.seed, repeats=a.repeats, summary=summary, rows=rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
