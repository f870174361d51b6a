"""`cell train`: train a designer with PPG + PMR + inverse dynamics, resumable.

Full checkpoints go to runs/RUN/checkpoint/ (ignored by git); the best policy by evaluation
is exported to --export (a policy folder: weights and card). `--resume-point DIR` also keeps
a small resume point there (weights, optimisers, counters, curriculum, RNGs, the top of the
PMR store), the one to commit at the end of a training campaign; none is written otherwise.
"""
from __future__ import annotations

import json
import math
import signal
import sys
import time
from dataclasses import asdict, fields
from pathlib import Path

from cell.core.errors import UsageError
from cell.core.options import add_flags, from_flags, given
from cell.core.paths import RUNS


def add_args(p):
    from cell.designer.policy import PolicyConfig
    from cell.trainer.ppg import TrainConfig
    p.add_argument("--run", help="run name (folder under runs/); default: a timestamp")
    p.add_argument("--resume", metavar="RUN", help="resume a run: a run name or a checkpoint folder")
    add_flags(p, TrainConfig)
    add_flags(p, PolicyConfig)
    p.add_argument("--export", help="policy folder for the best policy (e.g. policies/bridge-teleport)")
    p.add_argument("--resume-point", default=None, metavar="DIR",
                   help="also keep a small resume point here, fit to commit at the end of a campaign (default: none)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--address", help="Ray cluster address (with --backend ray)")
    p.add_argument("--release-force", type=float, default=None,
                   help="sigma of the random release force, N (default 10 with motion, else 0)")
    p.add_argument("--gap-min", type=float, default=None, metavar="M",
                   help="with --gap-max: every training task's gap (cliff face to face, metres) from this "
                        "range, whatever N; the demonstrations' too (default: by N, the paper's; the in-run "
                        "evaluation stays the headline; on --resume, overrides the run's)")
    p.add_argument("--gap-max", type=float, default=None, metavar="M")
    p.add_argument("--config", metavar="CELL.toml",
                   help="train on this cell config's [tasks] table: its blocks and gap range replace "
                        "--blocks-choices and --gap-min/--gap-max, and the in-run evaluation uses them")
    p.add_argument("--max-minutes", type=float, default=0, help="stop after this wall time (0: no limit)")
    p.add_argument("--quiet", action="store_true")


def _config_from_args(args):
    from cell.designer.policy import PolicyConfig
    from cell.trainer.ppg import TrainConfig
    if args.steps_per_iter <= 0 or args.steps_per_iter % 30:
        raise UsageError("--steps-per-iter: must be a positive multiple of 30 (the horizon)")
    if args.envs < 1 or args.minibatch < 1 or args.steps <= 0:
        raise UsageError("--envs, --minibatch and --steps must be positive")
    _check_runtime(args)
    try:
        pcfg = from_flags(PolicyConfig, args)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if not 0 <= args.mix <= 1:
        raise UsageError(f"--mix: a probability in [0, 1], got {args.mix}")
    if args.pmr_recompute_every < 0:
        raise UsageError(f"--pmr-recompute-every: env steps, 0 or more, got {args.pmr_recompute_every}")
    _check_demos(args)
    sigma = args.release_force if args.release_force is not None else (10.0 if args.low_level != "teleport" else 0.0)
    cell = _cell_tasks(args)
    if cell is not None:
        return from_flags(TrainConfig, args, release_sigma=sigma, policy=pcfg.to_dict(),
                          n_choices=(len(cell.lengths),), gap_range=tuple(cell.gap_range),
                          task_lengths=tuple(list(v) if isinstance(v, tuple) else v for v in cell.lengths),
                          cell_config=str(args.config))
    return from_flags(TrainConfig, args, release_sigma=sigma, policy=pcfg.to_dict(),
                      gap_range=(args.gap_min, args.gap_max) if args.gap_min is not None else None)


def _cell_tasks(args):
    """--config's [tasks] as a TaskConfig, None without --config; refused with one line when the
    table is missing, or with --gap-min/--gap-max (the table has its own range)."""
    if not getattr(args, "config", None):
        return None
    from cell.core.config import load_config
    from cell.core.tasks import task_config_of
    cfg = task_config_of(load_config(args.config).tasks)
    if cfg is None:
        raise UsageError(f"--config {args.config}: no [tasks] table to train on")
    if args.gap_min is not None:
        raise UsageError("--config and --gap-min/--gap-max: the config's [tasks] gap is the range")
    return cfg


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


