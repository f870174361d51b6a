"""A vectorised runner: worker processes, each holding several `DesignEnv`s.

All episodes have the same fixed horizon, so every env in the runner is always at the same
step; the learner resets them together with `reset(states)` (a restart state or None for a
fresh task per env). Env k draws from its own generator seeded by (seed, k).
"""
from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np

from ..tasks import TaskConfig
from ..sim_twin.world import PROFILES


def _worker(conn, cfg, profile_name, seeds):
    from .env import DesignEnv
    envs = [DesignEnv(cfg, PROFILES[profile_name], seed=s) for s in seeds]
    while True:
        cmd, arg = conn.recv()
        if cmd == "step":
            out = []
            for env, a in zip(envs, arg):
                obs, r, trunc, info = env.step(a)
                out.append((obs, r, trunc, info, env.get_state()))
            conn.send(out)
        elif cmd == "reset":
            conn.send([(env.reset(state=s), env.get_state(), env.n, env.restarted) for env, s in zip(envs, arg)])
        elif cmd == "hard_ratio":
            for env in envs:
                env.cfg.hard_ratio = dict(arg)
            conn.send(True)
        elif cmd == "cfg":
            for env in envs:
                env.cfg = arg
            conn.send(True)
        elif cmd == "seed":
            for env, s in zip(envs, arg):
                env.rng = np.random.default_rng(s)
                env.world.rng = np.random.default_rng([s, 1])
            conn.send([True] * len(envs))
        elif cmd == "rng":
            if arg is None:
                conn.send([(env.rng.bit_generator.state, env.world.rng.bit_generator.state) for env in envs])
            else:
                for env, (a, b) in zip(envs, arg):
                    env.rng.bit_generator.state, env.world.rng.bit_generator.state = a, b
                conn.send(True)
        elif cmd == "close":
            conn.send(True)
            return


class VecEnv:
    def __init__(self, n_envs: int, n_workers: int | None = None, cfg: TaskConfig | None = None,
                 profile: str = "fast", seed: int = 0):
        self.n_envs = n_envs
        self.n_workers = max(1, min(n_workers or os.cpu_count() or 1, n_envs))
        cfg = cfg or TaskConfig()
        split = np.array_split(np.arange(n_envs), self.n_workers)
        self.split = [list(s) for s in split]
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        self.conns, self.procs = [], []
        for idx in self.split:
            a, b = ctx.Pipe()
            seeds = [int(np.random.SeedSequence([seed, int(k)]).generate_state(1)[0]) for k in idx]
            proc = ctx.Process(target=_worker, args=(b, cfg, profile, seeds), daemon=True)
            proc.start()
            self.conns.append(a)
            self.procs.append(proc)

    def _scatter(self, cmd, per_env):
        for c, idx in zip(self.conns, self.split):
            c.send((cmd, [per_env[k] for k in idx]))
        out = []
        for c in self.conns:
            out.extend(c.recv())
        return out

    def _broadcast(self, cmd, arg):
        for c in self.conns:
            c.send((cmd, arg))
        return [c.recv() for c in self.conns]

    def reset(self, states=None):
        """-> obs (E,T,17), states list, ns (E,), restarted (E,)."""
        states = states if states is not None else [None] * self.n_envs
        out = self._scatter("reset", states)
        return (np.stack([o[0] for o in out]), [o[1] for o in out], np.array([o[2] for o in out]),
                np.array([o[3] for o in out]))

    def step(self, actions):
        """-> obs, rewards, truncated, infos, states (of the new observations)."""
        out = self._scatter("step", [tuple(int(x) for x in a) for a in actions])
        return (np.stack([o[0] for o in out]), np.array([o[1] for o in out], np.float32),
                np.array([o[2] for o in out]), [o[3] for o in out], [o[4] for o in out])

    def set_hard_ratio(self, ratio: dict):
        self._broadcast("hard_ratio", ratio)

    def set_cfg(self, cfg: TaskConfig):
        self._broadcast("cfg", cfg)

    def seed(self, seed: int):
        """Re-seed env k with (seed, k): evaluation uses seeds disjoint from training."""
        seeds = [int(np.random.SeedSequence([seed, k]).generate_state(1)[0]) for k in range(self.n_envs)]
        self._scatter("seed", seeds)

    def get_rng_states(self):
        out = []
        for r in self._broadcast("rng", None):
            out.extend(r)
        return out

    def set_rng_states(self, states):
        for c, idx in zip(self.conns, self.split):
            c.send(("rng", [states[k] for k in idx]))
        for c in self.conns:
            c.recv()

    def close(self):
        for c in self.conns:
            try:
                c.send(("close", None))
                c.recv()
            except (BrokenPipeError, EOFError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=2)
            if proc.is_alive():
                proc.terminate()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
