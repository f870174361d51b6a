"""`cell train`: train a designer with PPG + PMR + inverse dynamics, resumable in chunks.

Full checkpoints go to runs/RUN/checkpoint/ (ignored by git); the best policy by evaluation
is exported to --export (a policy folder) together with a small resume point (weights,
optimisers, counters, curriculum, RNGs, the top of the PMR store) that is fit to commit.
"""
from __future__ import annotations

import math

import json
import signal
import sys
import time
from dataclasses import asdict, fields
from pathlib import Path

from ..errors import UsageError
from ..paths import RUNS


def add_args(p):
    p.add_argument("--run", help="run name (folder under runs/); default: a timestamp")
    p.add_argument("--resume", metavar="RUN", help="resume a run: a run name or a checkpoint folder")
    p.add_argument("--steps", type=float, default=2e7, help="total env steps (default 2e7)")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--workers", type=int, default=None,
                   help="rollout processes (default: all cores); on --resume, overrides the run's")
    p.add_argument("--steps-per-iter", type=int, default=120, help="per env, a multiple of 30")
    p.add_argument("--minibatch", type=int, default=2048)
    p.add_argument("--pmr", choices=["td", "uniform", "aux", "none"], default="td")
    p.add_argument("--pmr-recompute-every", type=int, default=65_536, metavar="STEPS",
                   help="env steps between full PMR priority recomputes (default 65536, the reference's "
                        "iteration; 0: after every iteration)")
    p.add_argument("--no-aux", action="store_true", help="disable the inverse-dynamics loss")
    p.add_argument("--blocks-choices", default="3,5,7", help="N drawn uniformly from these")
    p.add_argument("--gap-hard", action="store_true", help="train only on the hard gap range of each N")
    p.add_argument("--block", choices=["reference", "standard"], default="reference", help="attention block")
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--heads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--export", help="policy folder for the best policy (e.g. policies/bridge-teleport)")
    p.add_argument("--resume-point", default=None, help="small committed resume point (default EXPORT/resume)")
    p.add_argument("--checkpoint-every", type=float, default=300.0, help="seconds")
    p.add_argument("--eval-every", type=int, default=10, help="iterations (0: never)")
    p.add_argument("--eval-episodes", type=int, default=64, help="per N")
    p.add_argument("--device", default=None, help="cpu (default) or cuda; on --resume, overrides the run's")
    p.add_argument("--threads", type=int, default=None,
                   help="learner torch threads (default: torch's choice, all cores); 1 keeps the learner "
                        "steady when other work shares the cores; on --resume, overrides the run's")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--address", help="Ray cluster address (with --backend ray)")
    p.add_argument("--init", help="start from this policy folder (fine-tuning)")
    p.add_argument("--low-level", choices=["teleport", "motion", "mixed", "clearance"], default="teleport",
                   help="motion: every instruction must plan as an xArm7 pick-and-place (fine-tuning); "
                        "mixed: motion with probability = the current success rate; clearance: teleport, "
                        "but a block whose target overlaps another body is not moved (a cheap stand-in "
                        "for the planner's commonest refusal; not in the paper)")
    p.add_argument("--strict-targets", action="store_true",
                   help="clearance/motion: a target overlapping a neighbour is a no-op, as in the reference "
                        "(default: it moves to the nearest clear pose within 3 cm sideways, 3 cm up)")
    p.add_argument("--lr", type=float, default=None,
                   help="Adam step size (default 2.5e-4, the reference's); on --resume, the step from here on")
    p.add_argument("--refusal-penalty", type=float, default=None, metavar="R",
                   help="subtracted from the reward of a step whose placement the low level refused (a "
                        "departure from the paper, default 0; the success reward is 0.1 per step; on "
                        "--resume, overrides the run's)")
    p.add_argument("--reach-penalty", type=float, default=None, metavar="R",
                   help="subtracted from the reward of a step whose target is out of reach, the block "
                        "going back to its slot (a departure from the paper, default 0; on --resume, "
                        "overrides the run's)")
    p.add_argument("--release-force", type=float, default=None,
                   help="sigma of the random release force, N (default 10 with motion, else 0)")
    p.add_argument("--from-recordings", metavar="DIR", help="learn from the cell's recordings: their tasks "
                   "and the states right before their failures")
    p.add_argument("--mix", type=float, default=0.5, help="share of recorded tasks at fresh resets")
    p.add_argument("--demo-resets", type=float, default=None, metavar="RATE",
                   help="probability that a fresh reset starts from a scripted partial bridge (a departure "
                        "from the paper, default 0; on --resume, overrides the run's)")
    p.add_argument("--demo-bc", type=float, default=None, metavar="COEF",
                   help="weight of behaviour cloning on the scripted builds' actions (a departure from the "
                        "paper, default 0; on --resume, overrides the run's)")
    p.add_argument("--demo-tasks", type=int, default=None, metavar="N",
                   help="scripted builds in the demonstration pool (default 600)")
    p.add_argument("--gap-min", type=float, default=None, metavar="M",
                   help="with --gap-max: every training task's gap (cliff face to face, metres) from this "
                        "range, whatever N; the demonstrations' too (default: by N, the paper's; the in-run "
                        "evaluation stays the headline; on --resume, overrides the run's)")
    p.add_argument("--gap-max", type=float, default=None, metavar="M")
    p.add_argument("--max-minutes", type=float, default=0, help="stop after this wall time (0: no limit)")
    p.add_argument("--quiet", action="store_true")


