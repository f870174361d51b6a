"""`cell bench search`: design search against its baselines on the headline distribution.

Tasks: 7 blocks, gap [0.55, 0.75] m, drawn with evaluation seeds (EVAL_SEED_BASE, disjoint
from training; task i is what `cell eval` env i meets first). Low level: teleport, or with
`--low-level motion` the motion low level of `cell train/eval`: every placement a designer
keeps must first plan as an xArm7 pick-and-place (planner.service.PlanCheck: grasps, OMPL,
Ruckig, every sample checked) from the state it is applied to, a failed plan being a no-op;
the plan is then collapsed to its end (teleport + settle), as the reference trains and
evaluates. Whole builds with the arm's motion played under dynamics are `cell bench builds`. Every
designer designs a whole sequence in FAST copies of the twin (exact replay); the sequence is
then carried out in an independent FAST twin (restored before each step, as a fresh scan
would be) and that twin's verdict is the result. A bridge counts when it stands after some
step <= 30 (the build loop stops at the first verified bridge; docs/reference.md §8 instead reads the
verdict at step 30). Standing sequences are also replayed open loop under the REFERENCE
settle schedule (the `cell build` twin) as a transfer check.

Rows: the open-loop policy (argmax, K=1, baseline a = search K=1), the search for each K,
the search with the largest K anchored on the scripted plan as well (what `cell build` runs
by default; its scripted placements are continuous), the scripted designer (b) and its plan
snapped to the action bins, random instructions with the search's budget (c), and the expensive offline search (d) on a subset, the ceiling: a
task is solvable when (d) or any row solves it.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from cell.core.paths import DEFAULT_TELEPORT_POLICY, DOCS

MD_START, MD_END = "<!-- bench:search:start -->", "<!-- bench:search:end -->"


def md_markers(low_level: str):
    """The table's place in the markdown file, one per low level."""
    if low_level == "teleport":
        return MD_START, MD_END
    return f"<!-- bench:search:{low_level}:start -->", f"<!-- bench:search:{low_level}:end -->"


def add_args(p):
    p.add_argument("--episodes", type=int, default=100, help="tasks (>= 100 for the headline figure)")
    p.add_argument("--ks", default="1,4,16,64", help="candidates per step, argmax included (1 = open loop)")
    p.add_argument("--beam", type=int, default=1, help="beam width of the search rows")
    p.add_argument("--budget", type=float, default=30.0, help="search budget, wall-clock seconds per bridge")
    p.add_argument("--random-ks", help="K of the random-instruction rows (default: the largest --ks; 0: none)")
    p.add_argument("--ceiling-episodes", type=int, default=20, help="subset for the ceiling (0: none)")
    p.add_argument("--ceiling-k", type=int, default=128)
    p.add_argument("--ceiling-beam", type=int, default=4)
    p.add_argument("--ceiling-budget", type=float, default=None, help="seconds per task (default: none)")
    p.add_argument("--horizon", type=int, default=30, help="design steps (30 = the MDP's horizon)")
    p.add_argument("--policy", default=str(DEFAULT_TELEPORT_POLICY), help="policy folder")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (tasks) and search seed")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="tasks designed in parallel")
    p.add_argument("--low-level", choices=["teleport", "motion"], default="teleport",
                   help="motion: every kept placement must plan as a pick-and-place (a failed plan is a no-op)")
    p.add_argument("--no-reference", action="store_true", help="skip the REFERENCE replay of standing bridges")
    p.add_argument("--md", default=str(DOCS / "search.md"), help="markdown file to put the table in ('' = none)")
    p.add_argument("--png", default=None, help="bar chart (default docs/search.png, docs/search-motion.png "
                                                "with --low-level motion; '' = none)")
    p.add_argument("--orders", action="store_true",
                   help="also the build default with the policy's rollout first and the scripted plan as "
                        "its fallback (the default order, with the motion low level, is the scripted plan first)")
    p.add_argument("--refine", type=int, default=0, metavar="N",
                   help="also the rows with refinement inside the bin, N poses per instruction (open loop, "
                        "the largest K's search, the snapped scripted designer; 0: none)")
    p.add_argument("--json", action="store_true", help="last line: one JSON object")


