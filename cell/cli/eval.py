"""`cell eval`: success rate of a policy with a 95 % interval, per N, argmax, no restarts.

Default: the headline distribution (7 blocks, gap [2.75L, 3.75L] = [0.55, 0.75] m).
"""
from __future__ import annotations

import json
import math
import os
from collections import Counter
from pathlib import Path

import numpy as np

from cell.core.errors import UsageError
from cell.core.paths import DEFAULT_TELEPORT_POLICY
from cell.core.tasks import HEADLINE


def add_args(p):
    p.add_argument("--designer", choices=["policy", "scripted", "search"], default="policy",
                   help="policy: the learned designer (with --search K, its search); scripted: the "
                        "scripted designer (no --policy); search: what `cell build` designs with by "
                        "default (the policy's search, K 16 unless --search, with the scripted plan)")
    p.add_argument("--policy", default=str(DEFAULT_TELEPORT_POLICY), help="policy folder")
    p.add_argument("--config", metavar="CELL.toml",
                   help="draw the tasks from this cell config's [tasks] table (instead of --blocks and the gap range)")
    p.add_argument("--episodes", type=int, default=128)
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (streams disjoint from training)")
    p.add_argument("--blocks", default="7", help="N, or several: 3,5,7 (episodes split evenly)")
    p.add_argument("--gap-min", type=float, default=HEADLINE["gap_range"][0], help="metres")
    p.add_argument("--gap-max", type=float, default=HEADLINE["gap_range"][1], help="metres")
    p.add_argument("--tasks-from", metavar="DIR", help="evaluate on the initial scenes of these recordings")
    p.add_argument("--low-level", choices=["teleport", "motion", "clearance"], default="teleport")
    p.add_argument("--strict-targets", action="store_true",
                   help="motion/clearance: a target overlapping a neighbour is a no-op, as in the reference "
                        "(default: it moves to the nearest clear pose within 3 cm sideways, 3 cm up)")
    p.add_argument("--repair-cm", metavar="SIDE,UP",
                   help="motion/clearance: how far a target may move to clear its neighbours, cm sideways "
                        "and up (default 3,3; chosen on the clearance selection tasks, python -m cell.bench.repair_radius)")
    p.add_argument("--sample", action="store_true",
                   help="sample actions from the policy (seeded) instead of the paper's argmax")
    p.add_argument("--on-refusal", choices=["repeat", "next-block"], default="repeat",
                   help="after the low level refuses an instruction: repeat (the paper's protocol: the argmax "
                        "again, from the unchanged scene) or next-block (the policy's best choice among the "
                        "blocks not refused since the scene last changed, as `cell build --search 1` does)")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--search", type=int, default=1, metavar="K", help="design search with K candidates per step")
    p.add_argument("--budget", type=float, default=30.0, metavar="S", help="search budget per bridge, s")
    p.add_argument("--refine", type=int, default=0, metavar="N",
                   help="try each binned instruction at up to N poses inside its bin in the twin and send "
                        "the best (designer/refine.py; 0: the paper's grid)")
    p.add_argument("--refine-budget", type=float, default=5.0, metavar="S", help="refinement seconds per instruction")
    p.add_argument("--report", metavar="FILE", help="write the JSON report here (default: none)")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr (also CELL_NO_PROGRESS=1)")
    p.add_argument("--png", help="PNG grid of final structures")
    p.add_argument("--json", action="store_true", help="last line: one JSON object")