def _config_from_args(args):
    from ..designer.ppg import TrainConfig
    from ..designer.policy import PolicyConfig
    try:
        choices = tuple(int(x) for x in args.blocks_choices.split(","))
    except ValueError:
        raise UsageError(f"--blocks-choices: expected integers like 3,5,7, got {args.blocks_choices}") from None
    if any(not 1 <= n <= 7 for n in choices):
        raise UsageError("--blocks-choices: each N must be within 1..7")
    if args.steps_per_iter <= 0 or args.steps_per_iter % 30:
        raise UsageError("--steps-per-iter: must be a positive multiple of 30 (the horizon)")
    if args.envs < 1 or args.minibatch < 1 or args.steps <= 0:
        raise UsageError("--envs, --minibatch and --steps must be positive")
    _check_runtime(args)
    try:
        pcfg = PolicyConfig(width=args.width, heads=args.heads, block=args.block)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if not 0 <= args.mix <= 1:
        raise UsageError(f"--mix: a probability in [0, 1], got {args.mix}")
    if args.pmr_recompute_every < 0:
        raise UsageError(f"--pmr-recompute-every: env steps, 0 or more, got {args.pmr_recompute_every}")
    _check_demos(args)
    sigma = args.release_force if args.release_force is not None else (10.0 if args.low_level != "teleport" else 0.0)
    return TrainConfig(lr=TrainConfig.lr if args.lr is None else args.lr, init=args.init, low_level=args.low_level, release_sigma=sigma, repair=not args.strict_targets,
                       refusal_penalty=args.refusal_penalty or 0.0, reach_penalty=args.reach_penalty or 0.0,
                       gap_range=(args.gap_min, args.gap_max) if args.gap_min is not None else None,
                       hard_only=args.gap_hard, recordings=args.from_recordings, mix=args.mix, total_steps=int(args.steps), n_envs=args.envs, n_workers=args.workers or 0,
                       steps_per_iter=args.steps_per_iter, minibatch=args.minibatch, pmr=args.pmr,
                       pmr_recompute_every=args.pmr_recompute_every, aux_coef=0.0 if args.no_aux else 0.1, n_choices=choices, seed=args.seed,
                       checkpoint_every_s=args.checkpoint_every, eval_every=args.eval_every,
                       eval_episodes=args.eval_episodes, device=args.device or "cpu",
                       threads=args.threads or 0, policy=pcfg.to_dict(), demo_rate=args.demo_resets or 0.0,
                       demo_bc_coef=args.demo_bc or 0.0, demo_tasks=600 if args.demo_tasks is None else args.demo_tasks)