# -- tasks ----------------------------------------------------------------------------------------
def task_state(i: int, seed: int = 0) -> np.ndarray:
    """Task i of the bench: the first episode `cell eval` env i would meet (same seeding)."""
    from cell.trainer.evaluate import eval_task_state
    return eval_task_state(i, seed)


# -- variants -------------------------------------------------------------------------------------
def variants(args) -> list:
    """[(name, spec)]; spec is what a worker needs to build the designer."""
    ks = _ints(args.ks, "--ks")
    rks = [max(ks)] if args.random_ks is None else [k for k in _ints(args.random_ks, "--random-ks") if k > 0]
    out = [("open loop (a), K=1", dict(kind="open"))]
    out += [(f"search K={k}" + (f" B={args.beam}" if args.beam > 1 else ""),
             dict(kind="search", k=k, beam=args.beam, budget=args.budget)) for k in ks if k > 1]
    # what `cell build` runs by default, its own K and budget: the search anchored on the policy
    # and the scripted plan (with the motion low level the scripted plan first)
    from cell.runtime.build import DEFAULT_BUDGET_S, DEFAULT_SEARCH_K
    out += [(f"search K={DEFAULT_SEARCH_K} + scripted plan (build default)",
             dict(kind="search", k=DEFAULT_SEARCH_K, beam=1, budget=DEFAULT_BUDGET_S, scripted=True))]
    if getattr(args, "orders", False):
        out += [(f"search K={DEFAULT_SEARCH_K}, policy's rollout first, scripted plan as fallback",
                 dict(kind="search", k=DEFAULT_SEARCH_K, beam=1, budget=DEFAULT_BUDGET_S, scripted=True,
                      policy_first=True))]
    out += [("scripted (b)", dict(kind="scripted")), ("scripted, snapped to bins", dict(kind="scripted_q"))]
    out += [(f"random K={k} (c)", dict(kind="random", k=k, beam=args.beam, budget=args.budget)) for k in rks]
    r = getattr(args, "refine", 0)
    if r:
        out += [(f"open loop + refinement ({r} poses)", dict(kind="open", refine=r)),
                (f"search K={DEFAULT_SEARCH_K} + refinement ({r} poses)",
                 dict(kind="search", k=DEFAULT_SEARCH_K, beam=args.beam, budget=args.budget, refine=r)),
                (f"scripted, snapped to bins + refinement ({r} poses)", dict(kind="scripted_q", refine=r))]
    return out


