"""Recorder overhead on a real twin build: the same build (scripted designer, motion low
level, ground-truth scans, seed 3) with and without the recorder, alternated, CPU time of
this process (all threads). `python bench/recorder_overhead_build.py [repeats]`"""
import json
import sys
import tempfile
import time

from cell.build import run_build
from cell.paths import DEFAULT_TELEPORT_POLICY
from cell.tasks import task_from_seed, TaskConfig, HEADLINE


def one(record, out):
    scene = task_from_seed(3, TaskConfig(n_choices=(7,), gap_range=HEADLINE["gap_range"]))
    c0, w0 = time.process_time(), time.perf_counter()
    r = run_build(scene, str(DEFAULT_TELEPORT_POLICY), designer="scripted", display=None, record=record,
                  out=out, scan="ground_truth", seed=3)
    assert r.verified
    return time.process_time() - c0, time.perf_counter() - w0


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    res = {True: [], False: []}
    with tempfile.TemporaryDirectory() as d:
        for k in range(n):
            for rec in (False, True):
                res[rec].append(one(rec, f"{d}/r{k}.mcap"))
    cpu = {r: min(x[0] for x in v) for r, v in res.items()}
    wall = {r: min(x[1] for x in v) for r, v in res.items()}
    print(json.dumps(dict(repeats=n, cpu_s=dict(without=cpu[False], with_=cpu[True]),
                          wall_s=dict(without=wall[False], with_=wall[True]),
                          cpu_overhead_pct=100 * (cpu[True] / cpu[False] - 1),
                          wall_overhead_pct=100 * (wall[True] / wall[False] - 1))))


if __name__ == "__main__":
    main()
