"""`cell bench builds`: whole builds in the twin through the real stack (bus, perception scans,
designer, OMPL/Ruckig planner, twin execution, verification) on headline tasks; success rate
with a 95 % interval, build time, moves and failed plans per build.

`--paired` builds every task twice, with perception in every scan and with `--ground-truth`
scans, and prints the two side by side: success by the cell's verdict and by what stood in the
twin, task by task (McNemar's p on the discordant
pairs), perception error over all scans (block centre mm, in-plane angle deg, length mm: median
and p95), and the time of a scan beside the time of a pick-and-place. `--report FILE` keeps the
rows as they come (a long run leaves what it measured)."""
from __future__ import annotations

import json
import time

import numpy as np


def add_args(p):
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="evaluation seeds: EVAL_SEED_BASE + seed + k")
    p.add_argument("--designer", choices=["scripted", "policy", "search"], default="scripted",
                   help="search: what `cell build` runs by default (policy + scripted anchors + K proposals)")
    p.add_argument("--policy", default=None)
    p.add_argument("--search", type=int, default=None, help="K (default 16 with --designer search, else 1)")
    p.add_argument("--low-level", choices=["motion", "teleport"], default="motion")
    p.add_argument("--ground-truth", action="store_true")
    p.add_argument("--no-plan-check", action="store_true",
                   help="search without asking the planner for each placement (motion low level)")
    p.add_argument("--policy-first", action="store_true",
                   help="search: the policy's rollout before the scripted plan (motion low level)")
    p.add_argument("--paired", action="store_true", help="each task with perception and with --ground-truth")
    p.add_argument("--report", metavar="FILE", help="write the JSON report here, rewritten after every task")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    from cell.core.errors import UsageError
    from cell.core.paths import DEFAULT_TELEPORT_POLICY
    from cell.core.tasks import HEADLINE, TaskConfig, task_from_seed
    from cell.runtime.build import BuildOptions, run_build
    from cell.trainer.evaluate import EVAL_SEED_BASE
    if args.search is None:
        args.search = 16 if args.designer == "search" else 1
    if args.search < 1 or (args.designer == "search" and args.search < 2):
        raise UsageError(f"--search: K >= 1 (>= 2 with --designer search), got {args.search}")
    if args.episodes < 1:
        raise UsageError(f"--episodes: at least 1, got {args.episodes}")
    if args.report:
        import os
        parent = os.path.dirname(os.path.abspath(args.report))
        if not os.path.isdir(parent) or not os.access(parent, os.W_OK):
            raise UsageError(f"--report {args.report}: cannot write there")
    cfg = TaskConfig(n_choices=(HEADLINE["n_blocks"],), gap_range=HEADLINE["gap_range"])
    modes = ["perception", "ground_truth"] if args.paired else ["ground_truth" if args.ground_truth else "perception"]
    rows = {m: [] for m in modes}
    out = {}
    from cell.core.progress import Progress
    bar = Progress("bench builds", args.episodes * len(modes), "builds")
    for k in range(args.episodes):
        scene = task_from_seed(EVAL_SEED_BASE + args.seed + k, cfg)
        for mode in modes:
            t0 = time.perf_counter()
            r = run_build(scene, BuildOptions(
                policy=args.policy or str(DEFAULT_TELEPORT_POLICY), low_level=args.low_level, designer=args.designer,
                display=None, record=False, seed=k, search=args.search, scan=mode, plan_check=not args.no_plan_check,
                scripted_anchor=True if (args.policy_first and args.designer == "search") else None))
            missed = None
            if not r.verified and r.report.final_verdict is not None:   # why not: rays that found no deck
                from cell.sim_twin.world import RAY_HIT_MIN_Z
                missed = sum(h < RAY_HIT_MIN_Z for h in r.report.final_verdict.skyline)
            rows[mode].append(dict(
                task=k, verified=r.verified, truth_verified=r.report.truth_verified,
                seconds=time.perf_counter() - t0, moves=r.report.moves, failed_plans=r.report.plan_failures,
                rays_missed=missed, fault=r.report.fault, scans=r.report.scans,
                execute_s=[sec for st, _, sec in r.report.stages if st == "execute"]))
            bar.update()
            if not args.json:
                why = f", {missed} rays without a deck above them" if missed else ""
                fault = f", fault: {r.report.fault}" if r.report.fault else ""
                print(f"task {k} ({mode}): {'verified' if r.verified else 'not verified'} in "
                      f"{rows[mode][-1]['seconds']:.1f} s, {r.report.moves} moves, {r.report.plan_failures} "
                      f"failed plans{why}{fault}", flush=True)
        out = _report(args, rows)
        if args.report:
            with open(args.report, "w") as f:
                json.dump(out, f, indent=1)
    bar.close()
    if args.paired and not args.json:
        _print_paired(out)
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}))
    return 0


def _stats(v) -> dict | None:
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "n": len(v)} if len(v) else None


