"""Phasic Policy Gradient with Prioritized Memory Resets and inverse dynamics (docs/reference.md §3-§6).

Read top to bottom: the configuration, then `Trainer.iteration()` — rollout (with PMR
restarts), GAE with bootstrapped time limits, the policy phase, the auxiliary (value) phase
with the inverse-dynamics loss, the PMR hook (insert, recompute, dispatch), the curriculum.

Scaling to a small machine keeps the algorithm's meaning: every iteration is E envs x S
steps (S a multiple of the 30-step horizon, so iterations start on episode boundaries and a
checkpoint needs no env state); minibatches keep the reference's 2048 samples, so gradient
steps per sample (10 epochs) are the reference's; the PMR dispatch (1920 of 65,536) scales
with the batch.

Long: the trainer is meant to read top to bottom, as CleanRL's single-file algorithms do.
"""
from __future__ import annotations

import collections
import csv
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from cell.core.errors import UsageError
from cell.core.options import flag
from cell.core.tasks import TaskConfig, hard_range
from cell.designer.policy import ActorCritic, InverseDynamics, PolicyConfig
from cell.designer.spec import HORIZON
from cell.trainer.pmr import PMRStore
from cell.trainer.vec_env import VecEnv


def _block_choices(v) -> tuple:
    """--blocks-choices "3,5,7" -> (3, 5, 7), each N within 1..7."""
    if isinstance(v, tuple):
        return v
    try:
        choices = tuple(int(x) for x in v.split(","))
    except ValueError:
        raise UsageError(f"--blocks-choices: expected integers like 3,5,7, got {v}") from None
    if any(not 1 <= n <= 7 for n in choices):
        raise UsageError("--blocks-choices: each N must be within 1..7")
    return choices


