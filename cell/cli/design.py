"""`cell design`: dry run — the designer's instruction sequence and the twin's verdict, by
teleport in the twin (no motion planning); `--low-level clearance` refuses or repairs, as the
arm would, a target that sinks into another block or a cliff, and says which."""
from __future__ import annotations

import json
import math

from cell.cli.common import add_task_args, scene_from_args
from cell.core.errors import UsageError
from cell.core.paths import DEFAULT_TELEPORT_POLICY


def add_args(p):
    add_task_args(p)
    p.add_argument("--policy", default=str(DEFAULT_TELEPORT_POLICY), help="policy folder")
    p.add_argument("--profile", choices=["reference", "fast"], default="reference",
                   help="settle schedule of the twin (default: the reference schedule)")
    p.add_argument("--low-level", choices=["teleport", "clearance"], default="teleport",
                   help="clearance: a target overlapping a neighbour moves to the nearest clear pose or the "
                        "step is refused, as with the motion generator (no release force)")
    p.add_argument("--search", type=int, default=1, metavar="K", help="design search with K candidates per step")
    p.add_argument("--budget", type=float, default=30.0, metavar="S", help="search budget per bridge, s")
    p.add_argument("--refine", type=int, default=0, metavar="N",
                   help="try each binned instruction at up to N poses inside its bin and send the best (0: the grid)")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    from cell.designer.designer import Designer, dry_run
    from cell.designer.mdp import DesignEnv
    from cell.sim_twin.world import PROFILES
    if args.search < 1 or not 0 < args.budget < float("inf"):
        raise UsageError(f"--search must be >= 1 and --budget > 0, got {args.search}, {args.budget}")
    from cell.designer.refine import MAX_REFINE
    if not 0 <= args.refine <= MAX_REFINE:
        raise UsageError(f"--refine: 0..{MAX_REFINE} poses per instruction, got {args.refine}")
    scene = scene_from_args(args)
    designer = Designer(args.policy)
    env = DesignEnv(profile=PROFILES[args.profile], seed=args.seed, low_level=args.low_level)
    if args.search > 1 or args.refine:
        from cell.designer.mdp import ClearanceCheck
        from cell.designer.search import Search
        from cell.designer.search import dry_run as search_dry_run
        check = ClearanceCheck() if args.low_level == "clearance" else None   # its simulations refuse alike
        try:
            with Search(designer.model, k=args.search, budget_s=args.budget, seed=args.seed, feasible=check,
                        refine=args.refine) as s:
                steps = search_dry_run(s, env, scene)
        finally:
            if check is not None:
                check.close()
    else:
        steps = dry_run(designer, env, scene)
    ok = bool(steps and steps[-1].success)
    rows = []
    for s in steps:
        if s.placement is None:
            rows.append(dict(step=s.step, noop=True, success=s.success))
            continue
        b = scene.blocks[s.placement.index]
        rows.append(dict(step=s.step, block=b.id, length=b.length, y=round(s.placement.y, 4),
                         z=round(s.placement.z, 4), theta_deg=round(math.degrees(s.placement.theta), 2),
                         success=s.success, refused=s.refused))
    if not args.json:
        for r in rows:
            if r.get("noop"):
                print(f"{r['step']:2d}  no-op")
            else:
                print(f"{r['step']:2d}  block {r['block']} ({r['length'] * 100:.1f} cm) -> y {r['y']:.3f} z {r['z']:.3f} "
                      f"theta {r['theta_deg']:+.1f} deg{'  [bridge stands]' if r['success'] else ''}"
                      + (f"  [refused: {r['refused']}]" if r['refused'] else ""))
        print(f"verdict: {'bridge stands' if ok else 'no bridge'} after {len(steps)} steps "
              f"(gap {scene.gap * 100:.1f} cm, policy {args.policy})")
    if args.json:
        print(json.dumps(dict(success=ok, steps=rows, gap=scene.gap, policy=args.policy, search=args.search, refine=args.refine,
                              low_level=args.low_level)))
    return 0 if ok else 1
