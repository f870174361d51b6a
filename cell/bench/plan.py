"""`cell bench plan`: the motion generator against the reference planner settings, side by side.

Instructions come from the shipped designer (`--source policy`, the default): its evaluation
episodes on the headline tasks (7 blocks, gaps 0.55-0.75 m, argmax, the clearance low level),
every move it asks in order (a refused ask repeated on an unchanged state counted once), each
marked stable, unstable (it fell or was pushed away when teleported) or refused (it overlaps a
neighbour beyond repair); the twin's rest error is judged on the stable ones. Or
from a scripted source (`--source scripted`, the figures before a designer existed): a mix of
designer-like resting placements (standing piers in the valley, decks lying on a cliff top at
z 0.225 reaching into the valley, blocks lying on top of a pier or a deck built first) and
random ones from the designer's action range.
Each instruction is planned twice from the home configuration — ours (straight line, then
time-limited RRT-Connect) and the reference's settings (docs/reference.md §7: straight line, then 3 x
RRT-Connect of 20 iterations, 0.05 rad, no time limit) — with the same IK, grasps, timing
and per-sample check. Our feasible plans are then played in the twin with dynamics, and the
block's final pose is compared with the instruction.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from cell.core.scene import BLOCK_HALF_W, CLIFF_HEIGHT, CLIFF_X, L
from cell.core.tasks import TaskConfig, sample_task
from cell.designer.spec import BOX_SYMMETRIES, N_BINS, decode, quat_mul
from cell.sim_twin.world import REFERENCE, World

KINDS = ("pier", "deck", "stack", "random")
MIX = (0.3, 0.3, 0.2, 0.2)
POS_OK, ANG_OK = 0.01, math.radians(3)


def add_args(p):
    p.add_argument("--instructions", type=int, default=200, help="instructions to plan (>= 1; the issue asks >= 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time-limit", type=float, default=1.0, help="our RRT-Connect time limit per attempt [s]")
    p.add_argument("--rate", type=float, default=100.0, help="trajectory sample rate [Hz]")
    p.add_argument("--release-sigma", type=float, default=0.0, help="random release force sigma [N] in the twin")
    p.add_argument("--no-twin", action="store_true", help="skip the twin execution")
    p.add_argument("--no-reference", action="store_true", help="skip the reference planner settings")
    p.add_argument("--grasp-offsets", default="0", help="comma-separated grasp offsets along the block's long "
                   "axis [m] for our planner (0 = the reference's centre grasp), e.g. 0,0.04,-0.04,0.07,-0.07")
    p.add_argument("--source", choices=["policy", "scripted"], default="policy", help="where instructions come from")
    p.add_argument("--policy", default=None, help="designer for --source policy (default: the shipped one)")
    p.add_argument("--repair", action="store_true", help="our planner repairs targets that overlap a neighbour "
                   "(as the cell's planner does; the twin error is then measured from the repaired target)")
    p.add_argument("--link-pad", type=float, default=0.0, metavar="M",
                   help="grow every link but the fingers by M metres (a real arm's plans: "
                        "cell.planner.robot.LINK_PAD; default 0, the twin's)")
    p.add_argument("--grasp-slack", type=float, default=None, metavar="M",
                   help="how far our planner keeps a held block from everything off its rests "
                        "(default cell.planner.motion.GRASP_SLACK; 0: a touch only, as the gate)")
    p.add_argument("--json", action="store_true", help="last line: one JSON object")


# -- the scripted instruction source ---------------------------------------------------------------
def _quat_x(theta):
    return (math.sin(theta / 2), 0.0, 0.0, math.cos(theta / 2))


def _settled(world: World, i, pos, quat) -> bool:
    world.teleport(i, pos, quat)
    world.settle()
    now, q = world.p.getBasePositionAndOrientation(world.blocks[i])
    return np.linalg.norm(np.subtract(now, pos)) < 0.005 and abs(float(np.dot(q, quat))) > math.cos(math.radians(1))


def _pier(rng, scene, i):
    lo, hi = scene.faces
    length = scene.blocks[i].length
    y = float(rng.uniform(lo + 0.04, hi - 0.04))
    return (CLIFF_X, y, length / 2), _quat_x(float(rng.choice([-1, 1])) * math.pi / 2)


def _deck(rng, scene, i):
    lo, hi = scene.faces
    u = float(rng.uniform(0.02, 0.07))             # centre over the cliff top (stable), near its face
    y = lo - u if rng.random() < 0.5 else hi + u
    return (CLIFF_X, y, CLIFF_HEIGHT + BLOCK_HALF_W), _quat_x(0.0)


def make_instructions(n: int, seed: int = 0) -> list:
    """[(scene, (index, pos, quat), kind)], reproducible from the seed."""
    rng = np.random.default_rng(seed)
    cfg = TaskConfig(n_choices=(7,), gap_range=(0.55, 0.75))
    world = World(profile=REFERENCE, full=False, seed=seed)
    out = []
    while len(out) < n:
        scene = sample_task(rng, cfg)
        kind = KINDS[int(rng.choice(len(KINDS), p=MIX))]
        order = list(rng.permutation(len(scene.blocks)))
        if kind == "pier":
            i = next(k for k in order if scene.blocks[k].length >= L - 1e-9)
            target = _pier(rng, scene, i)
        elif kind == "deck":
            i = order[0]
            target = _deck(rng, scene, i)
        elif kind == "stack":              # first a pier or a deck (teleported, settled), then on top
            world.load_scene(scene)
            base = next(k for k in order if scene.blocks[k].length >= L - 1e-9)
            pos, quat = (_pier if rng.random() < 0.5 else _deck)(rng, scene, base)
            if not _settled(world, base, pos, quat):
                continue
            scene = world.read_scene(source="bench")
            for b in scene.blocks:
                b.lin_vel = b.ang_vel = (0.0, 0.0, 0.0)
            top = pos[2] + (scene.blocks[base].length / 2 if abs(quat[0]) > 0.1 else BLOCK_HALF_W)
            i = next(k for k in order if k != base)
            target = ((CLIFF_X, pos[1], top + BLOCK_HALF_W), _quat_x(0.0))
        else:
            pl = decode((int(rng.integers(1, len(scene.blocks) + 1)), *rng.integers(0, N_BINS, 3)))
            i, target = pl.index, (pl.pos, pl.quat)
        out.append((scene, (int(i), tuple(target[0]), tuple(target[1])), kind))
    world.close()
    return out


def policy_instructions(policy, n: int, seed: int = 0) -> list:
    """[(scene, (index, pos, quat), "policy")]: the moves `policy` asks in its evaluation
    episodes (argmax, headline tasks, clearance low level with repair), reproducible."""
    import torch

    from cell.core.tasks import HEADLINE
    from cell.designer.mdp import DesignEnv
    from cell.designer.policy_file import load_policy
    from cell.designer.spec import HORIZON
    from cell.trainer.evaluate import EVAL_SEED_BASE
    model, _ = load_policy(policy)
    env = DesignEnv(TaskConfig(n_choices=(7,), gap_range=HEADLINE["gap_range"]), seed=EVAL_SEED_BASE + seed,
                    low_level="clearance")
    out = []
    try:
        while len(out) < n:
            obs, last = env.reset(), None
            for _ in range(HORIZON):
                with torch.no_grad():
                    a, _, _ = model.act(torch.as_tensor(obs[None]), deterministic=True)
                a = tuple(int(x) for x in a[0])
                pl = decode(a)
                scene = env.scene()
                obs, _, _, info = env.step(a)
                if pl is not None and pl.index < env.n and a != last and len(out) < n:
                    out.append((scene, (pl.index, tuple(pl.pos), tuple(pl.quat)), _policy_kind(env, pl, info)))
                last = None if info["moved"] else a      # an unmoved ask repeats on the same state
    finally:
        env.world.close()
    return out


def _policy_kind(env, pl, info) -> str:
    """"policy" when the ask stood where it was put (within the repair's reach and 3 degrees,
    teleported and settled: a physically stable placement), "policy_unstable" when it fell or
    was pushed away, "policy_refused" when no clear pose was near it."""
    if info["plan_failed"]:
        return "policy_refused"
    pos, quat = env.world.p.getBasePositionAndOrientation(env.world.blocks[pl.index])
    dp, da = pose_error(pos, quat, pl.pos, pl.quat)
    return "policy" if dp < 0.025 and da < ANG_OK else "policy_unstable"


# -- measuring -------------------------------------------------------------------------------------
def pose_error(pos, quat, target_pos, target_quat) -> tuple:
    """(position error m, angle error rad), the angle up to the block's 8 symmetries."""
    dp = float(np.linalg.norm(np.subtract(pos, target_pos)))
    cands = quat_mul(np.asarray(target_quat, float)[None], BOX_SYMMETRIES)
    d = float(np.max(np.abs(cands @ np.asarray(quat, float))))
    return dp, 2 * math.acos(min(1.0, d))