def _check_demos(args):
    if args.demo_resets is not None and not 0 <= args.demo_resets <= 1:
        raise UsageError(f"--demo-resets: a probability in [0, 1], got {args.demo_resets}")
    if args.demo_bc is not None and not args.demo_bc >= 0:
        raise UsageError(f"--demo-bc: a weight >= 0, got {args.demo_bc}")
    if args.demo_tasks is not None and args.demo_tasks < 1:
        raise UsageError(f"--demo-tasks: a positive count, got {args.demo_tasks}")
    if (args.gap_min is None) != (args.gap_max is None):
        raise UsageError("--gap-min/--gap-max: give both or neither")
    if args.gap_min is not None and not (math.isfinite(args.gap_min) and math.isfinite(args.gap_max)
                                         and 0 < args.gap_min <= args.gap_max):
        raise UsageError(f"--gap-min/--gap-max: need 0 < min <= max (metres), got {args.gap_min}, {args.gap_max}")
    if args.lr is not None and not (math.isfinite(args.lr) and 0 < args.lr < 1):
        raise UsageError(f"--lr: a step size in (0, 1), got {args.lr}")
    for flag in ("refusal_penalty", "reach_penalty"):
        v = getattr(args, flag)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise UsageError(f"--{flag.replace('_', '-')}: a reward >= 0, got {v}")


def _check_runtime(args):
    """--device, --threads and --workers: how the run computes, not what it learns (resume may change them)."""
    if args.workers is not None and args.workers < 0:
        raise UsageError(f"--workers: 0 (all cores) or a positive count, got {args.workers}")
    if args.threads is not None and args.threads < 0:
        raise UsageError(f"--threads: 0 (torch's choice) or a positive count, got {args.threads}")
    if args.device and args.device.startswith("cuda"):
        import torch
        if not torch.cuda.is_available():
            raise UsageError("--device cuda: no CUDA device is available here")
    elif args.device not in (None, "cpu"):
        raise UsageError(f"--device: cpu or cuda, got {args.device}")


# options that may change on --resume what a run learns from there on: (argument, TrainConfig field)
RESUME_OVERRIDES = (("demo_resets", "demo_rate"), ("demo_bc", "demo_bc_coef"), ("demo_tasks", "demo_tasks"),
                    ("refusal_penalty", "refusal_penalty"), ("reach_penalty", "reach_penalty"),
                    ("lr", "lr"))


def _resolve_resume(name) -> Path:
    p = Path(name)
    for cand in (p, RUNS / name / "checkpoint", p / "checkpoint", p / "resume"):
        if (cand / "trainer.pt").exists():
            return cand
    raise UsageError(f"--resume {name}: no checkpoint found (looked for trainer.pt in {p}, runs/{name}/checkpoint)")


