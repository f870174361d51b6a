"""Evaluation (docs/reference.md §8): argmax actions, no restarts, seeds disjoint from training's.

Training env k draws from SeedSequence([seed, k]); evaluation re-seeds env k with
SeedSequence([EVAL_SEED_BASE + seed, k]), a different stream for any training seed < 10^6.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from cell.core.tasks import TaskConfig
from cell.designer.refusals import ON_REFUSAL, RefusalMemory, act_avoiding
from cell.designer.spec import HORIZON

EVAL_SEED_BASE = 10 ** 6
GAP_BAND = 0.05           # metres: the report's success by gap width
# how an episode that did not build ended, read from its last step: the designer no-oped
# (it stopped on an unbuilt structure), its last instruction was refused by the low level
# (with argmax and `repeat` it is stuck on it), or it was still moving blocks
ENDINGS = ("built", "unbuilt: no-op", "unbuilt: refused", "unbuilt: moving")


def wilson(successes: int, n: int, z: float = 1.96) -> tuple:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def run_episodes(model, venv, cfg: TaskConfig, episodes: int, seed: int = 0, keep_final: bool = False,
                 sample: bool = False, on_refusal: str = "repeat", progress=None) -> dict:
    """Run `episodes` evaluation episodes on the vectorised envs with argmax actions (the
    paper's protocol), or actions sampled from the policy (`sample`, seeded: reproducible).
    on_refusal="next-block": after a refused instruction the argmax avoids the refused blocks
    until the scene changes, as the cell's designer does (refusals.py); "repeat" is the
    paper's protocol. The report counts the refusals by phase and reason."""
    if on_refusal not in ON_REFUSAL:
        raise ValueError(f"on_refusal: one of {ON_REFUSAL}, got {on_refusal!r}")
    gen = torch.Generator().manual_seed(EVAL_SEED_BASE + seed) if sample else None
    venv.set_cfg(cfg)
    venv.seed(EVAL_SEED_BASE + seed)
    results, finals, refusals = [], [], {}
    endings = dict.fromkeys(ENDINGS, 0)
    while len(results) < episodes:
        obs, states, ns, _ = venv.reset()
        gaps = [gap_of_state(st) for st in states]
        succ = np.zeros(len(ns), bool)
        memory = RefusalMemory(len(ns))
        for _ in range(HORIZON):
            if on_refusal == "next-block" and not sample and memory.any():
                a = act_avoiding(model, obs, memory.refused)
            else:
                with torch.no_grad():
                    a, _, _ = model.act(torch.as_tensor(obs), deterministic=not sample, generator=gen)
            a = a.numpy()
            obs, _, _, infos, states = venv.step(a)
            succ = np.array([i["success"] for i in infos])
            for e, i in enumerate(infos):
                memory.note(e, a[e, 0], bool(i.get("plan_failed")), bool(i.get("moved")))
                if i.get("plan_failed") and len(results) + e < episodes:
                    refusals[i["plan_failed"]] = refusals.get(i["plan_failed"], 0) + 1
        for e in range(len(ns)):
            if len(results) < episodes:
                results.append((int(ns[e]), bool(succ[e]), gaps[e]))
                endings[ending(bool(succ[e]), int(a[e, 0]), bool(infos[e].get("plan_failed")))] += 1
                if keep_final:
                    finals.append(states[e])
                if progress is not None:
                    progress.update()
    out = summarise(results, finals if keep_final else None)
    out["outcomes"] = results
    out["refusals"] = dict(sorted(refusals.items(), key=lambda kv: -kv[1]))
    out["endings"] = endings
    return out


def ending(built: bool, action_id: int, refused: bool) -> str:
    """One of ENDINGS for an episode whose last step had this action ID (0: no-op)."""
    if built:
        return ENDINGS[0]
    return ENDINGS[1] if action_id == 0 else ENDINGS[2] if refused else ENDINGS[3]


def gap_of_state(state) -> float:
    """The gap between the cliff faces of a World state vector, metres."""
    from cell.sim_twin.world import scene_from_state
    lo, hi = scene_from_state(np.asarray(state, np.float64))[0].faces
    return round(float(hi - lo), 4)


def summarise(results, finals=None) -> dict:
    """results: (N, success) or (N, success, gap) per episode. With gaps, `by_gap` groups
    them in GAP_BAND bands: where a policy's failures lie (the widest gaps, mostly)."""
    k = sum(r[1] for r in results)
    n = len(results)
    per_n = {}
    for nb in sorted({r[0] for r in results}):
        sub = [r[1] for r in results if r[0] == nb]
        per_n[str(nb)] = dict(success_rate=sum(sub) / len(sub), episodes=len(sub),
                              ci95=list(wilson(sum(sub), len(sub))))
    out = dict(success_rate=k / max(n, 1), ci95=list(wilson(k, n)), episodes=n, per_n=per_n)
    if results and all(len(r) > 2 for r in results):
        bands = {}
        for r in results:
            lo = math.floor(r[2] / GAP_BAND + 1e-9) * GAP_BAND
            bands.setdefault(f"{lo:.2f}-{lo + GAP_BAND:.2f}", []).append(r[1])
        out["by_gap"] = {b: dict(success_rate=sum(v) / len(v), episodes=len(v)) for b, v in sorted(bands.items())}
    if finals is not None:
        out["final_states"] = finals
    return out


# -- the design search, evaluated (what `cell eval --search K` runs) ------------------------------------
def eval_task_state(i: int, seed: int = 0, cfg=None) -> np.ndarray:
    """Task i of an evaluation with `seed`: the first episode `cell eval`'s env i meets
    (SeedSequence([EVAL_SEED_BASE + seed, i]), as VecEnv.seed), as a full state."""
    from cell.core.tasks import HEADLINE
    from cell.designer.mdp import DesignEnv
    from cell.sim_twin.world import FAST
    from cell.trainer.vec_env import env_seeds
    cfg = cfg or TaskConfig(n_choices=(HEADLINE["n_blocks"],), gap_range=HEADLINE["gap_range"])
    s = env_seeds(EVAL_SEED_BASE + seed, [i])[0]
    env = DesignEnv(cfg, FAST)
    env.seed(s)
    env.reset()
    state = env.get_state()
    env.world.close()
    return state


def evaluate_search(model, cfg, episodes: int, seed: int = 0, k: int = 16, beam: int = 1,
                    budget_s: float | None = 30.0, workers: int | None = None, keep_final: bool = False,
                    feasible=None, progress=None, refine: int = 0, refine_budget_s: float | None = 5.0) -> dict:
    """Success of the search over `episodes` evaluation tasks (a bridge standing after some
    step <= horizon), in the format of evaluate.summarise plus design times."""
    from cell.designer.search import Search
    with Search(model, k=k, beam=beam, budget_s=budget_s, workers=workers, seed=seed, feasible=feasible,
                refine=refine, refine_budget_s=refine_budget_s) as srch:
        out = evaluate_designer(srch, cfg, episodes, seed, keep_final, progress)
    out.update(search=dict(k=k, beam=beam, budget_s=budget_s))
    return out


def evaluate_designer(designer, cfg, episodes: int, seed: int = 0, keep_final: bool = False, progress=None) -> dict:
    """Any designer with `design(state) -> DesignResult` (the search, the scripted designer)
    over `episodes` evaluation tasks: summarise's format plus design times."""
    results, times, finals = [], [], []
    for i in range(episodes):
        r = designer.design(eval_task_state(i, seed, cfg))
        results.append((int(r.final_state[0]), bool(r.success), gap_of_state(r.final_state)))
        times.append(r.design_s)
        finals.append(r.final_state)
        if progress is not None:
            progress.update()
    out = summarise(results, finals if keep_final else None)
    out.update(outcomes=results, design_s=times, design_s_median=float(np.median(times)),
               design_s_p95=float(np.percentile(times, 95)))
    return out
