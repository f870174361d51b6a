"""`cell replay FILE`: summary, perception (what the camera saw, its error where a truth is
known) and timeline of a recorded run; --twin re-drives the twin."""
from __future__ import annotations

import json

from cell.core.errors import UsageError
from cell.runtime.replay import read_recording, replay_in_twin, summary, timeline


def add_args(p):
    p.add_argument("file", metavar="FILE", help="a recording (.mcap), e.g. recordings/20260101-120000-cell0.mcap")
    p.add_argument("--twin", action="store_true",
                   help="rebuild the twin from the first scene, play the recorded arm commands and "
                        "compare the final block positions with the recorded ones")
    p.add_argument("--limit", type=int, default=200, help="timeline lines to print (default 200; 0: none)")
    p.add_argument("--json", action="store_true", help="last line: one JSON object")
    p.add_argument("--live", type=int, nargs="?", const=8765, metavar="PORT",
                   help="serve the recording to the Foxglove app at its recorded pace (WebSocket, default 8765)")
    p.add_argument("--live-host", default="127.0.0.1", metavar="ADDR", help="the address --live listens on")
    p.add_argument("--speed", type=float, default=1.0, help="with --live: playback speed (default 1)")


def run(args) -> int:
    if args.limit < 0:
        raise UsageError(f"--limit: 0 or more lines, got {args.limit}")
    rec = read_recording(args.file)
    if not rec.channels:
        raise UsageError(f"replay: {args.file} holds no readable messages"
                         + (f" ({rec.problem})" if rec.problem else ""))
    if args.live is not None:
        return _live(args)
    s = summary(rec)
    events = timeline(rec)
    if rec.problem:
        print(f"note: {args.file} is damaged ({rec.problem}); showing the {s['messages']} messages that could be read")
    v = s["final_verdict"]
    print(f"recording: {args.file}: {s['duration_s']:.3f} s, {s['messages']} messages"
          f"{'' if rec.complete else ' (incomplete)'}")
    print(f"stages: {' -> '.join(s['stages']) if s['stages'] else '(no status messages)'}")
    verdict = "none" if v is None else f"{'success' if v['success'] else 'no bridge'} at step {v['step']}"
    print(f"final verdict: {verdict}")
    if s["designers"]:
        print("instructions by designer: " + ", ".join(f"{d} {n}" for d, n in s["designers"].items()))
    print("channels:")
    width = max((len(t) for t in s["channels"]), default=0)
    for topic, n in s["channels"].items():
        print(f"  {topic:<{width}}  {n:>7}  {rec.schemas.get(topic, '')}")
    if s.get("perception"):
        _print_perception(s["perception"])
    if args.limit:
        print("timeline:")
        for t, kind, text in events[:args.limit]:
            print(f"  {t:+9.3f} s  {kind:<11} {text}")
        if len(events) > args.limit:
            print(f"  ... {len(events) - args.limit} more events (--limit)")
    out = dict(s, timeline=[{"t": t, "kind": k, "text": x} for t, k, x in events])
    if args.twin:
        res = replay_in_twin(rec)
        print(f"twin: {res['commands']} recorded arm commands replayed, "
              f"max block divergence {res['max_divergence_cm']:.2f} cm from the last recorded scene")
        out["twin"] = res
    if args.json:
        print(json.dumps(out))
    return 0


def _mm(st: dict, first: str, second: str, unit: str) -> str:
    a, b = st.get(first), st.get(second)
    return (f"{'-' if a is None else f'{a:.1f}'} {first} / {'-' if b is None else f'{b:.1f}'} {second} {unit}")


def _print_perception(p: dict):
    """Per scan: captures, blocks, the lowest confidence and the error against the truth."""
    tot = p["totals"]
    print(f"perception: {tot['scans']} perception scan(s), {tot['captures']} capture(s)")
    for row in p["scans"]:
        parts = [f"{row['captures']} capture(s)"]
        if "blocks" in row:
            conf = row.get("confidence_min")
            parts.append(f"{row['blocks']} blocks" + ("" if conf is None else f", confidence >= {conf:.2f}"))
        if "centre_mm" in row:
            parts.append(f"centre {_mm(row['centre_mm'], 'max', 'median', 'mm')}, "
                         f"angle {_mm(row['angle_deg'], 'max', 'median', 'deg')}, "
                         f"length {_mm(row['length_mm'], 'max', 'median', 'mm')}, "
                         f"missing {', '.join(map(str, row['missing'])) or 'none'}")
        print(f"  step {row['step']}: " + "; ".join(parts))
    if tot["compared"]:
        print(f"  all {tot['compared']} compared scan(s): centre {_mm(tot['centre_mm'], 'median', 'p95', 'mm')}, "
              f"angle {_mm(tot['angle_deg'], 'median', 'p95', 'deg')}, "
              f"length {_mm(tot['length_mm'], 'median', 'p95', 'mm')}, {tot['missing']} missing block(s)")


def _live(args) -> int:
    import math

    from cell.cli.common import check_address
    from cell.runtime.live import LiveView, check_port
    if not (math.isfinite(args.speed) and args.speed > 0):
        raise UsageError(f"--speed: a positive number, got {args.speed}")
    check_address(args.live_host, "--live-host")
    check_port(args.live_host, args.live)
    view = LiveView(args.live, args.live_host)
    print(f"replay: serving {args.file} on ws://{args.live_host}:{view.port} (Foxglove: open a connection "
          f"there; layout docs/foxglove-layout.json); Ctrl-C stops", flush=True)
    try:
        n = view.play(args.file, args.speed)
    finally:
        view.close()
    print(f"replay: {n} messages served")
    return 0