def _check_numbers(args):
    """Numbers and output folders, checked before any work starts (a new run or a resume)."""
    import os
    finite = {"--steps": args.steps, "--checkpoint-every": args.checkpoint_every, "--max-minutes": args.max_minutes}
    if args.release_force is not None:
        finite["--release-force"] = args.release_force
    for flag, v in finite.items():
        if not math.isfinite(v) or v < 0 or (flag in ("--steps", "--checkpoint-every") and v == 0):
            raise UsageError(f"{flag}: a finite number {'above' if flag in ('--steps', '--checkpoint-every') else 'of at least'} 0, got {v}")
    hs = getattr(args, "headline_share", None)
    if hs is not None and not 0 <= hs <= 1:
        raise UsageError(f"--headline-share: a probability in [0, 1], got {hs}")
    if hs and not args.resume and not getattr(args, "config", None):
        raise UsageError("--headline-share: with --config only (it mixes headline tasks into a cell's own)")
    if args.eval_every < 0 or args.eval_episodes < 1:
        raise UsageError(f"--eval-every: 0 (never) or more, --eval-episodes: 1 or more, got {args.eval_every}, {args.eval_episodes}")
    for flag, folder in (("--export", args.export), ("--resume-point", args.resume_point)):
        if folder:
            parent = Path(folder).resolve().parent
            if not parent.is_dir() or not os.access(parent, os.W_OK) or (Path(folder).exists() and not Path(folder).is_dir()):
                raise UsageError(f"{flag} {folder}: cannot write a folder there")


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


def _resolve_resume(name) -> Path:
    from cell.designer.policy_file import is_checkpoint
    p = Path(name)
    for cand in (p, RUNS / name / "checkpoint", p / "checkpoint", p / "resume"):
        if is_checkpoint(cand):
            return cand
    raise UsageError(f"--resume {name}: no checkpoint found (looked for trainer.json in {p}, runs/{name}/checkpoint)")