@dataclass
class TrainConfig:
    """What a training run learns from and how; the `flag(...)` fields are `cell train`'s flags
    (cell/core/options.py), with these defaults."""
    total_steps: int = field(default=20_000_000, metadata=flag("--steps", type=float, convert=int,
                                                               help="total env steps (default 2e7)"))
    n_envs: int = field(default=64, metadata=flag("--envs", type=int))
    n_workers: int = field(default=0, metadata=flag(   # 0: all cores
        "--workers", type=int, resumable=True,
        help="rollout processes (default: all cores); on --resume, overrides the run's"))
    steps_per_iter: int = field(default=120, metadata=flag("--steps-per-iter", type=int,
                                                           help="per env, a multiple of 30"))
    gamma: float = 0.97
    lam: float = 0.95
    lr: float = field(default=2.5e-4, metadata=flag(
        "--lr", type=float, resumable=True,
        help="Adam step size (default 2.5e-4, the reference's); on --resume, the step from here on"))
    adam_eps: float = 1e-5
    clip: float = 0.2
    ent_coef: float = 0.01
    max_grad_norm: float = 0.5
    epochs: int = 10
    aux_epochs: int = 10
    minibatch: int = field(default=2048, metadata=flag("--minibatch", type=int))
    vf_coef: float = 0.25
    clone_coef: float = 1.0
    # inverse dynamics; 0 disables (ablation)
    aux_coef: float = field(default=0.1, metadata=flag("--no-aux", action="store_const", const=0.0,
                                                       help="disable the inverse-dynamics loss"))
    pmr: str = field(default="td", metadata=flag("--pmr", choices=["td", "uniform", "aux", "none"]))  # ablation
    restart_rate: float = 0.5
    pmr_capacity: int = 100_000
    pmr_top_fraction: float = 0.1
    dispatch_fraction: float = 1920 / 65536
    # transitions between full PMR priority recomputes (the reference: one iteration of 65,536).
    # In between, each iteration dispatches the next slice of the order fixed at the last
    # recompute; 0 recomputes every iteration.
    pmr_recompute_every: int = field(default=65_536, metadata=flag(
        "--pmr-recompute-every", type=int, metavar="STEPS",
        help="env steps between full PMR priority recomputes (default 65536, the reference's "
             "iteration; 0: after every iteration)"))
    n_choices: tuple = field(default=(3, 5, 7), metadata=flag("--blocks-choices", type=str, convert=_block_choices,
                                                              help="N drawn uniformly from these (default 3,5,7)"))
    curriculum: bool = True
    # every task from the hard gap range of its N (ablations)
    hard_only: bool = field(default=False, metadata=flag("--gap-hard", action="store_true",
                                                         help="train only on the hard gap range of each N"))
    gap_range: tuple | None = None       # every training task's gap from this range (m), whatever N;
                                         # None: by N (the paper's); in-run evaluation stays the headline
    # a cell's own blocks (`--config`'s [tasks]): per block a length or [low, high]; set, every
    # task (and the in-run evaluation) is drawn from them over gap_range, and n_choices is theirs
    task_lengths: tuple = ()
    cell_config: str = ""                # the config file they came from (the card names it)
    profile: str = "fast"
    low_level: str = field(default="teleport", metadata=flag(   # mixed: motion with p = success rate
        "--low-level", choices=["teleport", "motion", "mixed", "clearance"],
        help="motion: every instruction must plan as an xArm7 pick-and-place (fine-tuning); "
             "mixed: motion with probability = the current success rate; clearance: teleport, "
             "but a block whose target overlaps another body is not moved (a cheap stand-in "
             "for the planner's commonest refusal; not in the paper)"))
    release_sigma: float = 0.0           # N; the reference fine-tunes with 10
    # clearance/motion: a target overlapping a neighbour moves to the nearest clear pose
    # (planner/repair.py); False: the reference's no-op
    repair: bool = field(default=True, metadata=flag(
        "--strict-targets", action="store_true", convert=lambda strict: not strict,
        help="clearance/motion: a target overlapping a neighbour is a no-op, as in the reference "
             "(default: it moves to the nearest clear pose within 3 cm sideways, 3 cm up)"))
    # subtracted from a refused step's reward (designer/mdp.py; 0 = the paper's)
    refusal_penalty: float = field(default=0.0, metadata=flag(
        "--refusal-penalty", type=float, resumable=True, metavar="R",
        help="subtracted from the reward of a step whose placement the low level refused (a "
             "departure from the paper, default 0; the success reward is 0.1 per step; on "
             "--resume, overrides the run's)"))
    # subtracted from an out-of-reach step's reward (designer/mdp.py; 0 = the paper's)
    reach_penalty: float = field(default=0.0, metadata=flag(
        "--reach-penalty", type=float, resumable=True, metavar="R",
        help="subtracted from the reward of a step whose target is out of reach, the block "
             "going back to its slot (a departure from the paper, default 0; on --resume, "
             "overrides the run's)"))
    eval_every: int = field(default=10, metadata=flag("--eval-every", type=int, help="iterations (0: never)"))
    eval_episodes: int = field(default=64, metadata=flag("--eval-episodes", type=int, help="per N"))
    checkpoint_every_s: float = field(default=300.0, metadata=flag("--checkpoint-every", type=float, help="seconds"))
    # folder of .mcap runs to learn from (offline retraining)
    recordings: str | None = field(default=None, metadata=flag(
        "--from-recordings", metavar="DIR",
        help="learn from the cell's recordings: their tasks and the states right before their failures"))
    mix: float = field(default=0.5, metadata=flag("--mix", type=float, help="share of recorded tasks at fresh resets"))
    headline_share: float = field(default=0.0, metadata=flag(
        "--headline-share", type=float, resumable=True, metavar="P",
        help="with --config: this share of fresh resets draws a headline task instead (7 blocks, "
             "gap 0.55-0.75 m), so the parent's skill is kept (default 0; on --resume, overrides the run's)"))
    # probability that a fresh reset starts from a scripted partial bridge instead (demos.py;
    # a departure from the paper, 0 = the paper's rho_0); the pool: demo_tasks scripted builds
    demo_rate: float = field(default=0.0, metadata=flag(
        "--demo-resets", type=float, resumable=True, metavar="RATE",
        help="probability that a fresh reset starts from a scripted partial bridge (a departure "
             "from the paper, default 0; on --resume, overrides the run's)"))
    demo_tasks: int = field(default=600, metadata=flag(
        "--demo-tasks", type=int, resumable=True, metavar="N",
        help="scripted builds in the demonstration pool (default 600)"))
    # weight of a behaviour-cloning term on the same builds' (obs, action) pairs in the policy
    # phase (-log pi(a_demo | s_demo), demo_bc_batch pairs per minibatch); 0 = none
    demo_bc_coef: float = field(default=0.0, metadata=flag(
        "--demo-bc", type=float, resumable=True, metavar="COEF",
        help="weight of behaviour cloning on the scripted builds' actions (a departure from the "
             "paper, default 0; on --resume, overrides the run's)"))
    demo_bc_batch: int = 256
    # the policy folder the run started from: the card's parent
    init: str | None = field(default=None, metadata=flag("--init", help="start from this policy folder (fine-tuning)"))
    seed: int = field(default=0, metadata=flag("--seed", type=int))
    device: str = field(default="cpu", metadata=flag(
        "--device", resumable=True, help="cpu (default) or cuda; on --resume, overrides the run's"))
    threads: int = field(default=0, metadata=flag(
        "--threads", type=int, resumable=True,
        help="learner torch threads (default: torch's choice, all cores); 1 keeps the learner "
             "steady when other work shares the cores; on --resume, overrides the run's"))
    policy: dict = field(default_factory=lambda: PolicyConfig().to_dict())

    @property
    def batch(self) -> int:
        return self.n_envs * self.steps_per_iter