def _ints(text, flag):
    from cell.core.errors import UsageError
    try:
        v = [int(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{flag}: expected comma-separated integers, got {text}") from None
    if not v or any(k < 0 for k in v):
        raise UsageError(f"{flag}: expected integers >= 0, got {text}")
    return v


_W = {}


def _init(policy, seed, horizon, reference, low_level="teleport"):
    import torch
    torch.set_num_threads(1)          # 9-token forwards: threads only add contention
    from cell.designer.policy_file import load_policy
    check = None
    if low_level == "motion":         # one planning world per worker, shared by its designers
        from cell.planner.service import PlanCheck
        check = PlanCheck(seed=seed)
    _W.update(model=load_policy(policy)[0], seed=seed, horizon=horizon, reference=reference, made={}, check=check)


def _designer(name, spec):
    from cell.designer.search import Search
    from cell.trainer import baselines
    made = _W["made"]
    if name not in made:
        m, seed, h, f = _W["model"], _W["seed"], _W["horizon"], _W["check"]
        kind = spec["kind"]
        r = spec.get("refine", 0)
        if kind == "open":
            d = baselines.open_loop(m, seed=seed, horizon=h, feasible=f, refine=r)
        elif kind == "search":
            # the build default: with the motion low level the scripted plan goes first (cell build)
            sc = spec.get("scripted", False) and ("first" if f is not None and not spec.get("policy_first") else True)
            d = Search(m, k=spec["k"], beam=spec["beam"], budget_s=spec["budget"], workers=0, seed=seed, horizon=h,
                       scripted=sc, feasible=f, refine=r)
        elif kind == "random":
            d = baselines.random_search(m, spec["k"], budget_s=spec["budget"], seed=seed, beam=spec["beam"], horizon=h,
                                        feasible=f)
        elif kind == "scripted":
            d = baselines.Scripted(feasible=f)
        elif kind == "scripted_q":
            d = baselines.Scripted(quantize=True, feasible=f, refine=r, model=m if r else None)
        elif kind == "ceiling":
            d = baselines.Ceiling(m, k=spec["k"], beam=spec["beam"], seed=seed, budget_s=spec["budget"], feasible=f)
            d.search.horizon = h
        else:
            raise ValueError(kind)
        made[name] = d
    return made[name]


def _job(job):
    name, spec, i = job
    from cell.designer.mdp import DesignEnv
    from cell.designer.search import carry_out, restore, simulate
    from cell.sim_twin.world import FAST, REFERENCE
    state0 = task_state(i, _W["seed"])
    d = _designer(name, spec)
    check = _W["check"]
    c0 = (check.checks, check.failed, check.seconds) if check else (0, 0, 0.0)
    r = d.design(state0)
    plans = ((check.checks - c0[0], check.failed - c0[1], check.seconds - c0[2]) if check else (0, 0, 0.0))
    # carry the sequence out in an independent twin: restored before each step (a fresh scan)
    twin = DesignEnv(profile=FAST, seed=1)
    s, verified, predicted_ok = state0, False, True
    for st, a in zip(r.states, r.actions):
        predicted_ok &= bool(np.array_equal(st, s))
        o = simulate(twin, s, a)
        s, verified = o.state, o.success
    twin.world.close()
    predicted_ok &= bool(np.array_equal(s, r.final_state)) and verified == r.success
    ref = None
    if _W["reference"] and verified:   # the same instructions, open loop, authors' settle schedule
        env = DesignEnv(profile=REFERENCE, seed=2)
        restore(env, state0)
        ok = False
        for a in r.actions:
            ok = carry_out(env, a).success
        ref = bool(ok)
        env.world.close()
    return dict(variant=name, task=i, success=bool(verified), predicted_match=predicted_ok, steps=r.steps,
                design_s=r.design_s, sims=r.sims, budget_exhausted=bool(r.info.get("budget_exhausted")),
                source=r.info.get("source") or r.info.get("solved_by"), solved_by=r.info.get("solved_by"),
                reference=ref, plan_checks=plans[0], plan_failed=plans[1], plan_s=plans[2])


# -- run --------------------------------------------------------------------------------------------
def run(args) -> int:
    """Long: one benchmark's steps in order (variants, tasks, searches, the report), validated first."""
    from cell.core.errors import UsageError
    from cell.designer.policy_file import read_card
    from cell.trainer.evaluate import wilson
    if args.episodes < 1:
        raise UsageError("--episodes: must be >= 1")
    if args.budget is not None and args.budget < 0:
        raise UsageError("--budget: seconds >= 0")
    if not 1 <= args.horizon <= 30:
        raise UsageError("--horizon: 1..30")
    card = read_card(args.policy)
    rows = variants(args)
    n_ceil = min(args.ceiling_episodes, args.episodes)
    ceil_name = f"ceiling (d), K={args.ceiling_k} B={args.ceiling_beam}"
    ceil_spec = dict(kind="ceiling", k=args.ceiling_k, beam=args.ceiling_beam, budget=args.ceiling_budget)
    jobs = [(ceil_name, ceil_spec, i) for i in range(n_ceil)]
    order = sorted(rows, key=lambda r: -(r[1].get("k", 0)))          # expensive rows first
    jobs += [(name, spec, i) for name, spec in order for i in range(args.episodes)]
    t0 = time.monotonic()
    results = []
    initargs = (args.policy, args.seed, args.horizon, not args.no_reference, args.low_level)
    from cell.core.progress import Progress
    with Progress("bench search", len(jobs), "designs") as bar:
        if args.jobs <= 1:
            _init(*initargs)
            for job in jobs:
                results.append(_job(job))
                bar.update()
        else:
            import multiprocessing as mp
            ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(args.jobs, initializer=_init, initargs=initargs) as pool:
                for res in pool.imap_unordered(_job, jobs):
                    results.append(res)
                    bar.update()
    wall = time.monotonic() - t0

    by = {}
    for r in results:
        by.setdefault(r["variant"], []).append(r)
    subset = set(range(n_ceil))
    solved = {r["task"] for r in results if r["task"] in subset and r["success"]}
    table = []
    for name, spec in rows + ([(ceil_name, ceil_spec)] if n_ceil else []):
        rs = sorted(by.get(name, []), key=lambda r: r["task"])
        k = sum(r["success"] for r in rs)
        n = len(rs)
        ts = np.array([r["design_s"] for r in rs]) if rs else np.zeros(1)
        sub = [r for r in rs if r["task"] in subset]
        refs = [r["reference"] for r in rs if r["reference"] is not None]
        table.append(dict(
            designer=name, k=spec.get("k", 1 if spec["kind"] == "open" else None), beam=spec.get("beam"),
            budget_s=spec.get("budget"), episodes=n, successes=k, success_rate=k / max(n, 1),
            ci95=list(wilson(k, n)),
            subset_successes=sum(r["success"] for r in sub), subset=len(sub),
            of_solvable=(sum(r["success"] for r in sub) / len(solved)) if solved and sub else None,
            design_s_median=float(np.median(ts)), design_s_p95=float(np.percentile(ts, 95)),
            sims_mean=float(np.mean([r["sims"] for r in rs])) if rs else 0.0,
            steps_mean=float(np.mean([r["steps"] for r in rs])) if rs else 0.0,
            budget_exhausted=sum(r["budget_exhausted"] for r in rs),
            predicted_mismatch=sum(not r["predicted_match"] for r in rs),
            reference_stands=(sum(refs), len(refs)),
            solved_by=_count([r["solved_by"] for r in rs]) if spec["kind"] == "ceiling" else None,
            plan_checks_mean=float(np.mean([r["plan_checks"] for r in rs])) if rs else 0.0,
            plan_failed_mean=float(np.mean([r["plan_failed"] for r in rs])) if rs else 0.0,
            plan_s_median=float(np.median([r["plan_s"] for r in rs])) if rs else 0.0))
    out = dict(policy=str(args.policy), policy_env_steps=(card.get("training") or {}).get("env_steps"),
               policy_saved=card.get("saved"), episodes=args.episodes, ceiling_subset=n_ceil,
               solvable=len(solved), solvable_fraction=(len(solved) / n_ceil) if n_ceil else None,
               seed=args.seed, horizon=args.horizon, budget_s=args.budget, jobs=args.jobs, low_level=args.low_level,
               cpus=os.cpu_count(), wall_s=wall, command=_command(args), rows=table,
               tasks={r["designer"]: [x["success"] for x in sorted(by[r["designer"]], key=lambda x: x["task"])]
                      for r in table if r["designer"] in by})
    md = markdown(out)
    if args.png is None:
        args.png = str(DOCS / ("search.png" if args.low_level == "teleport" else f"search-{args.low_level}.png"))
    if args.md:
        write_md(Path(args.md), md, *md_markers(args.low_level))
    if args.png:
        plot(out, Path(args.png))
    if args.json:
        print(json.dumps(out))
    else:
        print(md)
        if args.md:
            print(f"table: {args.md}")
        if args.png:
            print(f"chart: {args.png}")
    return 0


def _count(xs):
    c = {}
    for x in xs:
        c[str(x)] = c.get(str(x), 0) + 1
    return c


def _command(args) -> str:
    """The exact command line, rebuilt from the parsed arguments."""
    parts = ["cell bench search", f"--episodes {args.episodes}", f"--ks {args.ks}"]
    if args.beam != 1:
        parts.append(f"--beam {args.beam}")
    parts.append(f"--budget {args.budget:g}")
    if args.random_ks is not None:
        parts.append(f"--random-ks {args.random_ks}")
    parts += [f"--ceiling-episodes {args.ceiling_episodes}", f"--ceiling-k {args.ceiling_k}",
              f"--ceiling-beam {args.ceiling_beam}"]
    if args.ceiling_budget is not None:
        parts.append(f"--ceiling-budget {args.ceiling_budget:g}")
    if args.horizon != 30:
        parts.append(f"--horizon {args.horizon}")
    if Path(args.policy).resolve() != DEFAULT_TELEPORT_POLICY.resolve():
        parts.append(f"--policy {args.policy}")
    parts += [f"--seed {args.seed}", f"--jobs {args.jobs}"]
    if args.low_level != "teleport":
        parts.append(f"--low-level {args.low_level}")
    if args.no_reference:
        parts.append("--no-reference")
    return " ".join(parts)


# -- reports ------------------------------------------------------------------------------------------
def markdown(out) -> str:
    lines = [f"Command: `{out['command']}`  ",
             f"Policy `{out['policy']}` ({out['policy_env_steps']} env steps, saved {out['policy_saved']}); "
             f"{out['episodes']} headline tasks (7 blocks, gap 0.55-0.75 m, evaluation seeds, seed {out['seed']}); "
             f"{out.get('low_level', 'teleport')} low level; horizon {out['horizon']}; {out['jobs']} tasks in parallel on "
             f"{out['cpus']} CPUs; wall {out['wall_s'] / 60:.1f} min.  "]
    if out["ceiling_subset"]:
        lines.append(f"Ceiling subset: the first {out['ceiling_subset']} tasks; solvable (by the ceiling search or "
                     f"any row): {out['solvable']}/{out['ceiling_subset']}.")
    lines += ["", "| designer | K | budget s | success | 95 % CI | subset / solvable | design s median | p95 | "
              "sims / bridge | budget hit | REFERENCE replay stands |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in out["rows"]:
        lo, hi = r["ci95"]
        sub = f"{r['subset_successes']}/{out['solvable']}" if out["ceiling_subset"] and r["subset"] else "—"
        if r["of_solvable"] is not None:
            sub += f" ({r['of_solvable']:.2f})"
        ref = f"{r['reference_stands'][0]}/{r['reference_stands'][1]}" if r["reference_stands"][1] else "—"
        budget = "—" if r["budget_s"] is None else f"{r['budget_s']:g}"
        k = "—" if r["k"] is None else (f"{r['k']}" + (f" B{r['beam']}" if (r["beam"] or 1) > 1 else ""))
        lines.append(f"| {r['designer']} | {k} | {budget} | {r['successes']}/{r['episodes']} "
                     f"({r['success_rate']:.2f}) | {lo:.2f}-{hi:.2f} | {sub} | {r['design_s_median']:.2f} | "
                     f"{r['design_s_p95']:.2f} | {r['sims_mean']:.0f} | {r['budget_exhausted']} | {ref} |")
    if out.get("low_level", "teleport") != "teleport":
        lines += ["", "Plan checks per bridge (the planner asked, of them failed; median planning s per bridge): "
                  + "; ".join(f"{r['designer']}: {r['plan_checks_mean']:.1f}, {r['plan_failed_mean']:.1f}, "
                              f"{r['plan_s_median']:.1f} s" for r in out["rows"]) + "."]
    full = {k: v for k, v in out.get("tasks", {}).items() if len(v) == out["episodes"]}
    if full:    # a lower bound on the solvable tasks over all of them, not only the ceiling subset
        anyrow = [any(v[i] for v in full.values()) for i in range(out["episodes"])]
        lines += ["", f"Solved by at least one designer: {sum(anyrow)}/{out['episodes']} tasks; of those, "
                  + "; ".join(f"{k}: {sum(a and b for a, b in zip(v, anyrow))}/{sum(anyrow)}" for k, v in full.items())
                  + "."]
    base = next((v for k, v in full.items() if k.startswith("open loop (a)")), None)
    if base is not None:        # each row against the open loop, task by task (exact McNemar)
        from cell.bench.paired import mcnemar_p
        parts = []
        for k, v in full.items():
            if v is base:
                continue
            only_row = sum(b and not a for a, b in zip(base, v))
            only_open = sum(a and not b for a, b in zip(base, v))
            parts.append(f"{k}: +{only_row} / -{only_open}, p = {mcnemar_p(only_row, only_open):.3g}")
        lines += ["", "Paired against the open loop (tasks only this row built / only the open loop built, "
                  "McNemar): " + "; ".join(parts) + "."]
    bad = sum(r["predicted_mismatch"] for r in out["rows"])
    lines += ["", f"Simulated outcome vs the independent twin: {bad} mismatches over "
              f"{sum(r['episodes'] for r in out['rows'])} designs."]
    ceil = [r for r in out["rows"] if r["solved_by"]]
    if ceil:
        lines.append(f"Ceiling tasks solved by: {ceil[0]['solved_by']}.")
    return "\n".join(lines) + "\n"


def write_md(path: Path, block: str, start: str = MD_START, end: str = MD_END):
    text = path.read_text() if path.exists() else "# Design search\n\n"
    body = f"{start}\n{block}{end}"
    if start in text and end in text:
        a, rest = text.split(start, 1)
        _, b = rest.split(end, 1)
        text = a + body + b
    else:
        text = text.rstrip() + "\n\n## Measured\n\n" + body + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def plot(out, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = out["rows"]
    names = [r["designer"] for r in rows]
    rate = np.array([r["success_rate"] for r in rows])
    # clipped: at a rate of 1 the interval's upper end can sit a rounding error below it
    lo = np.clip(rate - np.array([r["ci95"][0] for r in rows]), 0, None)
    hi = np.clip(np.array([r["ci95"][1] for r in rows]) - rate, 0, None)
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw=dict(width_ratios=[3, 2]))
    x = np.arange(len(rows))
    colours = ["#999" if "ceiling" in n else "#c07030" if "scripted" in n else "#7a7" if "random" in n
               else "#3a6ea5" for n in names]
    a.bar(x, rate, yerr=[lo, hi], color=colours, capsize=3)
    if out.get("solvable_fraction") is not None:
        a.axhline(out["solvable_fraction"], ls="--", c="k", lw=1, label="solvable (ceiling subset)")
        a.legend(loc="upper left", fontsize=8)
    a.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
    a.set_ylim(0, 1.05)
    a.set_ylabel("bridges standing (95 % CI)")
    a.set_title(f"headline tasks, {out.get('low_level', 'teleport')} ({out['episodes']} tasks)", fontsize=10)
    med = np.array([max(r["design_s_median"], 1e-4) for r in rows])
    p95 = np.array([max(r["design_s_p95"], 1e-4) for r in rows])
    b.bar(x - 0.2, med, 0.4, label="median", color="#3a6ea5")
    b.bar(x + 0.2, p95, 0.4, label="p95", color="#a5c8e8")
    b.set_yscale("log")
    b.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
    b.set_ylabel("design time per bridge [s]")
    b.legend(fontsize=8)
    fig.suptitle(f"cell bench search — policy at {out['policy_env_steps']} env steps", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["add_args", "run", "task_state", "variants", "markdown"]