def run(args) -> int:
    import torch
    from ..designer.ppg import ScalarLog, Trainer, TrainConfig
    from ..designer.env import N_BINS
    from ..designer.policy_file import load_policy, read_card, record_training, save_policy

    if args.backend == "ray":
        try:
            import ray  # noqa: F401  (only: is it installed?)
        except ImportError:
            raise UsageError("--backend ray: ray is not installed (pip install 'bridge-cell[ray]')") from None
    init = None
    if args.resume:
        ck = _resolve_resume(args.resume)
        saved = torch.load(ck / "trainer.pt", weights_only=False, map_location="cpu")
        cfg = TrainConfig(**{f.name: saved["cfg"][f.name] for f in fields(TrainConfig) if f.name in saved["cfg"]})
        bins = cfg.policy.get("n_bins", 64)
        if bins != N_BINS:
            raise UsageError(f"--resume {args.resume}: trained with {bins} pose bins, this code uses {N_BINS}; "
                             f"start a new run from its export with --init")
        cfg.n_choices = tuple(cfg.n_choices)
        if "repair" not in saved["cfg"]:   # a run from before target repair goes on without it
            cfg.repair = False
        if args.steps != 2e7:
            cfg.total_steps = int(args.steps)
        _check_runtime(args)
        if args.device:
            cfg.device = args.device
        if args.threads is not None:
            cfg.threads = args.threads
        if args.workers is not None:
            cfg.n_workers = args.workers
        _check_demos(args)
        for flag, name in RESUME_OVERRIDES:   # changes what the run learns from here on: the card says so
            if getattr(args, flag) is not None:
                setattr(cfg, name, getattr(args, flag))
        if args.gap_min is not None:
            cfg.gap_range = (args.gap_min, args.gap_max)
        run_dir = ck.parent if ck.name == "checkpoint" else RUNS / (args.run or ck.parent.name)
    else:
        cfg = _config_from_args(args)
        run_dir = RUNS / (args.run or time.strftime("%Y%m%d-%H%M%S"))
        if (run_dir / "checkpoint" / "trainer.pt").exists():
            raise UsageError(f"run {run_dir.name} exists; use --resume {run_dir.name} or another --run")
        if args.init:
            # a coarser-grid policy (the paper's 64 bins) starts with its mass spread over ours
            init, _ = load_policy(args.init, widen="interp")
    run_dir.mkdir(parents=True, exist_ok=True)
    export = Path(args.export) if args.export else None
    resume_point = Path(args.resume_point) if args.resume_point else (export / "resume" if export else None)

    trainer = Trainer(cfg, run_dir, init_policy=init)
    if trainer.demo is not None:
        d = trainer.demo_summary
        print(f"train: demonstrations from {d['built']}/{d['tasks']} standing scripted builds (N {d['ns']}): "
              f"restarts at rate {cfg.demo_rate} from {d['states']} states, behaviour cloning x {cfg.demo_bc_coef} "
              f"on {d['pairs']} pairs", file=sys.stderr)
    trainer.open_envs(args.backend, args.address)
    if args.resume:
        trainer.load_checkpoint(ck)
    log = ScalarLog(run_dir)
    chunk = dict(start_steps=trainer.env_steps, start=time.strftime("%Y-%m-%dT%H:%M:%S"))
    if cfg.demo_rate or cfg.demo_bc_coef:
        chunk.update(demo_rate=cfg.demo_rate, demo_bc_coef=cfg.demo_bc_coef)
    if cfg.refusal_penalty or cfg.reach_penalty:
        chunk.update(refusal_penalty=cfg.refusal_penalty, reach_penalty=cfg.reach_penalty)
    if cfg.gap_range:
        chunk.update(gap_range=list(cfg.gap_range))
    if cfg.lr != TrainConfig.lr:
        chunk.update(lr=cfg.lr)
    card_chunks = []
    if export and (export / "policy.json").exists():
        try:
            card = read_card(export)
        except UsageError:
            card = {}
        card_chunks = card.get("training", {}).get("chunks", [])
        if cfg.init is None:   # a checkpoint from before the config kept it: the card still does
            cfg.init = card.get("init")
    (run_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    t0 = last_ck = time.time()
    start_steps, first_iter = trainer.env_steps, trainer.iter

    def this_chunk():
        return dict(chunk, end_steps=trainer.env_steps, hours=round((time.time() - t0) / 3600, 3),
                    iterations=[first_iter + 1, trainer.iter])

    def export_policy(evals):
        if not export:
            return
        save_policy(export, trainer.model, dict(
            name=export.name, low_level=cfg.low_level,
            recordings=trainer.recorded.files if trainer.recorded else [],
            init=cfg.init,
            training=dict(env_steps=trainer.env_steps, hours=round(trainer.train_seconds / 3600, 3),
                          iterations=trainer.iter, run=str(run_dir.name), config=asdict(cfg),
                          chunks=card_chunks + [this_chunk()]),
            evaluation=dict(during_training=evals, protocol="argmax, no restarts, hard gap range per N")),
            aux=trainer.aux)

    def checkpoint():
        trainer.save_checkpoint(run_dir / "checkpoint")
        if resume_point:
            trainer.save_checkpoint(resume_point, pmr_items=2000)

    # Ctrl-C / SIGTERM stop at the next iteration boundary, so the checkpoint written on the way
    # out is a consistent one (an interrupt inside a rollout would leave worker replies unread).
    # A second Ctrl-C aborts at once and keeps the last periodic checkpoint untouched.
    stop = _StopFlag()
    clean = True
    try:
        while trainer.env_steps < cfg.total_steps and not stop.set:
            stats = trainer.iteration()
            if cfg.eval_every and trainer.iter % cfg.eval_every == 0:
                ev = trainer.evaluate()
                stats.update(ev)
                score = ev.get(f"eval_hard_{max(cfg.n_choices)}", 0.0) + 1e-3 * sum(ev.values())
                if score > trainer.best:
                    trainer.best = score
                    export_policy(ev)
            stats["wall_steps_per_s"] = (trainer.env_steps - start_steps) / (time.time() - t0)
            log.write(stats)
            if not args.quiet:
                _progress(trainer, cfg, stats, t0, start_steps)
            if time.time() - last_ck > cfg.checkpoint_every_s:
                checkpoint()
                last_ck = time.time()
            if args.max_minutes and time.time() - t0 > args.max_minutes * 60:
                break
    except KeyboardInterrupt:
        clean = False
        print("\ntrain: aborted mid-iteration; the last periodic checkpoint is kept", file=sys.stderr)
    finally:
        stop.restore()
        if clean:
            checkpoint()
            if export and (export / "policy.json").exists():   # this chunk in the card, exported or not
                record_training(export, card_chunks + [this_chunk()], dict(
                    iterations=trainer.iter, env_steps=trainer.env_steps,
                    hours=round(trainer.train_seconds / 3600, 3), resume_point=str(resume_point or "")))
        trainer.close()
    done = trainer.env_steps - start_steps
    print(f"\ntrain: {done} env steps in {time.time() - t0:.0f} s "
          f"({done / max(time.time() - t0, 1e-9):.0f} env steps/s end to end); run {run_dir}")
    return 0


class _StopFlag:
    """First SIGINT/SIGTERM: finish the iteration, then stop. Second SIGINT: KeyboardInterrupt."""

    def __init__(self):
        self.set = False
        self._old = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame):
        if self.set and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.set = True
        print("\ntrain: stopping after this iteration (Ctrl-C again to abort)", file=sys.stderr, flush=True)

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _progress(trainer, cfg, stats, t0, start_steps):
    rate = stats["wall_steps_per_s"]
    left = (cfg.total_steps - trainer.env_steps) / max(rate, 1e-9)
    frac = trainer.env_steps / cfg.total_steps
    bar = "#" * int(frac * 20)
    succ = " ".join(f"s{n}={stats.get(f'success_{n}', float('nan')):.2f}" for n in cfg.n_choices)
    ev = " ".join(f"e{k[-1]}={v:.2f}" for k, v in stats.items() if k.startswith("eval_hard_"))
    print(f"[{bar:20s}] it {trainer.iter} {trainer.env_steps / 1e6:.2f}M/{cfg.total_steps / 1e6:.0f}M "
          f"{rate:.0f} st/s ETA {left / 3600:.1f} h | {succ} {ev} "
          + (f"demo={stats['demo_success']:.2f} " if "demo_success" in stats else "")
          + (f"refused={stats['refused_fraction']:.2f} " if stats.get("refused_fraction") else "")
          + (f"bc={stats['demo_bc_nll']:.1f} " if "demo_bc_nll" in stats else "")
          + f"pmr {stats.get('pmr_size', 0)} "
          f"ent {stats.get('entropy', 0):.2f}", file=sys.stderr, flush=True)