class Trainer:
    def __init__(self, cfg: TrainConfig, run_dir: Path, init_policy: ActorCritic | None = None,
                 init_aux: InverseDynamics | None = None):
        if cfg.steps_per_iter % HORIZON:
            raise ValueError(f"steps_per_iter must be a multiple of {HORIZON}")
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.device = torch.device(cfg.device)
        torch.manual_seed(cfg.seed)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.rng = np.random.default_rng([cfg.seed, 7])
        pcfg = PolicyConfig.from_dict(cfg.policy)
        self.model = (init_policy or ActorCritic(pcfg)).to(self.device)
        self.aux = (init_aux or InverseDynamics(pcfg)).to(self.device)
        params = list(self.model.parameters()) + list(self.aux.parameters())
        # two optimisers over all parameters, one per phase (docs/reference.md §3)
        self.opt_pi = torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps)
        self.opt_aux = torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps)
        self.store = PMRStore(cfg.pmr_capacity, mode=cfg.pmr, seed=cfg.seed,
                              aux_error_fn=self._aux_error if cfg.pmr == "aux" else None)
        self.hard_ratio = {n: (1.0 if cfg.hard_only else 0.01) for n in cfg.n_choices}
        self.recorded = None
        if cfg.recordings:
            self._load_recordings(cfg.recordings)
        self.demos: list = []
        self.demo = None
        if cfg.demo_rate > 0 or cfg.demo_bc_coef > 0:
            from cell.trainer.demos import demo_pool
            self.demo = demo_pool(cfg.demo_tasks, cfg.seed, low_level=cfg.low_level, repair=cfg.repair,
                                  gap_range=tuple(cfg.gap_range) if cfg.gap_range else None)
            self.demo_summary = self.demo.summary
            self.demos = self.demo.states if cfg.demo_rate > 0 else []
            self.demo_obs = torch.as_tensor(self.demo.obs, device=self.device)
            self.demo_act = torch.as_tensor(self.demo.actions, device=self.device)
        self.recent = {n: collections.deque(maxlen=100) for n in cfg.n_choices}
        self.fifo = [collections.deque() for _ in range(cfg.n_envs)]
        self.dispatch_queue: list = []       # states ranked at the last recompute, not yet sent
        self.iter = 0
        self.env_steps = 0
        self.train_seconds = 0.0
        self.best = -1.0
        self.history: list[dict] = []
        self.venv: VecEnv | None = None

    # -- the environment ------------------------------------------------------------------------
    def open_envs(self, backend: str = "local", address: str | None = None):
        cfg = self.cfg
        env_kw = dict(low_level=cfg.low_level, release_sigma=cfg.release_sigma, repair=cfg.repair,
                      refusal_penalty=cfg.refusal_penalty, reach_penalty=cfg.reach_penalty)
        if backend == "ray":
            from cell.trainer.vec_env import RayVecEnv
            self.venv = RayVecEnv(cfg.n_envs, cfg.n_workers or os.cpu_count(), self._task_cfg(), cfg.profile,
                                  cfg.seed, address, **env_kw)
        else:
            self.venv = VecEnv(cfg.n_envs, cfg.n_workers or os.cpu_count(), self._task_cfg(), cfg.profile, cfg.seed,
                               **env_kw)

    def _task_cfg(self) -> TaskConfig:
        scenes = tuple(self.recorded_tasks) if self.recorded else ()
        gaps = tuple(self.cfg.gap_range) if self.cfg.gap_range else None
        return TaskConfig(n_choices=tuple(self.cfg.n_choices), hard_ratio=dict(self.hard_ratio),
                          gap_range=gaps, scenes=scenes, mix=self.cfg.mix if scenes else 0.0,
                          lengths=_spec(self.cfg.task_lengths),
                          headline=self.cfg.headline_share if self.cfg.task_lengths else 0.0)

    def _load_recordings(self, folder):
        """Recorded initial scenes become tasks; scenes right before a failure seed the PMR
        store at the highest priority a TD error can have (1, by the clipping)."""
        from cell.trainer.recorded import as_task, load_recordings, restart_items
        tasks = ({"lengths": [list(v) if isinstance(v, (list, tuple)) else v for v in self.cfg.task_lengths],
                  "gap": list(self.cfg.gap_range)} if self.cfg.task_lengths else {})
        self.recorded = load_recordings(folder, tasks=tasks)
        self.recorded_tasks = [as_task(s) for s in self.recorded.tasks]
        if self.recorded.restarts and self.cfg.pmr != "none":
            states, obs, sky, gaps, ns = restart_items(self.recorded.restarts, self.cfg.seed)
            self.store.add_restart_states(states, obs, sky, gaps, ns, priority=1.0)

    def close(self):
        if self.venv:
            self.venv.close()
            self.venv = None

    def _values(self, obs) -> np.ndarray:
        # inference_mode: these values only become numpy (priorities, bootstraps); no autograd
        # bookkeeping at all (1-5 % faster than no_grad here, cell/bench/learner.py)
        with torch.inference_mode():
            return self.model.value(torch.as_tensor(obs, device=self.device)).cpu().numpy()

    def _aux_error(self, obs, next_obs, actions, oor) -> np.ndarray:
        """Per-item inverse-dynamics loss: the 'aux error' PMR priority (ablation)."""
        with torch.no_grad():
            o = torch.as_tensor(obs, device=self.device)
            o1 = torch.as_tensor(next_obs, device=self.device)
            f0, m0 = self.model(o)
            f1, _ = self.model(o1)
            return np.array([self.aux.loss(f0[i:i + 1], f1[i:i + 1], m0[i:i + 1],
                                           torch.as_tensor(actions[i:i + 1], dtype=torch.long),
                                           torch.as_tensor(oor[i:i + 1])).item() for i in range(len(o))])

    # -- one iteration ---------------------------------------------------------------------------
    def iteration(self) -> dict:
        cfg, t_start = self.cfg, time.perf_counter()
        roll = self.rollout()
        t_roll = time.perf_counter() - t_start
        adv, ret = self.gae(roll)
        clock = time.perf_counter()
        stats = self.policy_phase(roll, adv)
        t_pi, clock = time.perf_counter() - clock, time.perf_counter()
        stats.update(self.aux_phase(roll, ret))
        t_aux, clock = time.perf_counter() - clock, time.perf_counter()
        stats.update(self.pmr_hook(roll))
        t_pmr = time.perf_counter() - clock
        if cfg.curriculum and not cfg.hard_only:
            self.update_curriculum()
        self.iter += 1
        self.env_steps += cfg.batch
        dt = time.perf_counter() - t_start
        self.train_seconds += dt
        stats.update(iteration=self.iter, env_steps=self.env_steps, seconds=dt, rollout_seconds=t_roll,
                     policy_seconds=t_pi, aux_seconds=t_aux, pmr_seconds=t_pmr,
                     steps_per_s=cfg.batch / dt, rollout_steps_per_s=cfg.batch / max(t_roll, 1e-9),
                     **{f"hard_ratio_{n}": r for n, r in self.hard_ratio.items()})
        return stats

    # -- rollout -----------------------------------------------------------------------------
    def rollout(self) -> dict:
        cfg, E, S = self.cfg, self.cfg.n_envs, self.cfg.steps_per_iter
        T, D = self.model.cfg.n_tokens, self.model.cfg.token_dim
        buf = dict(obs=np.zeros((S, E, T, D), np.float32), next_obs=np.zeros((S, E, T, D), np.float32),
                   act=np.zeros((S, E, 4), np.int64), logp=np.zeros((S, E), np.float32),
                   val=np.zeros((S, E), np.float32), rew=np.zeros((S, E), np.float32),
                   done=np.zeros((S, E), np.float32), oor=np.zeros((S, E), bool),
                   succ_t=np.zeros((S, E), bool), succ=np.zeros((S, E), bool),
                   sky=np.zeros((S, E, 38), np.float32), gap=np.zeros((S, E), np.float32),
                   n=np.zeros((S, E), np.int16), restarted=np.zeros((S, E), bool))
        states = [[None] * E for _ in range(S)]
        self.venv.set_hard_ratio(self.hard_ratio)
        if cfg.low_level == "mixed":    # docs/reference.md §7: motion with probability = current success for that N
            self.venv.set_motion_prob({n: float(np.mean(d)) if d else 0.0 for n, d in self.recent.items()})
        episodes = collections.defaultdict(list)
        restarts, demo_starts, demo_outcomes, refused, oor = 0, 0, [], 0, 0
        for t in range(S):
            if t % HORIZON == 0:                               # every env starts a new episode
                starts, demo = [], np.zeros(E, bool)
                for e in range(E):
                    use = self.fifo[e] and self.rng.random() < cfg.restart_rate
                    if not use and self.demos and self.rng.random() < cfg.demo_rate:
                        starts.append(self.demos[int(self.rng.integers(len(self.demos)))])
                        demo[e] = True
                        continue
                    starts.append(self.fifo[e].popleft() if use else None)
                obs, cur_states, ns, restarted = self.venv.reset(starts)
                restarts += sum(s is not None for s in starts) - int(demo.sum())
                demo_starts += int(demo.sum())
                succ_prev = np.zeros(E, bool)
                gaps = np.array([_gap(s) for s in cur_states], np.float32)
            with torch.no_grad():
                a, lp, v = self.model.act(torch.as_tensor(obs, device=self.device))
            acts = a.cpu().numpy()
            nobs, rew, trunc, infos, new_states = self.venv.step(acts)
            succ = np.array([i["success"] for i in infos])
            refused += sum(bool(i["plan_failed"]) for i in infos)
            oor += sum(bool(i["out_of_reach"]) for i in infos)
            if trunc[0]:   # bootstrapped time limit: add gamma V(terminal obs) to the last reward
                rew = rew + cfg.gamma * self._values(nobs)
                for e in range(E):
                    if not restarted[e]:
                        episodes[int(ns[e])].append(bool(succ[e]))
                demo_outcomes += [bool(succ[e]) for e in range(E) if demo[e]]
            for k, x in (("obs", obs), ("next_obs", nobs), ("act", acts), ("logp", lp.cpu().numpy()),
                         ("val", v.cpu().numpy()), ("rew", rew), ("done", trunc.astype(np.float32)),
                         ("succ_t", succ_prev), ("succ", succ), ("gap", gaps), ("n", ns),
                         ("restarted", restarted)):
                buf[k][t] = x
            buf["oor"][t] = [i["out_of_reach"] for i in infos]
            buf["sky"][t] = [i["skyline"] for i in infos]
            states[t] = cur_states
            obs, cur_states, succ_prev = nobs, new_states, succ
        buf["last_val"] = self._values(obs)       # unused: iterations end on episode boundaries
        buf["states"] = states
        buf["raw_rew"] = np.where(buf["succ"], 0.1, 0.0).astype(np.float32)
        for n, outcomes in episodes.items():
            self.recent.setdefault(n, collections.deque(maxlen=100)).extend(outcomes)
        buf["episode_success"] = {n: float(np.mean(o)) for n, o in episodes.items()}
        buf["restart_fraction"] = restarts / (E * S / HORIZON)
        buf["refused_fraction"] = refused / (E * S)        # steps whose placement the low level refused
        buf["out_of_reach_fraction"] = oor / (E * S)       # steps that sent a block back to its slot
        if self.demos:
            buf["demo_fraction"] = demo_starts / (E * S / HORIZON)
            buf["demo_success"] = float(np.mean(demo_outcomes)) if demo_outcomes else float("nan")
        return buf

    # -- GAE with bootstrapped time limits ----------------------------------------------------
    def gae(self, roll):
        cfg = self.cfg
        S = cfg.steps_per_iter
        adv = np.zeros_like(roll["rew"])
        last = np.zeros(cfg.n_envs, np.float32)
        for t in reversed(range(S)):
            nonterm = 1.0 - roll["done"][t]
            next_v = roll["val"][t + 1] if t + 1 < S else roll["last_val"]
            delta = roll["rew"][t] + cfg.gamma * next_v * nonterm - roll["val"][t]
            last = delta + cfg.gamma * cfg.lam * nonterm * last
            adv[t] = last
        return adv, adv + roll["val"]

    def _flat(self, roll, *keys):
        return [torch.as_tensor(roll[k].reshape((-1,) + roll[k].shape[2:]), device=self.device) for k in keys]

    def _minibatches(self):
        b = self.cfg.batch
        k = max(1, round(b / self.cfg.minibatch))      # every sample in exactly one minibatch
        perm = torch.as_tensor(self.rng.permutation(b), device=self.device)
        return list(torch.tensor_split(perm, k))

    # -- policy phase -------------------------------------------------------------------------
    def policy_phase(self, roll, adv) -> dict:
        cfg = self.cfg
        obs, act, logp_old = self._flat(roll, "obs", "act", "logp")
        adv = torch.as_tensor(adv.reshape(-1), device=self.device)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)          # normalised over the batch
        params = list(self.model.parameters())
        out = collections.defaultdict(list)
        for _ in range(cfg.epochs):
            for mb in self._minibatches():
                logp, ent, _ = self.model.evaluate(obs[mb], act[mb])
                ratio = torch.exp(logp - logp_old[mb])
                surr = torch.min(ratio * adv[mb], ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv[mb])
                loss = -surr.mean() - cfg.ent_coef * ent.mean()     # the value head is not trained here
                if cfg.demo_bc_coef > 0 and self.demo is not None and len(self.demo_act):
                    j = torch.as_tensor(self.rng.integers(0, len(self.demo_act), cfg.demo_bc_batch),
                                        device=self.device)
                    logp_d, _, _ = self.model.evaluate(self.demo_obs[j], self.demo_act[j])
                    loss = loss + cfg.demo_bc_coef * (-logp_d.mean())
                    out["demo_bc_nll"].append(-logp_d.mean().item())
                self.opt_pi.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.opt_pi.step()
                out["policy_loss"].append(-surr.mean().item())
                out["entropy"].append(ent.mean().item())
                out["clipfrac"].append(((ratio - 1).abs() > cfg.clip).float().mean().item())
        return {k: float(np.mean(v)) for k, v in out.items()}

    # -- auxiliary (value) phase --------------------------------------------------------------
    def aux_phase(self, roll, ret) -> dict:
        cfg = self.cfg
        obs, nobs, act, oor = self._flat(roll, "obs", "next_obs", "act", "oor")
        ret = torch.as_tensor(ret.reshape(-1), device=self.device)
        with torch.no_grad():   # the clone target: the policy as it left the policy phase
            old = [self.model.dist(obs[i:i + 4096]).tensors() for i in range(0, len(obs), 4096)]
            old_id = torch.cat([o[0] for o in old])
            old_pose = torch.cat([o[1] for o in old])
        params = list(self.model.parameters()) + list(self.aux.parameters())
        out = collections.defaultdict(list)
        for _ in range(cfg.aux_epochs):
            for mb in self._minibatches():
                feats, valid = self.model(obs[mb])
                v = self.model._value(feats, valid)
                v_loss = F.mse_loss(v, ret[mb])
                kl = self.model.kl((old_id[mb], old_pose[mb]), self.model.dist_of(feats, valid)).mean()
                loss = cfg.vf_coef * v_loss + cfg.clone_coef * kl
                if cfg.aux_coef > 0:
                    f1, _ = self.model(nobs[mb])
                    aux = self.aux.loss(feats, f1, valid, act[mb], oor[mb])
                    loss = loss + cfg.aux_coef * aux
                    out["aux_loss"].append(aux.item())
                self.opt_aux.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.opt_aux.step()
                out["value_loss"].append(v_loss.item())
                out["clone_kl"].append(kl.item())
        return {k: float(np.mean(v)) for k, v in out.items()}

    # -- Prioritized Memory Resets --------------------------------------------------------------
    def pmr_hook(self, roll) -> dict:
        cfg, st = self.cfg, self.store
        stats = dict(restart_fraction=roll["restart_fraction"], refused_fraction=roll["refused_fraction"],
                     out_of_reach_fraction=roll["out_of_reach_fraction"],
                     **{f"success_{n}": s for n, s in roll["episode_success"].items()},
                     **{k: roll[k] for k in ("demo_fraction", "demo_success") if k in roll})
        if cfg.pmr == "none":
            return stats
        flat = lambda k: roll[k].reshape((-1,) + roll[k].shape[2:])
        obs, nobs = flat("obs"), flat("next_obs")
        v, vn = self._values(obs), self._values(nobs)
        mask = 1.0 - flat("done")
        pr = PMRStore.priority_td(v, vn, flat("raw_rew"), mask, cfg.gamma)
        states = [s for row in roll["states"] for s in row]
        ins = st.insert_batch(states, obs, nobs, flat("raw_rew"), mask, flat("act"), flat("oor"),
                              flat("sky"), flat("gap"), flat("n"), pr, self.iter,
                              top_fraction=cfg.pmr_top_fraction, successes=flat("succ_t"))
        k = max(cfg.n_envs, int(round(cfg.dispatch_fraction * cfg.batch)))
        stats["pmr_recomputed"] = 0
        if not self.dispatch_queue:
            # priorities go stale as the value function moves: recompute all of them, then
            # rank enough states for the iterations until the next recompute
            st.recompute(self._values, cfg.gamma)
            per = max(1, -(-cfg.pmr_recompute_every // cfg.batch)) if cfg.pmr_recompute_every else 1
            self.dispatch_queue = [_unpad(s) for s in st.top(k * per, self.rng).states]
            stats["pmr_recomputed"] = 1
        send, self.dispatch_queue = self.dispatch_queue[:k], self.dispatch_queue[k:]
        self.fifo = [collections.deque() for _ in range(cfg.n_envs)]
        for j, s in enumerate(send):
            self.fifo[j % cfg.n_envs].append(s)
        q = st.priority_quantiles()
        stats.update(pmr_size=len(st), pmr_new=ins.get("new", 0), pmr_p50=q["p50"], pmr_p90=q["p90"],
                     pmr_max=q["max"], pmr_dispatched=len(send))
        return stats

    # -- curriculum (docs/reference.md §6) -------------------------------------------------------------------
    def update_curriculum(self):
        for n, d in self.recent.items():
            if len(d) < 50:
                continue
            s = float(np.mean(d))
            if s > 0.6:
                self.hard_ratio[n] = min(0.91, self.hard_ratio[n] + 0.1)
            elif s < 0.3:
                self.hard_ratio[n] = max(0.01, self.hard_ratio[n] - 0.1)

    # -- evaluation during training (docs/reference.md §8: hard range per N, argmax, no restarts) ----------
    def evaluate(self) -> dict:
        from cell.trainer.evaluate import run_episodes
        out = {}
        for n in self.cfg.n_choices:
            res = run_episodes(self.model, self.venv, self._eval_cfg(n), self.cfg.eval_episodes,
                               seed=10 ** 6 + self.iter)
            out[f"eval_hard_{n}"] = res["success_rate"]
        self.venv.set_cfg(self._task_cfg())
        return out

    def _eval_cfg(self, n: int) -> TaskConfig:
        """The in-run evaluation's tasks for N blocks: the hard range, or a cell's own tasks only
        (a headline share is for training: the evaluation reads the cell)."""
        if self.cfg.task_lengths:
            return TaskConfig(n_choices=(n,), gap_range=tuple(self.cfg.gap_range), lengths=_spec(self.cfg.task_lengths))
        return TaskConfig(n_choices=(n,), gap_range=hard_range(n))

    # -- checkpoints ---------------------------------------------------------------------------
    def state(self, pmr_items: int | None = None) -> dict:
        return dict(model=self.model.state_dict(), aux=self.aux.state_dict(),
                    opt_pi=self.opt_pi.state_dict(), opt_aux=self.opt_aux.state_dict(),
                    cfg=asdict(self.cfg), iter=self.iter, env_steps=self.env_steps,
                    train_seconds=self.train_seconds, best=self.best, hard_ratio=dict(self.hard_ratio),
                    recent={n: list(d) for n, d in self.recent.items()},
                    fifo=[list(f) for f in self.fifo], rng=self.rng.bit_generator.state,
                    torch_rng=torch.get_rng_state(), env_rng=self.venv.get_rng_states() if self.venv else None,
                    store_rng=self.store.rng.bit_generator.state,
                    # a trimmed store is a new store: let the resumed run rank it afresh
                    dispatch_queue=list(self.dispatch_queue) if pmr_items is None else [])

    def save_checkpoint(self, path: Path, pmr_items: int | None = None):
        """Weights, optimisers, counters, curriculum, RNGs and the restart queues (safetensors +
        JSON) and the PMR store (npz; trimmed to pmr_items for a small resume point), the folder
        written whole (designer/policy_file.py: a kill leaves the old checkpoint or the new)."""
        from cell.designer.policy_file import write_checkpoint
        sd = self.store.state_dict() if pmr_items is None else self.store.trimmed(pmr_items)
        write_checkpoint(path, self.state(pmr_items), sd)

    def load_checkpoint(self, path: Path):
        """Resume exactly where save_checkpoint left off; a checkpoint that is missing, damaged,
        a mix of two or made for another trainer: CheckpointError (one line, exit 2)."""
        from cell.designer.policy_file import CheckpointError, read_checkpoint
        path = Path(path)
        s = read_checkpoint(path)
        try:
            self._load_state(s)
        except (KeyError, TypeError, ValueError, IndexError, RuntimeError) as e:
            raise CheckpointError(f"checkpoint {path}: does not fit this trainer "
                                  f"({type(e).__name__}: {str(e).splitlines()[0][:120]})") from None

    def _load_state(self, s: dict):
        self.model.load_state_dict(s["model"])
        self.aux.load_state_dict(s["aux"])
        for opt, name in ((self.opt_pi, "opt_pi"), (self.opt_aux, "opt_aux")):
            sd = s[name]
            # JSON holds lists where the optimiser keeps tuples (betas): give them back as tuples
            groups = [{k: tuple(v) if isinstance(live.get(k), tuple) and isinstance(v, list) else v
                       for k, v in g.items()} for g, live in zip(sd["param_groups"], opt.param_groups)]
            opt.load_state_dict(dict(state=sd["state"], param_groups=groups))
            for g in opt.param_groups:   # the config's step, which a resume may change
                g["lr"] = self.cfg.lr
        self.iter, self.env_steps, self.train_seconds = s["iter"], s["env_steps"], s["train_seconds"]
        self.best = s["best"]
        self.hard_ratio = {int(k): v for k, v in s["hard_ratio"].items()}
        self.recent = {int(n): collections.deque(d, maxlen=100) for n, d in s["recent"].items()}
        self.fifo = [collections.deque(f) for f in s["fifo"]]
        self.dispatch_queue = list(s.get("dispatch_queue", []))   # older checkpoints: recompute next
        self.rng.bit_generator.state = s["rng"]
        torch.set_rng_state(s["torch_rng"])
        if self.venv:
            if _rng_states_ok(s.get("env_rng"), self.venv.n_envs):
                self.venv.set_rng_states(s["env_rng"])
            else:  # written by a mid-iteration interrupt before the fix: re-seed, say so
                print("train: checkpoint has no usable env RNG states; re-seeding the envs", file=sys.stderr)
                self.venv.seed(2 * 10 ** 6 + self.iter)
        self.store.load_state_dict(s["pmr"])
        self.store.rng.bit_generator.state = s["store_rng"]


def _rng_states_ok(states, n_envs: int) -> bool:
    """Per env the numpy bit-generator states of (tasks, world, pushes); (tasks, world) from a
    checkpoint written before the pushes had their own generator."""
    return (isinstance(states, list) and len(states) == n_envs
            and all(isinstance(x, tuple) and len(x) in (2, 3) and all(isinstance(d, dict) for d in x)
                    for x in states))


def _gap(state) -> float:
    """Gap between the inner cliff faces from a World state vector."""
    return float(state[5] - state[2] - 0.2)


def _unpad(s):
    n = int(s[0])
    return np.asarray(s[:7 + 15 * n], np.float64)


class ScalarLog:
    """Per-iteration scalars to a CSV and TensorBoard event files."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / "scalars.csv"
        self.keys = None
        if self.path.exists():
            with open(self.path) as f:
                self.keys = next(csv.reader(f), None)
        from torch.utils.tensorboard import SummaryWriter
        self.tb = SummaryWriter(str(Path(run_dir) / "tb"))

    def write(self, row: dict):
        row = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}
        if self.keys is None:
            self.keys = list(row)
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(self.keys)
        elif any(k not in self.keys for k in row):
            # a column that first appears later (the evaluations every eval_every iterations):
            # widen the header and rewrite the rows so far, which keep blanks there
            with open(self.path, newline="") as f:
                old = list(csv.DictReader(f))
            self.keys += [k for k in row if k not in self.keys]
            tmp = self.path.with_suffix(".csv.tmp")
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(self.keys)
                w.writerows([r.get(k, "") for k in self.keys] for r in old)
            tmp.replace(self.path)
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([row.get(k, "") for k in self.keys])
        for k, v in row.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.tb.add_scalar(k, v, row.get("env_steps", 0))
        self.tb.flush()


def _spec(lengths) -> tuple:
    """TrainConfig.task_lengths (JSON lists after a resume) as TaskConfig.lengths."""
    return tuple(tuple(v) if isinstance(v, (list, tuple)) else float(v) for v in lengths or ())
