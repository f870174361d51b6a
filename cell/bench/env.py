"""`cell bench env`: the reference settle schedule against the fast design step, side by side.

A fixed set of placements on generated tasks, half resting exactly on a surface (table,
cliff top, another block — as a trained designer places), half anywhere in the action range
(as an untrained one does). Each placement starts from the same saved state in both worlds:
the reference world (table mesh, xArm7, authors' schedule) and the training world (no robot,
box table, FAST profile). Tumbling blocks are chaotic, so the test is the verdicts.
"""
from __future__ import annotations

import json
import math
import time

import numpy as np

from cell.core.scene import BLOCK_HALF_W, CLIFF_X
from cell.core.tasks import TaskConfig, sample_task
from cell.designer.spec import N_BINS, bin_to_unit, decode, in_reach, y_span
from cell.sim_twin.world import FAST, HOME_JOINTS, REFERENCE, World

POS_TOL, ANG_TOL = 0.01, math.radians(5)


def add_args(p):
    p.add_argument("--placements", type=int, default=500, help="placements in the fixed set (>= 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--runner-steps", type=int, default=3000, help="steps for the vectorised-runner figure")
    p.add_argument("--json", action="store_true", help="last line: one JSON object")


def _support_z(world: World, i: int, y: float, quat, length: float) -> float:
    """Height of the highest surface under block i's footprint at (CLIFF_X, y), block i lifted away."""
    p = world.p
    body = world.blocks[i]
    pos0, q0 = p.getBasePositionAndOrientation(body)
    p.resetBasePositionAndOrientation(body, (0, 50, 5), (0, 0, 0, 1))
    lo, hi = y_span((CLIFF_X, y, 0), quat, length)
    ys = np.linspace(lo + 1e-3, hi - 1e-3, 9)
    froms = [(x, yy, 1.0) for yy in ys for x in (CLIFF_X - 0.02, CLIFF_X + 0.02)]
    hits = p.rayTestBatch(froms, [(f[0], f[1], -0.1) for f in froms])
    p.resetBasePositionAndOrientation(body, pos0, q0)
    return max((h[3][2] for h in hits if h[0] >= 0), default=0.0)


def _make_set(n: int, seed: int, bar=None):
    """Placements: (start state, block index, pos, quat, kind). Start states are built in the
    reference world from a few resting placements, so the set holds partial structures."""
    rng = np.random.default_rng(seed)
    world = World(profile=REFERENCE, full=False, seed=seed)
    cases = []
    cfg = TaskConfig(n_choices=(3, 5, 7), hard_ratio={3: 0.5, 5: 0.5, 7: 0.5})
    narrow = TaskConfig(n_choices=(3, 5, 7), gap_range=(0.15, 0.26))   # one block can span: bridges occur
    while len(cases) < n:
        world.load_scene(sample_task(rng, narrow if rng.random() < 0.5 else cfg))
        faces = world.faces()
        for _ in range(int(rng.integers(0, 4))):               # a partial structure first
            i, pos, quat = _resting(world, rng, faces)
            world.teleport(i, pos, quat)
            world.settle()
        state = world.get_state()
        kind = "resting" if len(cases) % 2 == 0 else "random"
        if kind == "resting":
            i, pos, quat = _resting(world, rng, faces, deck=rng.random() < 0.5)
        else:
            pl = decode((int(rng.integers(1, len(world.blocks) + 1)), *rng.integers(0, N_BINS, 3)))
            i, pos, quat = pl.index, pl.pos, pl.quat
        cases.append((state, i, pos, quat, kind))
        if bar is not None:
            bar.update(extra="making the set")
    world.close()
    return cases


def _resting(world, rng, faces, deck=False):
    """A pose on the designer's y/theta grid with z exactly on the surface beneath (+0-2 mm);
    a deck is the longest block lying across the valley centre."""
    i = int(np.argmax(world.lengths)) if deck else int(rng.integers(len(world.blocks)))
    mid = (N_BINS - 1) // 2               # theta = 0; the bins either side are +-1.4 deg
    jt = int(rng.choice([mid - 1, mid + 1])) if deck else int(rng.choice([0, mid - 1, mid + 1, N_BINS - 1]))  # lying or standing
    theta = math.pi / 2 * bin_to_unit(jt)
    quat = (math.sin(theta / 2), 0.0, 0.0, math.cos(theta / 2))
    length = world.lengths[i]
    for _ in range(50):
        y = 0.6 + 0.6 * bin_to_unit(int(rng.integers(N_BINS)))
        if deck:
            y = 0.5 * (faces[0] + faces[1]) + float(rng.uniform(-0.03, 0.03))
        if in_reach((CLIFF_X, y, 0.2), quat, length, faces):
            break
    half_z = abs(math.cos(theta)) * BLOCK_HALF_W + abs(math.sin(theta)) * length / 2
    z = _support_z(world, i, y, quat, length) + half_z + float(rng.uniform(0, 0.002))
    return i, (CLIFF_X, y, z), quat


