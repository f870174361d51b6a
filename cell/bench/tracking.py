"""How far the arm lags the trajectory the driver streams: the tracking error the driver reads
every TRACK_EVERY samples (measured joints against the nearest of the last samples sent), over
planned pick-and-place motions on held-out headline tasks, at each speed asked for, in radians
and in metres off the planned sweep (every joint frame and the TCP against the nearest recent
sample). Its figures set cell/drivers/xarm.py's TRACK_TOL and CART_TRACK_TOL, which is the
planner's LINK_PAD.

    python -m cell.bench.tracking [--ip IP] [--tasks 3] [--speeds 0.3,1.0] [--json]

Without --ip an emulated xArm (cell/emulator, a fake at the hardware boundary) holding each task
is started on a loopback address and driven through the real xArm SDK; with --ip it drives that
controller (a real arm moves: clear the cell, and lay out the task, first). Gripper phases are
skipped: the arm only moves, through the scripted designer's first move and back home.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

SEED_BASE = 880_000          # held-out tasks: no benchmark or training seed lies here


def measure(tasks: int, speeds: list, ip: str | None = None) -> dict:
    from cell.core.tasks import HEADLINE, TaskConfig, task_from_seed
    from cell.drivers.xarm import CART_TRACK_TOL, TRACK_TOL
    cfg = TaskConfig(n_choices=(HEADLINE["n_blocks"],), gap_range=HEADLINE["gap_range"])
    errs = {s: [] for s in speeds}
    cart = {s: [] for s in speeds}
    moves = dict.fromkeys(speeds, 0)
    for k in range(tasks):
        scene = task_from_seed(SEED_BASE + k, cfg)
        emu = None
        if ip is None:                        # the emulated arm's world holds the same task
            from cell.emulator import XArmEmulator
            from cell.emulator.server import free_loopback
            emu = XArmEmulator(free_loopback(), scene=scene, scene_port=None).start()
        try:
            for speed in speeds:
                e, c, m = _one_task(emu.host if emu else ip, scene, speed)
                errs[speed] += e
                cart[speed] += c
                moves[speed] += m
        finally:
            if emu is not None:
                emu.close()
                emu.controller.close()
    out = {"tolerance_now": TRACK_TOL, "cartesian_tolerance_now": CART_TRACK_TOL, "speeds": {}}
    for speed in speeds:
        e, c = np.asarray(errs[speed]), np.asarray(cart[speed])
        out["speeds"][str(speed)] = dict(motions=moves[speed], reads=len(e),
                                         median=float(np.median(e)) if len(e) else None,
                                         p99=float(np.percentile(e, 99)) if len(e) else None,
                                         max=float(e.max()) if len(e) else None,
                                         cartesian_median=float(np.median(c)) if len(c) else None,
                                         cartesian_p99=float(np.percentile(c, 99)) if len(c) else None,
                                         cartesian_max=float(c.max()) if len(c) else None)
    worst = max((v["max"] for v in out["speeds"].values() if v["max"] is not None), default=None)
    # three times the worst lag seen, never under 0.01 rad: a measured joint that far off the
    # stream is no lag, the arm is somewhere it was not sent
    out["tolerance_suggested"] = None if worst is None else max(0.01, math.ceil(3 * worst / 0.005) * 0.005)
    # off the planned sweep in metres (every joint frame and the TCP): the planner's LINK_PAD
    # (= the driver's CART_TRACK_TOL) has to stay above the worst, with room to spare
    worst_c = max((v["cartesian_max"] for v in out["speeds"].values() if v["cartesian_max"] is not None), default=None)
    out["cartesian_worst"] = worst_c
    out["cartesian_margin"] = None if not worst_c else CART_TRACK_TOL / worst_c
    return out


def _one_task(ip: str, scene, speed: float) -> tuple:
    """(tracking errors, motions) of the scripted designer's first move on `scene`, planned from
    where the arm is and played motion by motion at `speed`, then back home."""
    from cell.core.config import load_config
    from cell.designer.scripted import ClosedLoop
    from cell.drivers.safety import scale_time
    from cell.drivers.xarm import XArmDriver, segments_of
    from cell.planner.service import MotionPlanner
    drv = XArmDriver(ip, fence=load_config().fence)
    drv.connect()
    errs, cart, moves = [], [], 0
    try:
        scene = scene.copy()
        scene.joints = list(drv.state().joints)
        pl, _ = ClosedLoop(scene).next(scene)
        from cell.planner.robot import LINK_PAD
        msg = MotionPlanner(seed=0, link_pad=LINK_PAD).plan(scene, pl, step=0) if pl is not None else None
        if msg is None or not msg.ok:
            return errs, cart, moves
        for seg in segments_of(msg, drv.limits):
            if seg.trajectory is not None and len(seg.trajectory) > 1:
                drv.execute(scale_time(seg.trajectory, speed))
                errs += drv.last_stats.get("track_errors", [])
                cart += drv.last_stats.get("track_cartesian", [])
                moves += 1
        drv.home()
    finally:
        drv.close()
    return errs, cart, moves


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cell.bench.tracking", description=__doc__.split("\n\n")[0])
    ap.add_argument("--ip", help="a controller to drive (default: an emulated xArm on loopback)")
    ap.add_argument("--tasks", type=int, default=3)
    ap.add_argument("--speeds", default="0.3,1.0")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        speeds = [float(x) for x in a.speeds.split(",")]
    except ValueError:
        print(f"--speeds: numbers in (0, 1] separated by commas, got {a.speeds!r}", file=sys.stderr)
        return 2
    if not all(0 < s <= 1 for s in speeds) or a.tasks < 1:
        print("--speeds: each in (0, 1]; --tasks: at least 1", file=sys.stderr)
        return 2
    out = measure(a.tasks, speeds, a.ip)
    out["arm"] = "emulated xArm" if a.ip is None else a.ip
    if a.json:
        print(json.dumps(out))
        return 0
    for s, v in out["speeds"].items():
        if v["reads"]:
            print(f"speed {s}: {v['motions']} motions, {v['reads']} reads: tracking error median {v['median']:.4f} "
                  f"rad, p99 {v['p99']:.4f}, max {v['max']:.4f}; off the planned sweep median "
                  f"{v['cartesian_median'] * 1000:.2f} mm, p99 {v['cartesian_p99'] * 1000:.2f}, max "
                  f"{v['cartesian_max'] * 1000:.2f}")
    print(f"TRACK_TOL now {out['tolerance_now']} rad; three times the worst: {out['tolerance_suggested']} rad")
    if out["cartesian_worst"]:
        print(f"CART_TRACK_TOL (= the planner's LINK_PAD) now {out['cartesian_tolerance_now'] * 1000:.1f} mm: "
              f"{out['cartesian_margin']:.1f} x the worst off the planned sweep, {out['cartesian_worst'] * 1000:.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
