"""`cell imitate`: DAgger rounds, the policy cloning the scripted designer on its own states.

Starts from a policy folder (--init), clones the scripted builds of the demonstration pool
first, then runs --rounds DAgger rounds on the headline distribution (cell/designer/imitate.py)
and writes the result as a policy folder (--out) with each round in its card and a log line
per round. A departure from the paper (docs/decisions.md).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from ..errors import UsageError
from ..tasks import HEADLINE


def add_args(p):
    p.add_argument("--init", required=True, help="policy folder to start from")
    p.add_argument("--out", required=True, help="policy folder to write (made or overwritten)")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--episodes", type=int, default=256, help="roll-outs per round")
    p.add_argument("--beta", type=float, default=0.5, help="the expert's share of the moves in round 1")
    p.add_argument("--decay", type=float, default=0.5, help="the expert's share shrinks by this each round")
    p.add_argument("--epochs", type=int, default=4, help="passes over the whole data set per round")
    p.add_argument("--lr", type=float, default=2.5e-4, help="Adam step size of the cloning")
    p.add_argument("--demo-tasks", type=int, default=3000, metavar="N",
                   help="scripted builds cloned first (the demonstration pool; 0: none)")
    p.add_argument("--low-level", choices=["teleport", "clearance", "motion"], default="clearance",
                   help="the low level of the roll-outs and the demonstrations (motion: the clearance check "
                        "stands in for the planner, as in training)")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--workers", type=int, default=None, help="roll-out processes (default: all cores)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--seed", type=int, default=0)


def _check(args):
    for name in ("rounds", "episodes", "epochs", "envs"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name}: a positive count, got {getattr(args, name)}")
    if args.demo_tasks < 0:
        raise UsageError(f"--demo-tasks: 0 or more, got {args.demo_tasks}")
    for name in ("beta", "decay"):
        v = getattr(args, name)
        if not (math.isfinite(v) and 0 <= v <= 1):
            raise UsageError(f"--{name}: a fraction in [0, 1], got {v}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise UsageError(f"--lr: a positive step size, got {args.lr}")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers: a positive count, got {args.workers}")
    if args.threads < 1:
        raise UsageError(f"--threads: a positive count, got {args.threads}")
    if Path(args.out).resolve() == Path(args.init).resolve():
        raise UsageError("--out: must differ from --init (the starting policy is kept)")


def run(args) -> int:
    _check(args)
    import torch
    from ..designer.demos import demo_pool
    from ..designer.imitate import ImitateConfig, Imitation
    from ..designer.policy_file import load_policy, save_policy
    from ..designer.scripted import Expert
    from ..designer.vec_env import VecEnv
    from ..tasks import TaskConfig

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model, card = load_policy(args.init)
    low = "clearance" if args.low_level == "motion" else args.low_level
    cfg = ImitateConfig(rounds=args.rounds, episodes=args.episodes, beta0=args.beta, decay=args.decay,
                        epochs=args.epochs, lr=args.lr, seed=args.seed)
    t0 = time.time()
    base_obs = base_act = None
    pool = None
    if args.demo_tasks:
        pool = demo_pool(args.demo_tasks, args.seed, low_level=low)
        base_obs, base_act = pool.obs, pool.actions
        print(f"imitate: {pool.summary['pairs']} pairs from {pool.summary['built']}/{args.demo_tasks} "
              f"scripted builds ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    im = Imitation(model, Expert(joint_gap=0.0 if low == "teleport" else None), cfg, base_obs, base_act)
    history = []
    if pool is not None:
        model.train()
        history.append(dict(round=0, pairs=len(im.act), nll=im.fit(cfg.epochs)))
        model.eval()
        print(f"imitate: round 0 (the pool alone) nll {history[-1]['nll']:.2f}", file=sys.stderr, flush=True)
    tasks = TaskConfig(n_choices=(HEADLINE["n_blocks"],), gap_range=HEADLINE["gap_range"])
    with VecEnv(min(args.envs, args.episodes), args.workers or os.cpu_count(), tasks, seed=args.seed,
                low_level=low, release_sigma=0.0 if low == "teleport" else 10.0) as venv:
        venv.seed(2 * 10 ** 6 + args.seed)        # streams apart from training's and evaluation's
        for _ in range(cfg.rounds):
            r = im.round(venv)
            history.append(r)
            print(f"imitate: round {r['round']} beta {r['beta']:.3f} labels {r['labels']} "
                  f"(learner agrees {r['agree']:.2f}) mixture success {r['mixture_success']:.2f} "
                  f"pairs {r['pairs']} nll {r['nll']:.2f} ({r['collect_s']:.0f} + {r['fit_s']:.0f} s)",
                  file=sys.stderr, flush=True)
    out = Path(args.out)
    save_policy(out, model, dict(
        name=out.name, low_level=args.low_level, init=str(args.init),
        training=dict(method="dagger (cell imitate)", config=asdict(cfg), demo_tasks=args.demo_tasks,
                      demo_pool=pool.summary if pool else None, rounds=history,
                      hours=round((time.time() - t0) / 3600, 3), init_card=card.get("name"))))
    (out / "imitate.json").write_text(json.dumps(history, indent=1))
    print(f"imitate: {len(history)} rounds in {time.time() - t0:.0f} s; policy {out}")
    return 0