def _stable(world, start_poses, i, pos, quat) -> bool:
    """Every block within 1 cm and 5 deg of where it was put (the moved one: its target)."""
    now = world.poses()
    ref = start_poses.copy()
    ref[i, :3], ref[i, 3:] = pos, quat
    for a, b in zip(now, ref):
        if np.linalg.norm(a[:3] - b[:3]) > POS_TOL:
            return False
        d = abs(float(np.dot(a[3:], b[3:])))
        if 2 * math.acos(min(1.0, d)) > ANG_TOL:
            return False
    return True


def _run(world: World, cases, with_robot_reset: bool, bar=None, name=""):
    out = []
    for state, i, pos, quat, _ in cases:
        world.set_state(state)
        start = world.poses()
        t0 = time.perf_counter()
        world.teleport(i, pos, quat)
        if with_robot_reset:              # the reference resets the robot joints with one step
            world.set_arm(HOME_JOINTS)
            world.step(1)
        sub = world.settle()
        heights, counts = world.skyline()
        dt = time.perf_counter() - t0
        out.append(dict(ms=dt * 1e3, sub=sub, success=bool(counts.all()), heights=heights,
                        stable=_stable(world, start, i, pos, quat)))
        if bar is not None:
            bar.update(extra=name)
    return out


def runner_steps_per_s(steps: int, seed: int) -> float:
    import os

    from cell.trainer.vec_env import VecEnv
    workers = os.cpu_count() or 1
    n_envs = 8 * workers
    rng = np.random.default_rng(seed)
    with VecEnv(n_envs, workers, seed=seed) as venv:
        _, _, ns, _ = venv.reset()
        count, t0 = 0, time.perf_counter()
        while count < steps:
            acts = [(int(rng.integers(1, n + 1)), *rng.integers(0, N_BINS, 3)) for n in ns]
            _, _, trunc, _, _ = venv.step(acts)
            count += n_envs
            if trunc[0]:
                _, _, ns, _ = venv.reset()
        return count / (time.perf_counter() - t0)


def run(args) -> int:
    from cell.core.errors import UsageError
    if args.placements < 2:
        raise UsageError("--placements: need at least 2")
    from cell.core.progress import Progress
    # a placement counts three times: made in the reference world, then settled in each of the two
    with Progress("bench env", 3 * args.placements, "placements") as bar:
        cases = _make_set(args.placements, args.seed, bar)
        ref_world = World(profile=REFERENCE, full=True, seed=args.seed)
        fast_world = World(profile=FAST, full=False, seed=args.seed)
        ref = _run(ref_world, cases, with_robot_reset=ref_world.robot is not None, bar=bar, name="reference")
        fast = _run(fast_world, cases, with_robot_reset=False, bar=bar, name="fast")
    report = dict(placements=len(cases))
    for name, sel in (("", None), ("_resting", "resting"), ("_random", "random")):
        idx = [k for k, c in enumerate(cases) if sel is None or c[4] == sel]
        r_ms = float(np.mean([ref[k]["ms"] for k in idx]))
        f_ms = float(np.mean([fast[k]["ms"] for k in idx]))
        report[f"ref_ms{name}"] = round(r_ms, 3)
        report[f"fast_ms{name}"] = round(f_ms, 3)
        report[f"ratio{name}"] = round(r_ms / f_ms, 2)
        report[f"success_agreement{name}"] = round(float(np.mean([ref[k]["success"] == fast[k]["success"] for k in idx])), 4)
        report[f"stability_agreement{name}"] = round(float(np.mean([ref[k]["stable"] == fast[k]["stable"] for k in idx])), 4)
        report[f"skyline_error_cm{name}"] = round(float(np.mean([np.mean(np.abs(ref[k]["heights"] - fast[k]["heights"]))
                                                                 for k in idx])) * 100, 3)
        report[f"ref_substeps{name}"] = round(float(np.mean([ref[k]["sub"] for k in idx])), 1)
        report[f"fast_substeps{name}"] = round(float(np.mean([fast[k]["sub"] for k in idx])), 1)
    report["ref_success_rate"] = round(float(np.mean([r["success"] for r in ref])), 4)
    report["ref_stable_rate"] = round(float(np.mean([r["stable"] for r in ref])), 4)
    report["reference_world"] = "table mesh + xArm7, 1/240 s, default solver, 100 + 50k substeps"
    report["fast_world"] = f"box table, no robot, {FAST.dt:.4f} s, {FAST.solver_iterations} iterations, at-rest exit"
    report["runner_steps_per_s"] = round(runner_steps_per_s(args.runner_steps, args.seed), 1)
    ref_world.close()
    fast_world.close()
    if not args.json:
        for k, v in report.items():
            print(f"{k:28s} {v}")
    print(json.dumps(report))
    return 0