def run(args) -> int:
    """Long: the verb's steps in order (flags checked, tasks, episodes, the report), validated before any work."""
    from cell.core.tasks import TaskConfig
    from cell.designer.policy_file import load_policy
    from cell.trainer.evaluate import run_episodes, summarise
    from cell.trainer.vec_env import VecEnv
    try:
        ns = [int(x) for x in args.blocks.split(",")]
    except ValueError:
        raise UsageError(f"--blocks: expected N or a list like 3,5,7, got {args.blocks}") from None
    if any(not 1 <= n <= 7 for n in ns):
        raise UsageError("--blocks: each N must be within 1..7")
    if not (math.isfinite(args.gap_min) and math.isfinite(args.gap_max) and 0 < args.gap_min <= args.gap_max):
        raise UsageError(f"--gap-min/--gap-max: need 0 < min <= max (metres), got {args.gap_min}, {args.gap_max}")
    if args.search < 1 or not 0 < args.budget < float("inf"):
        raise UsageError("--search must be >= 1 and --budget > 0")
    from cell.designer.refine import MAX_REFINE
    if not 0 <= args.refine <= MAX_REFINE or not 0 < args.refine_budget < float("inf"):
        raise UsageError(f"--refine: 0..{MAX_REFINE} poses per instruction; --refine-budget: seconds above 0")
    if args.refine and args.designer == "scripted":
        raise UsageError("--refine: the scripted designer's poses are continuous already")
    if args.episodes < 1:
        raise UsageError("--episodes: must be >= 1")
    if args.envs < 1 or args.seed < 0:
        raise UsageError(f"--envs: must be >= 1 and --seed >= 0, got {args.envs}, {args.seed}")
    if args.tasks_from and not Path(args.tasks_from).is_dir():
        raise UsageError(f"--tasks-from {args.tasks_from}: no such folder")
    if args.report:
        parent = Path(args.report).resolve().parent
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise UsageError(f"--report {args.report}: cannot write there (no such folder, or not writable)")
    from cell.cli.common import check_inputs
    check_inputs(args, outputs=("png",))
    repair = _repair(args)
    cell_tasks = _cell_tasks(args)
    if cell_tasks is not None:
        ns = [cell_tasks.n_choices[0]]
    model, card = load_policy(args.policy) if args.designer != "scripted" else (None, {"name": "scripted"})
    recorded = ()
    if args.tasks_from:
        from cell.trainer.recorded import as_task, load_recordings
        recorded = tuple(as_task(s) for s in load_recordings(args.tasks_from, flag="--tasks-from").tasks)
        ns = [0]
    results, finals, refusals, endings, design_s = [], [], Counter(), Counter(), []
    feasible = None
    if (args.search > 1 or args.designer != "policy" or args.refine) and args.low_level == "motion":
        # the search (and the scripted designer) keeps only placements that plan
        from cell.planner.service import PlanCheck
        feasible = PlanCheck(seed=args.seed, repair=repair)
    # motion: every instruction must plan as an xArm7 pick-and-place, 10 N release force (docs/reference.md §8; the push itself §7)
    from cell.planner.repair import repair_radius
    from cell.sim_twin.world import PUSH_DT
    sigma = 10.0 if args.low_level in ("motion", "clearance") else 0.0
    from cell.core.progress import Progress
    bar = Progress("eval", args.episodes, "episodes", enabled=False if args.quiet else None)
    with bar, VecEnv(min(args.envs, args.episodes), os.cpu_count(), seed=args.seed, low_level=args.low_level,
                     release_sigma=sigma, repair=repair) as venv:
        for k, n in enumerate(ns):
            cfg = (TaskConfig(scenes=recorded, mix=1.0) if recorded else cell_tasks or
                   TaskConfig(n_choices=(n,), gap_range=(args.gap_min, args.gap_max)))
            share = args.episodes // len(ns) + (1 if k < args.episodes % len(ns) else 0)
            if args.designer != "policy" or (args.refine and args.search == 1):
                from cell.trainer.evaluate import evaluate_designer
                with _baseline(args, model, feasible, sigma, repair) as d:
                    r = evaluate_designer(d, cfg, share, seed=args.seed * 100 + n, keep_final=bool(args.png),
                                          progress=bar)
            elif args.search > 1:   # counts a bridge at the first step it stands, as a build does
                from cell.trainer.evaluate import evaluate_search
                r = evaluate_search(model, cfg, share, seed=args.seed * 100 + n, k=args.search,
                                    budget_s=args.budget, keep_final=bool(args.png), feasible=feasible,
                                    progress=bar, refine=args.refine, refine_budget_s=args.refine_budget)
            else:
                r = run_episodes(model, venv, cfg, share, seed=args.seed * 100 + n, keep_final=bool(args.png),
                                 sample=args.sample, on_refusal=args.on_refusal, progress=bar)
                refusals.update(r["refusals"])
                endings.update(r["endings"])
            results += r["outcomes"]
            finals += r.get("final_states", [])
            design_s += r.get("design_s", [])
    out = summarise(results)
    out["outcomes"] = [list(r) for r in results]   # (N, built, gap) per episode: cell/bench/paired.py
    if design_s:                 # a designer that designs whole bridges in the twin: its time per bridge
        out.update(design_s_median=float(np.median(design_s)), design_s_p95=float(np.percentile(design_s, 95)))
    if args.search == 1 and args.designer == "policy" and not args.refine:     # the low level's refusals by phase and reason (every repeat counted)
        out["refusals"] = dict(refusals.most_common())
        out["on_refusal"] = args.on_refusal
        out["endings"] = dict(endings)
    gap = list(cell_tasks.gap_range) if cell_tasks is not None else [args.gap_min, args.gap_max]
    out.update(designer=args.designer, policy=str(args.policy) if args.designer != "scripted" else None,
               low_level=args.low_level, search=_k(args), gap=gap, config=args.config,
               refine=dict(poses=args.refine, budget_s=args.refine_budget) if args.refine else None,
               seed=args.seed, blocks=ns, repair=bool(repair),
               repair_m=list(repair_radius(repair) or ()), actions="sampled" if args.sample else "argmax",
               release_push=dict(sigma_n=sigma, held_s=PUSH_DT))   # the impulse of docs/reference.md §7
    report = Path(args.report) if args.report else None
    if report is not None:
        try:
            report.write_text(json.dumps(out, indent=1))
        except OSError as e:
            raise UsageError(f"--report {report}: {e.strerror}") from None
    if args.png:
        _grid(finals, args.png)
    lo, hi = out["ci95"]
    if not args.json:
        print(f"success {out['success_rate']:.3f} (95 % CI {lo:.3f}-{hi:.3f}) over {out['episodes']} episodes")
        for n, r in out["per_n"].items():
            print(f"  N={n}: {r['success_rate']:.3f} over {r['episodes']}")
        for band, r in out.get("by_gap", {}).items():
            print(f"  gap {band} m: {r['success_rate']:.3f} over {r['episodes']}")
        if out.get("refusals"):
            print("  refused: " + ", ".join(f"{why} {k}" for why, k in out["refusals"].items()))
        if out.get("endings"):
            print("  ended: " + ", ".join(f"{how} {k}" for how, k in out["endings"].items()))
        if report is not None:
            print(f"report: {report}")
    else:
        print(json.dumps(out))
    return 0