def _summary(rows: list) -> dict:
    from cell.trainer.evaluate import wilson
    ok = sum(r["verified"] for r in rows)
    secs = [r["seconds"] for r in rows]
    scans = [s for r in rows for s in r["scans"]]
    moving = [s for s in scans if s.get("views")]           # scans that moved the camera
    errs = [s["error"] for s in moving if s.get("error")]   # a scan without views repeats the last one
    return dict(episodes=len(rows), success_rate=ok / len(rows), ci95=list(wilson(ok, len(rows))),
                truth_success_rate=(sum(bool(r["truth_verified"]) for r in rows) / len(rows)
                                    if any(r["truth_verified"] is not None for r in rows) else None),
                faults=sum(r["fault"] is not None for r in rows),
                verdict_disagrees=sum(r["truth_verified"] is not None and bool(r["truth_verified"]) != r["verified"]
                                      for r in rows),
                build_s_median=float(np.median(secs)), build_s_p95=float(np.percentile(secs, 95)),
                failed_plans_per_build=float(np.mean([r["failed_plans"] for r in rows])),
                scan_s=_stats([s["seconds"] for s in moving]), scan_views=_stats([len(s["views"]) for s in moving]),
                first_scan_s=_stats([s["seconds"] for r in rows for s in r["scans"][:1] if s.get("views")]),
                later_scan_s=_stats([s["seconds"] for r in rows for s in r["scans"][1:] if s.get("views")]),
                pick_place_s=_stats([x for r in rows for x in r["execute_s"]]),
                perception_error={k: _stats([x for e in errs for x in e[k]]) for k in ("centre_mm", "angle_deg", "length_mm")}
                if errs else None, perception_missing=sum(e["missing"] for e in errs))


def _report(args, rows: dict) -> dict:
    out = dict(designer=args.designer, policy=args.policy, low_level=args.low_level, search=args.search,
               seed=args.seed, plan_check=not args.no_plan_check, policy_first=args.policy_first,
               modes={m: _summary(r) for m, r in rows.items() if r}, rows=rows)
    if len(rows) == 1:                      # one mode: its figures at the top, as before
        (m, r), = rows.items()
        out.update(out["modes"][m])
    elif all(rows.values()):
        from cell.bench.paired import mcnemar_p
        a, b = rows["perception"], rows["ground_truth"]
        n = min(len(a), len(b))
        only_p = sum(a[i]["verified"] and not b[i]["verified"] for i in range(n))
        only_g = sum(b[i]["verified"] and not a[i]["verified"] for i in range(n))
        out["paired"] = dict(tasks=n, both=sum(a[i]["verified"] and b[i]["verified"] for i in range(n)),
                             only_perception=only_p, only_ground_truth=only_g,
                             difference_points=100.0 * (sum(r["verified"] for r in a[:n]) - sum(r["verified"] for r in b[:n])) / n,
                             mcnemar_p=mcnemar_p(only_p, only_g))
        # the same by what stood in the twin (the truth's verdict), not by what the cell said
        stood = [[bool(r["truth_verified"]) if r["truth_verified"] is not None else r["verified"] for r in x[:n]]
                 for x in (a, b)]
        tp = sum(p and not g for p, g in zip(*stood))
        tg = sum(g and not p for p, g in zip(*stood))
        out["paired_truth"] = dict(perception=sum(stood[0]), ground_truth=sum(stood[1]), only_perception=tp,
                                   only_ground_truth=tg, difference_points=100.0 * (sum(stood[0]) - sum(stood[1])) / n,
                                   mcnemar_p=mcnemar_p(tp, tg))
    return out


def _print_paired(out: dict):
    p, g, d = out["modes"]["perception"], out["modes"]["ground_truth"], out["paired"]
    print(f"\n{d['tasks']} tasks          perception        ground truth")
    print(f"built            {p['success_rate']:.3f}            {g['success_rate']:.3f}      "
          f"difference {d['difference_points']:+.1f} points (only perception {d['only_perception']}, "
          f"only ground truth {d['only_ground_truth']}, McNemar p = {d['mcnemar_p']:.3f})")
    t = out["paired_truth"]
    print(f"stood (truth)    {t['perception'] / d['tasks']:.3f}            {t['ground_truth'] / d['tasks']:.3f}      "
          f"difference {t['difference_points']:+.1f} points (only perception {t['only_perception']}, "
          f"only ground truth {t['only_ground_truth']}, McNemar p = {t['mcnemar_p']:.3f}); "
          f"the cell's verdict against the truth's: {p['verdict_disagrees']} of {d['tasks']} disagree")
    e = p["perception_error"] or {}
    for k, name in (("centre_mm", "block centre mm"), ("angle_deg", "in-plane angle deg"), ("length_mm", "length mm")):
        if e.get(k):
            print(f"error {name:18s} median {e[k]['median']:.2f}  p95 {e[k]['p95']:.2f}  (n = {e[k]['n']})")
    for key, name in (("first_scan_s", "first scan"), ("later_scan_s", "later scan"), ("pick_place_s", "pick-and-place")):
        if p.get(key):
            print(f"{name:16s} s  median {p[key]['median']:.2f}  p95 {p[key]['p95']:.2f}")