def run(args) -> int:
    """Long: the verb's steps in order (a new run or a resume, the trainer, the loop with its
    exports and checkpoints, a clean stop); its parts share the run's state.
    """
    from cell.designer.policy_file import (
        is_checkpoint,
        load_policy,
        read_card,
        read_checkpoint,
        record_training,
        save_policy,
    )
    from cell.designer.spec import N_BINS
    _check_numbers(args)
    from cell.trainer.ppg import ScalarLog, TrainConfig, Trainer

    if args.backend == "ray":
        try:
            import ray  # noqa: F401  (only: is it installed?)
        except ImportError:
            raise UsageError("--backend ray: ray is not installed (pip install 'bridge-cell[ray]')") from None
    init = None
    if args.resume:
        ck = _resolve_resume(args.resume)
        saved = read_checkpoint(ck, pmr=False, tensors=False)    # its config; no pickle (load_checkpoint: the rest)
        if not isinstance(saved["cfg"], dict) or not isinstance(saved["cfg"].get("policy"), dict):
            raise UsageError(f"--resume {args.resume}: the checkpoint's config is not usable")
        cfg = TrainConfig(**{f.name: saved["cfg"][f.name] for f in fields(TrainConfig) if f.name in saved["cfg"]})
        bins = cfg.policy.get("n_bins", 64)
        if bins != N_BINS:
            raise UsageError(f"--resume {args.resume}: trained with {bins} pose bins, this code uses {N_BINS}; "
                             f"start a new run from its export with --init")
        cfg.n_choices = tuple(cfg.n_choices)
        if "repair" not in saved["cfg"]:   # a run from before target repair goes on without it
            cfg.repair = False
        if args.steps != TrainConfig.total_steps:
            cfg.total_steps = int(args.steps)
        _check_runtime(args)
        _check_demos(args)
        for name, value in given(TrainConfig, args).items():   # how it computes, or what it learns from here on
            setattr(cfg, name, value)
        if args.gap_min is not None:
            cfg.gap_range = (args.gap_min, args.gap_max)
        run_dir = ck.parent if ck.name == "checkpoint" else RUNS / (args.run or ck.parent.name)
    else:
        cfg = _config_from_args(args)
        run_dir = RUNS / (args.run or time.strftime("%Y%m%d-%H%M%S"))
        if is_checkpoint(run_dir / "checkpoint"):
            raise UsageError(f"run {run_dir.name} exists; use --resume {run_dir.name} or another --run")
        if args.init:
            # a coarser-grid policy (the paper's 64 bins) starts with its mass spread over ours
            init, _ = load_policy(args.init, widen="interp")
    run_dir.mkdir(parents=True, exist_ok=True)
    export = Path(args.export) if args.export else None
    resume_point = Path(args.resume_point) if args.resume_point else None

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
    stint = dict(start_steps=trainer.env_steps, start=time.strftime("%Y-%m-%dT%H:%M:%S"))
    if cfg.demo_rate or cfg.demo_bc_coef:
        stint.update(demo_rate=cfg.demo_rate, demo_bc_coef=cfg.demo_bc_coef)
    if cfg.refusal_penalty or cfg.reach_penalty:
        stint.update(refusal_penalty=cfg.refusal_penalty, reach_penalty=cfg.reach_penalty)
    if cfg.gap_range:
        stint.update(gap_range=list(cfg.gap_range))
    if cfg.lr != TrainConfig.lr:
        stint.update(lr=cfg.lr)
    if cfg.headline_share:
        stint.update(headline_share=cfg.headline_share)
    card_stints = []
    if export and (export / "policy.json").exists():
        try:
            card = read_card(export)
        except UsageError:
            card = {}
        card_stints = card.get("training", {}).get("stints", [])
        if cfg.init is None:   # a checkpoint from before the config kept it: the card still does
            cfg.init = card.get("parent")
    (run_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    t0 = last_ck = time.time()
    start_steps, first_iter = trainer.env_steps, trainer.iter

    def this_stint():
        return dict(stint, end_steps=trainer.env_steps, hours=round((time.time() - t0) / 3600, 3),
                    iterations=[first_iter + 1, trainer.iter])

    def export_policy(evals):
        if not export:
            return
        save_policy(export, trainer.model, dict(
            name=export.name, low_level=cfg.low_level,
            recordings=trainer.recorded.files if trainer.recorded else [],
            parent=cfg.init, cell_config=cfg.cell_config or None,
            training=dict(env_steps=trainer.env_steps, hours=round(trainer.train_seconds / 3600, 3),
                          iterations=trainer.iter, config=asdict(cfg), stints=card_stints + [this_stint()]),
            evaluation=dict(during_training=evals, protocol="argmax, no restarts, " + (
                f"the tasks of {cfg.cell_config}" if cfg.cell_config else "hard gap range per N"))),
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
    from cell.core.progress import Progress
    bar = Progress("train", cfg.total_steps, "steps", enabled=False if args.quiet else None, start=start_steps)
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
            bar.set(trainer.env_steps, _progress_extra(trainer, cfg, stats))
            if time.time() - last_ck > cfg.checkpoint_every_s:
                checkpoint()
                last_ck = time.time()
            if args.max_minutes and time.time() - t0 > args.max_minutes * 60:
                break
    except KeyboardInterrupt:
        clean = False
        print("\ntrain: aborted mid-iteration; the last periodic checkpoint is kept", file=sys.stderr)
    finally:
        bar.close()
        stop.restore()
        if clean:
            checkpoint()
            if export and (export / "policy.json").exists():   # this stint in the card, exported or not
                record_training(export, card_stints + [this_stint()], dict(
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


def _progress_extra(trainer, cfg, stats) -> str:
    """What the progress line says after the bar: the iteration and its training figures."""
    succ = " ".join(f"s{n}={stats.get(f'success_{n}', float('nan')):.2f}" for n in cfg.n_choices)
    ev = " ".join(f"e{k[-1]}={v:.2f}" for k, v in stats.items() if k.startswith("eval_hard_"))
    return (f"it {trainer.iter} {succ} {ev} "
            + (f"demo={stats['demo_success']:.2f} " if "demo_success" in stats else "")
            + (f"refused={stats['refused_fraction']:.2f} " if stats.get("refused_fraction") else "")
            + (f"bc={stats['demo_bc_nll']:.1f} " if "demo_bc_nll" in stats else "")
            + f"pmr {stats.get('pmr_size', 0)} ent {stats.get('entropy', 0):.2f}")
