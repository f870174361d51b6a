"""`cell imitate`: the policy cloning a teacher on the states it reaches.

Starts from a policy folder (--init) and runs --rounds rounds on the headline distribution,
writing the result as a policy folder (--out) with each round in its card and a log line per
round. Two teachers (departures from the paper, docs/decisions.md): `--teacher scripted` (the
default) clones the demonstration pool's scripted builds first, then runs DAgger rounds with the
scripted designer labelling the states the policy reaches (cell/research/imitate.py);
`--teacher samples` is expert iteration from the policy's own best of --samples tempered
roll-outs per task (cell/research/selfimit.py).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from cell.core.errors import UsageError
from cell.core.tasks import HEADLINE


def add_args(p):
    p.add_argument("--init", required=True, help="policy folder to start from")
    p.add_argument("--out", required=True, help="policy folder to write (made or overwritten)")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--episodes", type=int, default=256, help="roll-outs per round")
    p.add_argument("--beta", type=float, default=0.5, help="the expert's share of the moves in round 1")
    p.add_argument("--decay", type=float, default=0.5, help="the expert's share shrinks by this each round")
    p.add_argument("--epochs", type=int, default=4, help="passes over the whole data set per round")
    p.add_argument("--lr", type=float, default=2.5e-4, help="Adam step size of the cloning")
    p.add_argument("--teacher", choices=["scripted", "samples"], default="scripted",
                   help="scripted: DAgger with the scripted designer; samples: the policy's own best "
                        "of --samples roll-outs per task")
    p.add_argument("--samples", type=int, default=8, help="--teacher samples: sampled roll-outs per task")
    p.add_argument("--min-wins", type=int, default=1,
                   help="--teacher samples: a task the argmax misses is taught if this many samples build it")
    p.add_argument("--new-only", action="store_true",
                   help="--teacher samples: label only the tasks the samples added, not the argmax's own builds")
    p.add_argument("--kl", type=float, default=0.0,
                   help="--teacher samples: weight of KL(starting policy || policy) on the states the argmax acted from (0: none)")
    p.add_argument("--temperature", type=float, default=1.0,
                   help="--teacher samples: the samples' softmax temperature")
    p.add_argument("--demo-tasks", type=int, default=None, metavar="N",
                   help="scripted builds cloned first (the demonstration pool; 0: none; default 3000 "
                        "with the scripted teacher, 0 with samples)")
    p.add_argument("--low-level", choices=["teleport", "clearance", "motion"], default="clearance",
                   help="the low level of the roll-outs and the demonstrations (motion: the clearance check "
                        "stands in for the planner, as in training)")
    p.add_argument("--keep-rounds", action="store_true", help="also write each round's policy to OUT/rounds/round-K")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--workers", type=int, default=None, help="roll-out processes (default: all cores)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--seed", type=int, default=0)


def _check(args):
    for name in ("rounds", "episodes", "epochs", "envs", "samples", "min_wins"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')}: a positive count, got {getattr(args, name)}")
    if args.demo_tasks is None:
        args.demo_tasks = 3000 if args.teacher == "scripted" else 0
    if not (math.isfinite(args.kl) and args.kl >= 0):
        raise UsageError(f"--kl: a weight >= 0, got {args.kl}")
    if not (math.isfinite(args.temperature) and args.temperature > 0):
        raise UsageError(f"--temperature: a positive number, got {args.temperature}")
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
    from cell.cli.common import check_inputs
    check_inputs(args, folders=("out",))


def run(args) -> int:
    _check(args)
    import torch

    from cell.core.tasks import TaskConfig
    from cell.designer.policy_file import load_policy, save_policy
    from cell.designer.scripted import Expert
    from cell.research.imitate import ImitateConfig, Imitation
    from cell.research.selfimit import BestOf
    from cell.trainer.demos import demo_pool
    from cell.trainer.vec_env import VecEnv

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model, card = load_policy(args.init)
    low = "clearance" if args.low_level == "motion" else args.low_level
    cfg = ImitateConfig(rounds=args.rounds, episodes=args.episodes, beta0=args.beta, decay=args.decay,
                        epochs=args.epochs, lr=args.lr, seed=args.seed, kl_coef=args.kl)
    t0 = time.time()
    base_obs = base_act = None
    pool = None
    if args.demo_tasks:
        pool = demo_pool(args.demo_tasks, args.seed, low_level=low)
        base_obs, base_act = pool.obs, pool.actions
        print(f"imitate: {pool.summary['pairs']} pairs from {pool.summary['built']}/{args.demo_tasks} "
              f"scripted builds ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    teacher = (BestOf(args.samples, args.temperature, args.seed, args.min_wins, own=not args.new_only) if args.teacher == "samples"
               else Expert(joint_gap=0.0 if low == "teleport" else None))
    im = Imitation(model, teacher, cfg, base_obs, base_act)
    history = []
    if pool is not None:
        model.train()
        history.append(dict(round=0, pairs=len(im.act), nll=im.fit(cfg.epochs)))
        model.eval()
        print(f"imitate: round 0 (the pool alone) nll {history[-1]['nll']:.2f}", file=sys.stderr, flush=True)

    def save(out: Path):
        save_policy(out, model, dict(
            name=out.name, low_level=args.low_level, parent=str(args.init),
            training=dict(method=("expert iteration, best of samples (cell imitate --teacher samples)"
                                  if args.teacher == "samples" else "dagger (cell imitate)"),
                          config=asdict(cfg), teacher=args.teacher, samples=args.samples,
                          temperature=args.temperature, min_wins=args.min_wins, new_only=args.new_only,
                          demo_tasks=args.demo_tasks, demo_pool=pool.summary if pool else None, rounds=history,
                          hours=round((time.time() - t0) / 3600, 3), init_card=card.get("name"))))
        (out / "imitate.json").write_text(json.dumps(history, indent=1))

    tasks = TaskConfig(n_choices=(HEADLINE["n_blocks"],), gap_range=HEADLINE["gap_range"])
    with VecEnv(min(args.envs, args.episodes), args.workers or os.cpu_count(), tasks, seed=args.seed,
                low_level=low, release_sigma=0.0 if low == "teleport" else 10.0) as venv:
        venv.seed(2 * 10 ** 6 + args.seed)        # streams apart from training's and evaluation's
        from cell.core.progress import Progress
        bar = Progress("imitate", cfg.rounds, "rounds")
        for _ in range(cfg.rounds):
            r = im.round(venv)
            history.append(r)
            bar.update(extra=f"nll {r['nll']:.2f}")
            if args.teacher == "samples":
                what = (f"argmax stands {r['greedy_success']:.3f}, samples found {r['found_by_samples']} more "
                        f"({r['won_by_one_sample']} won by one sample only) "
                        f"(best of {args.samples + 1}: {r['best_success']:.3f}) labels {r['labels']}")
            else:
                what = (f"beta {r['beta']:.3f} labels {r['labels']} (learner agrees {r['agree']:.2f}) "
                        f"mixture success {r['mixture_success']:.2f}")
            print(f"imitate: round {r['round']} {what} pairs {r['pairs']} nll {r['nll']:.2f} "
                  f"({r['collect_s']:.0f} + {r['fit_s']:.0f} s)", file=sys.stderr, flush=True)
            if args.keep_rounds:                   # each round's policy, to choose among them
                save(Path(args.out) / "rounds" / f"round-{r['round']}")
        bar.close()
    save(Path(args.out))
    print(f"imitate: {len(history)} rounds in {time.time() - t0:.0f} s; policy {args.out}")
    return 0