def _k(args) -> int:
    from cell.runtime.build import DEFAULT_SEARCH_K
    return DEFAULT_SEARCH_K if args.designer == "search" and args.search == 1 else args.search


def _cell_tasks(args):
    """--config's [tasks] table as a TaskConfig (None without --config); a config without one is refused."""
    if not args.config:
        return None
    from cell.core.config import load_config
    from cell.core.tasks import task_config_of
    cfg = task_config_of(load_config(args.config).tasks)
    if cfg is None:
        raise UsageError(f"--config {args.config}: no [tasks] table to draw tasks from")
    if args.tasks_from:
        raise UsageError("--config and --tasks-from: choose one source of tasks")
    return cfg


def _baseline(args, model, feasible, sigma, repair):
    """The scripted designer, or the build's default search, simulating under --low-level (the
    motion low level: teleported placements that the planner has checked, as a build designs)."""
    from cell.trainer import baselines
    env_kw = None if args.low_level == "motion" else dict(low_level=args.low_level, release_sigma=sigma,
                                                          repair=repair)
    if args.designer == "scripted":
        return baselines.Scripted(feasible=feasible, env_kw=env_kw)
    from cell.designer.search import Search
    refine = dict(refine=args.refine, refine_budget_s=args.refine_budget)
    if args.designer == "policy":            # the open loop, refined
        return baselines.open_loop(model, seed=args.seed, feasible=feasible, env_kw=env_kw, **refine)
    return Search(model, k=_k(args), budget_s=args.budget, seed=args.seed, feasible=feasible, env_kw=env_kw,
                  scripted="first" if args.low_level == "motion" else True, **refine)


def _repair(args):
    """--strict-targets / --repair-cm -> the envs' `repair`: False, True (the default radius) or
    (side, up) in metres."""
    if args.repair_cm is None:
        return not args.strict_targets
    if args.strict_targets:
        raise UsageError("--repair-cm and --strict-targets: choose one (strict targets have no repair)")
    try:
        side, up = (float(x) for x in args.repair_cm.split(","))
    except ValueError:
        raise UsageError(f"--repair-cm: expected SIDE,UP in cm, like 3,3; got {args.repair_cm}") from None
    if not (0 <= side <= 10 and 0 <= up <= 10):
        raise UsageError(f"--repair-cm: each of SIDE,UP within 0..10 cm, got {args.repair_cm}")
    return (side / 100, up / 100)


def _grid(states, path, cols=8):
    import cv2
    import numpy as np

    from cell.sim_twin.world import FAST, Camera, World, scene_from_state
    cam = Camera(eye=(2.2, 0.6, 0.45), target=(1.3, 0.6, 0.15), width=240, height=160, fov_deg=45)
    w = World(profile=FAST, full=False)
    tiles = []
    for s in states[:64]:
        scene, _ = scene_from_state(np.asarray(s))
        w.load_scene(scene)
        cam.target = (1.3, scene.valley_y, 0.15)
        cam.eye = (2.2, scene.valley_y, 0.45)
        tiles.append(w.render(cam)[0])
    w.close()
    if not tiles:
        return
    while len(tiles) % cols:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)]
    cv2.imwrite(str(path), np.vstack(rows)[..., ::-1])
