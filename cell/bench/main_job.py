"""The README's main job, `cell build --twin --seed S`, with the camera in every scan (the default)
against `--ground-truth` scans (the twin's state, no camera), run alternately in one run so both
meet the same machine; prints each build's own time, the command's wall time and the ratios.

    python -m cell.bench.main_job [--seed 1] [--repeats 3] [--json]
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cell.core.paths import ROOT

_SAID = re.compile(r"bridge built and verified: (\d+) design steps.*?, ([\d.]+) s")
_STAGE = re.compile(r"^\[\s*([\d.]+) s\] step\s+\d+\s+(\w+)", re.M)


def _scan_seconds(text: str) -> float:
    """The build's time in its scan stages, from its progress lines (a stage lasts until the next)."""
    marks = [(float(t), stage) for t, stage in _STAGE.findall(text)]
    return round(sum(b[0] - a[0] for a, b in zip(marks, marks[1:]) if a[1] == "scan"), 1)


def _one(seed: int, truth: bool, out: Path) -> dict:
    cmd = [sys.executable, "-m", "cell.cli", "build", "--twin", "--seed", str(seed),
           "--out", str(out / "build.mcap"), "--png", str(out / "build.png")]
    if truth:
        cmd.append("--ground-truth")
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.monotonic() - t0
    said = p.stdout + p.stderr
    m = _SAID.search(said)
    return dict(scans="ground truth" if truth else "perception", exit=p.returncode, wall_s=round(wall, 1),
                build_s=float(m.group(2)) if m else None, steps=int(m.group(1)) if m else None,
                scan_s=_scan_seconds(said))


def run(seed: int, repeats: int) -> dict:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):
            for truth in (True, False):
                rows.append(_one(seed, truth, Path(tmp)))
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)

    def med(kind, key):
        xs = [r[key] for r in rows if r["scans"] == kind and r[key] is not None]
        return round(statistics.median(xs), 2) if xs else None

    out = dict(seed=seed, repeats=repeats, rows=rows, verified=all(r["exit"] == 0 for r in rows))
    for key in ("build_s", "wall_s", "scan_s"):
        ref, ours = med("ground truth", key), med("perception", key)
        out[key] = dict(ground_truth=ref, perception=ours,
                        ratio=round(ours / ref, 2) if ref and ours else None)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cell.bench.main_job", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3, help="builds of each kind, alternating")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        print("main_job: --repeats must be at least 1", file=sys.stderr)
        return 2
    r = run(a.seed, a.repeats)
    if a.json:
        print(json.dumps(r, indent=1))
    else:
        print(f"cell build --twin --seed {a.seed}, {a.repeats} builds of each, medians:")
        for key, name in (("build_s", "the build's time (verified builds)"), ("wall_s", "the command's wall time"),
                          ("scan_s", "its time in scans")):
            x = r[key]
            print(f"  {name}: ground truth {x['ground_truth']} s, perception {x['perception']} s, x{x['ratio']}")
        print(f"  every build verified: {'yes' if r['verified'] else 'no'}")
    return 0 if r["verified"] else 1


if __name__ == "__main__":
    sys.exit(main())