def _pct(xs, q):
    return round(float(np.percentile(xs, q)), 4) if len(xs) else None


def _summary(results, prefix):
    ok = [r for r in results if r.ok]
    times = [r.stats.get("time", 0.0) for r in results]
    ok_times = [r.stats["time"] for r in ok]
    dur = [r.duration for r in ok]
    fails = {}
    for r in results:
        if not r.ok:
            key = f"{r.phase}:{r.failure.value}"
            fails[key] = fails.get(key, 0) + 1
    legs = [m for r in ok for ms in r.stats.get("methods", {}).values() for m in ms]
    return {f"{prefix}_success_rate": round(len(ok) / len(results), 4),
            f"{prefix}_rrt_leg_fraction": round(legs.count("rrt") / len(legs), 4) if legs else None,
            f"{prefix}_plan_s_median": _pct(times, 50), f"{prefix}_plan_s_p95": _pct(times, 95),
            f"{prefix}_plan_s_median_ok": _pct(ok_times, 50), f"{prefix}_plan_s_p95_ok": _pct(ok_times, 95),
            f"{prefix}_duration_s_median": _pct(dur, 50), f"{prefix}_duration_s_p95": _pct(dur, 95),
            f"{prefix}_failures": dict(sorted(fails.items()))}


def run(args) -> int:
    """Long: one benchmark's steps in order (sources of placements, planning, the report), validated first."""
    from cell.core.errors import UsageError
    from cell.drivers.base import execute_plan
    from cell.drivers.twin import TwinArm
    from cell.planner.motion import REFERENCE_SETTINGS, PlannerSettings
    from cell.planner.pick_place import PickPlacePlanner
    from cell.planner.robot import Robot
    if args.instructions < 1:
        raise UsageError("--instructions: need at least 1")
    t_start = time.perf_counter()
    if args.source == "policy":
        from cell.core.paths import default_policy
        folder = default_policy(args.policy)
        if not (Path(folder) / "policy.json").exists():
            raise UsageError(f"--policy {folder}: no policy.json there (or use --source scripted)")
        cases = policy_instructions(folder, args.instructions, args.seed)
    else:
        cases = make_instructions(args.instructions, args.seed)
    if not 0 <= args.link_pad <= 0.05:
        raise UsageError(f"--link-pad: metres in [0, 0.05], got {args.link_pad}")
    from cell.planner.motion import GRASP_SLACK
    slack = GRASP_SLACK if args.grasp_slack is None else args.grasp_slack
    if not 0 <= slack <= 0.05:
        raise UsageError(f"--grasp-slack: metres in [0, 0.05], got {slack}")
    robot = Robot(seed=args.seed, link_pad=args.link_pad)
    try:
        offsets = tuple(float(x) for x in str(args.grasp_offsets).split(","))
    except ValueError:
        raise UsageError(f"--grasp-offsets: not a list of numbers: {args.grasp_offsets}") from None
    ours = PickPlacePlanner(robot, PlannerSettings(time_limit=args.time_limit), rate=args.rate, seed=args.seed,
                            grasp_offsets=offsets, repair=args.repair, grasp_slack=slack)
    ref = None if args.no_reference else PickPlacePlanner(robot, REFERENCE_SETTINGS, rate=args.rate, seed=args.seed,
                                                          grasp_slack=0.0)
    arm = None if args.no_twin else TwinArm(release_sigma=args.release_sigma, seed=args.seed, home=robot.home_q())
    from cell.core.progress import Progress
    res_ours, res_ref, errs, exec_fail, exec_detail = [], [], [], {}, []
    with Progress("bench plan", len(cases), "instructions") as bar:
        for scene, ins, kind in cases:
            r = ours.plan(scene, ins)
            res_ours.append(r)
            if ref is not None:
                res_ref.append(ref.plan(scene, ins))
            if arm is not None and r.ok:
                arm.world.load_scene(scene)
                arm.clear_error()
                arm.connect(robot.home_q())
                ex = execute_plan(arm, r)
                if ex.ok:
                    pos, quat = arm.p.getBasePositionAndOrientation(arm.world.blocks[ins[0]])
                    errs.append((kind, *pose_error(pos, quat, r.instruction.pos, r.instruction.quat)))
                else:
                    exec_fail[f"{ex.phase}:{ex.error.name}"] = exec_fail.get(f"{ex.phase}:{ex.error.name}", 0) + 1
                    exec_detail.append(f"{kind} {ex.phase}: {ex.detail}")
            bar.update()
    kinds = tuple(dict.fromkeys(c[2] for c in cases))
    report = dict(instructions=len(cases), source=args.source, kinds={k: sum(c[2] == k for c in cases) for k in kinds})
    if args.source == "policy":
        report["policy"] = str(folder)
    if args.repair:
        moved = [r.stats["repaired"] for r in res_ours if "repaired" in r.stats]
        report["ours_repaired_fraction"] = round(len(moved) / len(res_ours), 4)
        report["ours_repair_cm_median"] = _pct(np.multiply(moved, 100), 50)
    report.update(_summary(res_ours, "ours"))
    for name, res in (("ours", res_ours), ("ref", res_ref)):
        for k in kinds:
            sel = [r for r, c in zip(res, cases) if c[2] == k]
            if sel:
                report[f"{name}_success_rate_{k}"] = round(sum(r.ok for r in sel) / len(sel), 4)
    if res_ref:
        report.update(_summary(res_ref, "ref"))
        both = [(a, b) for a, b in zip(res_ours, res_ref) if a.ok and b.ok]
        report["ref_vs_ours_duration_ratio"] = (round(float(np.median([b.duration / a.duration for a, b in both])), 3)
                                                if both else None)
    if arm is not None:
        dp = [e[1] for e in errs]
        da = [e[2] for e in errs]
        report["twin_executed"] = len(errs)
        report["twin_exec_failures"] = exec_fail
        report["twin_exec_failure_details"] = exec_detail[:5]
        report["twin_pos_err_cm_median"] = _pct(np.multiply(dp, 100), 50)
        report["twin_pos_err_cm_p95"] = _pct(np.multiply(dp, 100), 95)
        report["twin_ang_err_deg_median"] = _pct(np.degrees(da), 50)
        report["twin_ang_err_deg_p95"] = _pct(np.degrees(da), 95)
        within = [a < POS_OK and b < ANG_OK for a, b in zip(dp, da)]
        report["twin_within_1cm_3deg"] = round(float(np.mean(within)), 4) if within else None
        for k in kinds + ("designer_like",):
            w = [a < POS_OK and b < ANG_OK for kk, a, b in errs
                 if kk == k or (k == "designer_like" and kk not in ("random", "policy_unstable", "policy_refused"))]
            if w:
                report[f"twin_within_1cm_3deg_{k}"] = round(float(np.mean(w)), 4)
        arm.close()
    report["ours_settings"] = (f"straight, then RRT-Connect {args.time_limit} s x {ours.settings.attempts}, 0.02 rad, "
                               f"grasp offsets {list(offsets)}" + (", target repair" if args.repair else ""))
    report["ref_settings"] = "straight, then RRT-Connect 20 iterations x 3, 0.05 rad, no time limit"
    report["link_pad_m"] = args.link_pad
    report["grasp_slack_m"] = slack
    report["wall_s"] = round(time.perf_counter() - t_start, 1)
    robot.world.close()
    if not args.json:
        for k, v in report.items():
            print(f"{k:32s} {v}")
    print(json.dumps(report))
    return 0
