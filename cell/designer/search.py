"""Search over design instructions in copies of the twin (teleport low level).

At every design step the candidates are the policy's argmax plus samples from it (distinct
actions, `k` in all), each simulated from the current state in a copy of the twin: restore
the state, teleport, settle (`DesignEnv` on the FAST profile). A restored state replays
bit-identically in any FAST world (`World.rebuild` + `set_state`), so a simulated outcome is
*the* outcome of that instruction from that state. Candidates are ranked by

    1. the bridge verdict of the resulting state (a standing bridge first),
    2. the policy's value head on the resulting state,
    3. their order of proposal (argmax first), so ties are deterministic,

and, when a `feasible(scene, placement) -> bool` hook is given (the motion low level), the
best *feasible* one is kept (the hook is asked lazily, in rank order; a no-op is always
feasible; if nothing is feasible the no-op is simulated and kept).

`beam=1` is a greedy step-by-step search; `beam=B>1` keeps the B best partial sequences
(by the same ranking) and expands each with k candidates per depth, to the horizon.

Before searching, `design()` simulates the policy's own argmax rollout (the "anchor", the
open-loop policy of the paper, at most `horizon` simulations). If it builds a bridge, that
sequence is returned: search with k > 1 is therefore never worse than k = 1 in the twin,
task by task, whatever the budget. `scripted=True` adds a second anchor, tried when the
first fails: the scripted designer's closed loop (`scripted.ClosedLoop`, layout fixed at step 0,
continued from the state searched; continuous placements), so the search is never worse than
the scripted designer either. `scripted="first"` (`cell build` with the motion low level) tries
it before the policy's rollout, whose placements no planner has checked. The anchor is always
completed; the budget
(`budget_s`, wall-clock seconds per bridge) bounds the search after it. When the budget
runs out mid-search, the remaining depths are expanded with the first candidate only
(one simulation per step) and `info['budget_exhausted']` says so.

Guarantee: every instruction `step()` or `design()` returns was simulated from the state it
is returned for; `self.history` records every (state digest, instruction) simulated in the
latest design and the code asserts membership before returning.

Determinism: candidates at depth t of beam node j come from a torch.Generator seeded with
SeedSequence([seed, t, j]); with a budget that does not bind, the same seed, policy and
state give the same sequence (with a binding budget, what got simulated depends on timing).

Workers: `workers >= 2` runs a pool of processes each holding a FAST twin; candidates of one
depth are dispatched to them as they free up. `workers in (0, 1)` simulates in-process.

Long: the search, its two simulators (in-process and a worker pool) and its results are one
algorithm; split, each part would need the others to be read.
"""
from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from multiprocessing.connection import wait as mp_wait

import numpy as np
import torch

from cell.core.scene import MAX_BLOCKS, Scene
from cell.designer.mdp import DesignEnv
from cell.designer.spec import HORIZON, N_BINS, Placement, decode, observe
from cell.sim_twin.world import FAST, scene_from_state

NOOP = (0, 0, 0, 0)
DEFAULT_RESTITUTION = 0.5        # a scanned scene does not tell restitution: mid of U[0.35, 0.65]


# -- states, scenes, observations ----------------------------------------------------------------
def state_of_scene(scene: Scene, restitution: float = DEFAULT_RESTITUTION) -> np.ndarray:
    """A World.get_state vector for a scene (cliffs sorted by y, as World.load_scene does)."""
    cl = sorted(scene.cliffs, key=lambda c: c.pos[1])
    v = [float(len(scene.blocks)), *cl[0].pos, *cl[1].pos]
    for b in scene.blocks:
        v += [b.length, *b.pos, *b.quat, *b.lin_vel, *b.ang_vel, restitution]
    return np.asarray(v, dtype=np.float64)


def as_state(x) -> np.ndarray:
    if isinstance(x, Scene):
        return state_of_scene(x)
    return np.asarray(x, dtype=np.float64)


def digest(state: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(state, dtype=np.float64).tobytes()).hexdigest()[:20]


def obs_of_state(state: np.ndarray, max_blocks: int = MAX_BLOCKS) -> np.ndarray:
    scene, _ = scene_from_state(state)
    return observe(scene, max_blocks)


def canonical(action) -> tuple:
    a = tuple(int(x) for x in action)
    return NOOP if a[0] == 0 else a


# -- one simulated instruction ------------------------------------------------------------------
@dataclass
class Outcome:
    state: np.ndarray          # after the instruction settled
    obs: np.ndarray            # (T, 17) observation of that state
    success: bool              # a standing bridge
    out_of_reach: bool
    moved: bool
    substeps: int
    skyline: np.ndarray | None = None


def restore(env: DesignEnv, state: np.ndarray):
    """Restore exactly (fresh solver, the state's own restitution): bit-identical replays."""
    env.reset(state=state)
    env.world.set_state(state)


def simulate(env: DesignEnv, state: np.ndarray, instr) -> Outcome:
    """Restore `state` in `env` (a FAST DesignEnv) and carry out one instruction: an action
    tuple (id_class, jy, jz, jt) or a continuous `Placement` (None = no-op)."""
    restore(env, state)
    return carry_out(env, instr)


def carry_out(env: DesignEnv, instr) -> Outcome:
    """One instruction in `env` as it stands (no restore): what a twin that keeps running does."""
    if isinstance(instr, Placement) or instr is None:
        return _step_placement(env, instr)
    _, _, _, info = env.step(tuple(int(x) for x in instr))
    return Outcome(env.get_state(), env.observe(), info["success"], info["out_of_reach"], info["moved"],
                   info["substeps"], info["skyline"])


def _step_placement(env: DesignEnv, pl: Placement | None) -> Outcome:
    """DesignEnv.step for a continuous placement (the scripted designer's instructions), under
    the env's low level."""
    _, _, _, info = env.place(pl)
    return Outcome(env.get_state(), env.observe(), info["success"], info["out_of_reach"], info["moved"],
                   info["substeps"], info["skyline"])


# -- simulators: in-process and a worker pool -------------------------------------------------------
class LocalSim:
    """Simulates in this process, one job after the other."""

    def __init__(self, env_kw: dict | None = None):
        self.env = DesignEnv(profile=FAST, seed=0, **(env_kw or {}))
        self.n_workers = 1

    def run(self, jobs, deadline=None, min_jobs: int = 1):
        """jobs: [(state, instr)] -> (outcomes aligned with jobs, None where not simulated;
        exhausted: the deadline stopped it before every job ran)."""
        out = [None] * len(jobs)
        for i, (state, instr) in enumerate(jobs):
            if i >= min_jobs and deadline is not None and time.monotonic() >= deadline:
                return out, True
            out[i] = simulate(self.env, state, instr)
        return out, False

    def close(self):
        if self.env is not None:
            self.env.world.close()
            self.env = None


def _sim_worker(conn, env_kw=None):
    env = DesignEnv(profile=FAST, seed=0, **(env_kw or {}))
    while True:
        msg = conn.recv()
        if msg is None:
            conn.send(True)
            return
        jid, state, instr = msg
        try:
            conn.send((jid, simulate(env, state, instr)))
        except Exception as e:          # report, keep serving
            conn.send((jid, e))


class SimPool:
    """Worker processes (forkserver), each holding a FAST twin; jobs go to whichever is free."""

    def __init__(self, n: int, env_kw: dict | None = None):
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        self.conns, self.procs = [], []
        for _ in range(n):
            a, b = ctx.Pipe()
            proc = ctx.Process(target=_sim_worker, args=(b, env_kw), daemon=True)
            proc.start()
            self.conns.append(a)
            self.procs.append(proc)
        self.n_workers = n

    def run(self, jobs, deadline=None, min_jobs: int = 1):
        out = [None] * len(jobs)
        nxt, busy, exhausted, error = 0, {}, False, None
        free = list(self.conns)
        while (nxt < len(jobs) and not exhausted) or busy:
            while free and nxt < len(jobs) and not exhausted:
                if nxt >= min_jobs and deadline is not None and time.monotonic() >= deadline:
                    exhausted = True
                    break
                c = free.pop()
                state, instr = jobs[nxt]
                c.send((nxt, state, instr))
                busy[c] = nxt
                nxt += 1
            if not busy:
                continue
            for c in mp_wait(list(busy)):
                jid, res = c.recv()
                del busy[c]
                free.append(c)
                if isinstance(res, Exception):
                    error = error or RuntimeError(f"search worker failed on job {jid}: {res!r}")
                    exhausted = True          # stop dispatching, drain what is in flight
                    continue
                out[jid] = res
        if error is not None:
            raise error
        return out, exhausted or nxt < len(jobs)

    def close(self):
        from cell.core.workers import close_workers
        close_workers(self.conns, self.procs, None)
        self.conns, self.procs = [], []


# -- results -------------------------------------------------------------------------------------
@dataclass
class Node:
    state: np.ndarray
    obs: np.ndarray
    actions: tuple = ()              # instructions from the design's start to this node
    states: tuple = ()               # the state each instruction was simulated from
    success: bool = False
    value: float = 0.0
    order: int = 0                   # proposal order among siblings (tie-break)


@dataclass
class DesignResult:
    actions: list                    # instructions in build order (tuples or Placements)
    states: list                     # the state each one is carried out from (predicted)
    success: bool                    # the last state is a standing bridge (as simulated)
    final_state: np.ndarray
    design_s: float                  # wall-clock time spent designing
    sims: int                        # simulations run
    info: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.actions)


# -- the search -----------------------------------------------------------------------------------
class Search:
    """Search(policy_model, k=16, beam=1, budget_s=30, workers=os.cpu_count(), seed=0, feasible=None)

    model: an ActorCritic (anything with dist(obs) -> id_logits/pose_logits, value(obs) and
    cfg.max_blocks). k: candidates per expanded node per step, the argmax included (k=1 is
    the open-loop policy). proposer: "policy" (argmax + samples) or "random" (uniform
    instructions, the baseline; the anchor is off). feasible: the motion low level's hook.
    """

    def __init__(self, model, k: int = 16, beam: int = 1, budget_s: float | None = 30.0,
                 workers: int | None = None, seed: int = 0, feasible=None, proposer: str = "policy",
                 temperature: float = 1.0, horizon: int = HORIZON, anchor: bool | None = None,
                 max_draws: int = 8, scripted: bool = False, joint_gap: float | None = None,
                 env_kw: dict | None = None, refine: int = 0, refine_budget_s: float | None = 5.0):
        if k < 1 or beam < 1:
            raise ValueError(f"k and beam must be >= 1, got k={k}, beam={beam}")
        if proposer not in ("policy", "random"):
            raise ValueError(f"proposer must be 'policy' or 'random', got {proposer!r}")
        if budget_s is not None and not budget_s >= 0:
            raise ValueError(f"budget_s must be >= 0 or None, got {budget_s}")
        self.model = model
        self.k, self.beam, self.budget_s = int(k), int(beam), budget_s
        self.seed = int(seed)
        self.feasible = feasible
        self.proposer = proposer
        self.temperature = float(temperature)
        self.horizon = int(horizon)
        self.anchor = (proposer == "policy") if anchor is None else bool(anchor)
        self.max_draws = max_draws
        # scripted: True tries the scripted plan after the policy's rollout, "first" before it
        # (the motion low level: the policy's placements are not checked by a planner here,
        # the scripted designer's are made for the gripper)
        if scripted not in (False, True, "first"):
            raise ValueError(f"scripted must be False, True or 'first', got {scripted!r}")
        self.scripted, self.scripted_first, self.joint_gap = bool(scripted), scripted == "first", joint_gap
        self._loop = None                # the scripted closed loop of this bridge (layout from step 0)
        self.max_blocks = model.cfg.max_blocks if model is not None else MAX_BLOCKS
        workers = (os.cpu_count() or 1) if workers is None else int(workers)
        # env_kw: the simulations' low level (default teleport with continuous placements, what
        # a build's search simulates; cell eval reads a designer under the training's low level)
        self.sim = SimPool(workers, env_kw) if workers >= 2 else LocalSim(env_kw)
        self.history: list = []          # (state digest, instruction) of every simulation of the last design
        self._simulated: set = set()
        self._cache: dict = {}           # (digest, instr) -> Outcome, within one design
        self._feasible: dict = {}        # (digest, instr) -> the hook's answer, within one design
        self._refused: tuple = (None, frozenset())   # (state digest, block indices the low level refused there)
        self._fixed: frozenset = frozenset()         # block indices never to move (a continued build's placed ones)
        self._root_joints: tuple = (None, None)      # (state digest, the arm's joints there): plan checks start there
        self._plan = None                # (DesignResult, t0) followed by step() while the twin agrees
        self._bridge_deadline = None
        self._bridge_started = False
        self.sims = 0
        # refinement inside the bin (designer/refine.py): each binned instruction the design
        # keeps is tried at up to `refine` poses within its bin; 0 is the paper's grid
        self.refiner = None
        if refine > 1:
            from cell.designer.refine import Refiner
            self.refiner = Refiner(lambda jobs, deadline: self._run(jobs, deadline), self._values, refine,
                                   refine_budget_s)

    # -- lifecycle --------------------------------------------------------------------------------
    def close(self):
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # -- simulation with a record -----------------------------------------------------------------
    def _run(self, jobs, deadline=None, min_jobs=1):
        """Simulate [(state, instr)], reusing outcomes already simulated in this design."""
        keys = [(digest(s), _key(a)) for s, a in jobs]
        todo, seen = [], set()
        for i, key in enumerate(keys):
            if key not in self._cache and key not in seen:
                seen.add(key)
                todo.append(i)
        res, exhausted = self.sim.run([jobs[i] for i in todo], deadline,
                                      min_jobs=sum(1 for i in todo if i < min_jobs))
        for i, r in zip(todo, res):
            if r is not None:
                self._cache[keys[i]] = r
                self.history.append(keys[i])
                self._simulated.add(keys[i])
                self.sims += 1
        return [self._cache.get(key) for key in keys], exhausted

    def was_simulated(self, state, instr) -> bool:
        return (digest(as_state(state)), _key(instr)) in self._simulated

    # -- policy -------------------------------------------------------------------------------------
    def _values(self, obs_list) -> np.ndarray:
        return values_of(self.model, obs_list)

    def _argmax(self, obs) -> tuple:
        with torch.no_grad():
            d = self.model.dist(torch.as_tensor(obs)[None])
        cls = int(d.id_logits[0].argmax())
        if cls == 0:
            return NOOP
        return (cls, *(int(x) for x in d.pose_logits[0, cls - 1].argmax(-1)))

    def _propose(self, nodes, t: int, k: int) -> list:
        """Per node, up to k distinct candidate instructions (argmax first)."""
        if self.proposer == "random":
            return [self._random(nd, t, j, k) for j, nd in enumerate(nodes)]
        with torch.no_grad():
            d = self.model.dist(torch.as_tensor(np.stack([nd.obs for nd in nodes])))
        out = []
        for j in range(len(nodes)):
            id_l, pose_l = d.id_logits[j], d.pose_logits[j]
            cls = int(id_l.argmax())
            first = NOOP if cls == 0 else (cls, *(int(x) for x in pose_l[cls - 1].argmax(-1)))
            cands, seen = [first], {first}
            if k > 1:
                g = torch.Generator().manual_seed(_seed(self.seed, t, j))
                temp = max(self.temperature, 1e-6)
                for _ in range(self.max_draws):
                    m = 4 * k
                    c = _gumbel_argmax((id_l / temp).expand(m, -1), g)
                    bins = _gumbel_argmax(pose_l[(c - 1).clamp(min=0)] / temp, g)      # (m, 3)
                    for ci, b in zip(c.tolist(), bins.tolist()):
                        a = NOOP if ci == 0 else (ci, *b)
                        if a not in seen:
                            seen.add(a)
                            cands.append(a)
                            if len(cands) >= k:
                                break
                    if len(cands) >= k:
                        break
            out.append(cands)
        return out

    def _random(self, node, t, j, k) -> list:
        rng = np.random.default_rng([self.seed, t, j, 7])
        n = int(node.state[0])
        cands, seen = [], set()
        for _ in range(self.max_draws * k):
            cls = int(rng.integers(0, n + 1))
            a = NOOP if cls == 0 else (cls, *(int(x) for x in rng.integers(0, N_BINS, 3)))
            if a not in seen:
                seen.add(a)
                cands.append(a)
                if len(cands) >= k:
                    break
        return cands

    # -- one depth of the beam ----------------------------------------------------------------------
    def _expand(self, nodes, t: int, k: int, deadline):
        """-> (children ranked best first, at most self.beam, feasible; exhausted flag)."""
        cands = self._propose(nodes, t, k)
        jobs, owners = [], []
        for r in range(max(len(c) for c in cands)):        # rank-major: every node's argmax first
            for j, c in enumerate(cands):
                if r < len(c):
                    jobs.append((nodes[j].state, c[r]))
                    owners.append((j, r))
        res, exhausted = self._run(jobs, deadline, min_jobs=len(nodes))
        done = [(i, o) for i, o in enumerate(res) if o is not None]
        values = self._values([o.obs for _, o in done])
        children = []
        for (i, o), v in zip(done, values):
            j, r = owners[i]
            p = nodes[j]
            children.append((p, Node(o.state, o.obs, p.actions + (jobs[i][1],), p.states + (p.state,),
                                     o.success, float(v), order=i)))
        children.sort(key=lambda pc: (not pc[1].success, -pc[1].value, pc[1].order))
        kept, seen = [], set()
        for p, ch in children:
            dg = digest(ch.state)
            if dg in seen:                                # two instructions, one resulting state
                continue
            if not self._is_feasible(p, ch.actions[-1]):
                continue
            seen.add(dg)
            kept.append(self._refined_child(p, ch) if self.refiner is not None else ch)
            if len(kept) >= self.beam:
                break
        if not kept:                                     # nothing feasible: the no-op, simulated
            res, _ = self._run([(nd.state, NOOP) for nd in nodes])
            vals = self._values([o.obs for o in res])
            kept = sorted((Node(o.state, o.obs, nd.actions + (NOOP,), nd.states + (nd.state,), o.success,
                                float(v), order=i) for i, (nd, o, v) in enumerate(zip(nodes, res, vals))),
                          key=lambda ch: (not ch.success, -ch.value, ch.order))[:self.beam]
        info = dict(depth=t, proposed=sum(len(c) for c in cands), simulated=len(done))
        return kept, exhausted, info

    def _refine(self, parent: Node, instr):
        """The best pose inside instr's bin from parent (designer/refine.py), simulated."""
        self.refiner.feasible = lambda _state, pl: self._is_feasible(parent, pl)
        return self.refiner.refine(parent.state, instr)[0]

    def _refined_child(self, parent: Node, ch: Node) -> Node:
        instr = self._refine(parent, ch.actions[-1])
        if instr is ch.actions[-1]:
            return ch
        (o,), _ = self._run([(parent.state, instr)])      # simulated by the refiner: from the cache
        v = float(self._values([o.obs])[0])
        return Node(o.state, o.obs, parent.actions + (instr,), parent.states + (parent.state,), o.success, v,
                    order=ch.order)

    def _is_feasible(self, parent: Node, instr) -> bool:
        pl = instr if isinstance(instr, Placement) else decode(instr)
        if pl is None:
            return True
        if pl.index in self._fixed:
            return False                                # placed before the build was continued: it stays
        dg = digest(parent.state)
        if dg == self._refused[0] and pl.index in self._refused[1]:
            return False                                # the cell's low level already said no here
        if self.feasible is None:
            return True
        key = (dg, _key(instr))      # a plan check costs 0.1-1 s: ask once per design
        if key not in self._feasible:
            scene, _ = scene_from_state(parent.state)
            if dg == self._root_joints[0]:
                # the first move plans from where the arm is (the cell's planner does the same); later
                # ones from home, where each pick-and-place ends
                scene.joints = list(self._root_joints[1])
            self._feasible[key] = bool(self.feasible(scene, pl))
        return self._feasible[key]

    # -- the anchor: the policy's own argmax rollout ----------------------------------------------
    def _rollout(self, root: Node, t0: int) -> Node:
        nd = root
        for t in range(t0, self.horizon):
            a = self._argmax(nd.obs)
            if not self._is_feasible(nd, a):
                a = NOOP                                  # a failed plan acts as a no-op
            elif self.refiner is not None:
                a = self._refine(nd, a)
            (o,), _ = self._run([(nd.state, a)])
            nd = Node(o.state, o.obs, nd.actions + (a,), nd.states + (nd.state,), o.success)
            if o.success:
                break
        return nd

    def _scripted_anchor(self, root: Node, t0: int, info: dict):
        sc = self._scripted_rollout(root, t0)
        info["scripted_success"] = sc.success
        if sc.success:
            info["source"] = "scripted"
            return sc
        return None

    def _scripted_rollout(self, root: Node, t0: int) -> Node:
        """The scripted designer's closed loop from `root`, simulated step by step. Its layout
        is the one chosen at step 0 of this bridge; a copy of that loop continues from here."""
        import copy

        from cell.designer.scripted import ClosedLoop
        if t0 == 0 or self._loop is None:
            self._loop = ClosedLoop(scene_from_state(root.state)[0], self.joint_gap)
        loop, nd = copy.deepcopy(self._loop), root
        for t in range(t0, self.horizon):
            p, _ = loop.next(scene_from_state(nd.state)[0])
            if p is None or not self._is_feasible(nd, p):
                break                                     # it has nothing (more) it can do
            (o,), _ = self._run([(nd.state, p)])
            nd = Node(o.state, o.obs, nd.actions + (p,), nd.states + (nd.state,), o.success)
            if o.success:
                break
        return nd

    # -- public API ---------------------------------------------------------------------------------
    def design(self, x, t0: int = 0, deadline: float | None = None) -> DesignResult:
        """A whole instruction sequence from scene/state `x` (at design step t0), simulated
        step by step; stops at the first standing bridge or at the horizon."""
        start = time.monotonic()
        if deadline is None and self.budget_s is not None:
            deadline = start + self.budget_s
        self._cache, self.history, self._simulated = {}, [], set()    # per design: memory stays bounded
        self._feasible = {}
        sims0 = self.sims
        state = as_state(x)
        root = Node(state, obs_of_state(state, self.max_blocks))
        info = dict(k=self.k, beam=self.beam, proposer=self.proposer, budget_s=self.budget_s,
                    budget_exhausted=False, exhausted_at=None, anchor_success=None, scripted_success=None,
                    source=None, depths=0, proposed=0, expanded=0)
        best = None
        if self.scripted_first:
            best = self._scripted_anchor(root, t0, info)
        if best is None and self.anchor:
            anc = self._rollout(root, t0)
            info["anchor_success"] = anc.success
            if anc.success:
                best, info["source"] = anc, "anchor"
        if best is None and self.scripted and not self.scripted_first:
            best = self._scripted_anchor(root, t0, info)
        if best is None and not (self.anchor and self.k == 1 and self.beam == 1):
            nodes, k = [root], self.k
            for t in range(t0, self.horizon):
                if k > 1 and deadline is not None and time.monotonic() >= deadline:
                    info["budget_exhausted"], info["exhausted_at"] = True, t
                    nodes, k = nodes[:1], 1                # finish the best branch, one sim per step
                nodes, exhausted, di = self._expand(nodes, t, k, deadline if k > 1 else None)
                info["depths"] += 1
                info["proposed"] += di["proposed"]
                info["expanded"] += di["simulated"]
                if exhausted and not info["budget_exhausted"]:
                    info["budget_exhausted"], info["exhausted_at"] = True, t
                if nodes[0].success:
                    break
            best, info["source"] = nodes[0], "search"
            if not best.success and self.anchor:
                info["source"] = "search (anchor failed too)"
        elif best is None:
            best, info["source"] = anc, "anchor"
        for s, a in zip(best.states, best.actions):       # the guarantee
            assert self.was_simulated(s, a), "search would return an instruction it did not simulate"
        return DesignResult(list(best.actions), list(best.states), best.success, best.state,
                            time.monotonic() - start, self.sims - sims0, info)

    def step(self, x, t: int | None = None, deadline: float | None = None, refused=(), fixed=()):
        """The next instruction for scene/state `x` at design step t -> (action, info).

        t defaults to scene.meta['step'] for a Scene, else 0; t == 0 starts a bridge (and its
        budget). The whole remaining sequence is designed and kept: while the states passed
        in are the ones it predicted, its next instruction is returned without searching
        again; a state it did not predict (the twin diverged) is searched afresh.
        `refused`: block indices whose moves the cell's low level refused from this very scene
        (its planner plans from the arm's real joints, the search's check from its own): the
        scene is searched afresh with no move of those blocks from it. `fixed`: block indices
        that never move (a continued build's blocks already in place).
        """
        state = as_state(x)
        if t is None:
            t = int(x.meta.get("step", 0)) if isinstance(x, Scene) else 0
        now = time.monotonic()
        if t == 0 or not self._bridge_started:
            self._plan, self._bridge_started = None, True
            self._bridge_deadline = None if self.budget_s is None else now + self.budget_s
        if deadline is None:
            deadline = self._bridge_deadline
        dg = digest(state)
        self._refused = (dg, frozenset(int(k) for k in refused))
        joints = getattr(x, "joints", None) if isinstance(x, Scene) else None
        self._root_joints = (dg, joints) if joints is not None and len(joints) == 7 else (None, None)
        if frozenset(fixed) != self._fixed:
            self._fixed, self._plan = frozenset(int(k) for k in fixed), None
        plan, t0 = self._plan if self._plan else (None, 0)
        i = t - t0
        if plan is not None and not refused and 0 <= i < len(plan.actions) and digest(plan.states[i]) == dg:
            a = plan.actions[i]
            # the kept plan's next step: it came from the part of the design that made the plan
            info = dict(replanned=False, t=t, source=plan.info.get("source"), design_s=0.0, sims=0)
        else:
            plan = self.design(state, t0=t, deadline=deadline)
            self._plan, i = (plan, t), 0
            a = plan.actions[0] if plan.actions else NOOP
            if not plan.actions:                          # at the horizon already: simulate the no-op
                self._run([(state, NOOP)])
            info = dict(replanned=True, t=t, source=plan.info.get("source"), design_s=plan.design_s,
                        sims=plan.sims, budget_exhausted=plan.info.get("budget_exhausted"))
        assert self.was_simulated(state, a), "search would return an instruction it did not simulate"
        nxt = plan.states[i + 1] if i + 1 < len(plan.states) else plan.final_state
        info.update(predicted_success=bool(plan.success and i == len(plan.actions) - 1),
                    plan_success=plan.success, next_state=nxt, plan_steps=len(plan.actions))
        return a, info


def values_of(model, obs_list) -> np.ndarray:
    """The value head of `model` on observations (zeros without a model)."""
    if model is None or not obs_list:
        return np.zeros(len(obs_list))
    with torch.no_grad():
        return model.value(torch.as_tensor(np.stack(obs_list))).double().numpy()


def dry_run(search: Search, env: DesignEnv, scene: Scene, stop_on_success: bool = True) -> list:
    """designer.dry_run with the search: `env` (any profile) is the twin that carries the
    instructions out; each step hands the search the twin's current state."""
    from cell.designer.designer import Step
    env.reset(scene=scene)
    steps = []
    for t in range(search.horizon):
        a, _ = search.step(env.get_state(), t)
        o = carry_out(env, a)
        steps.append(Step(t, a, as_placement(a), o.success))
        if stop_on_success and o.success:
            break
    return steps


# -- helpers ---------------------------------------------------------------------------------------
def as_placement(instr) -> Placement | None:
    """A search instruction (action tuple, or a scripted anchor's Placement) -> Placement or None."""
    return instr if isinstance(instr, Placement) else decode(instr)


def _key(instr):
    if isinstance(instr, Placement):
        return ("P", instr.index, round(instr.y, 12), round(instr.z, 12), round(instr.theta, 12))
    if instr is None:
        return NOOP
    return canonical(instr)


def _seed(*xs) -> int:
    return int(np.random.SeedSequence([int(x) for x in xs]).generate_state(1)[0])


def _gumbel_argmax(logits: torch.Tensor, generator) -> torch.Tensor:
    u = torch.rand(logits.shape, generator=generator, dtype=logits.dtype)
    return (logits - torch.log(-torch.log(u))).argmax(-1)


__all__ = ["Search", "as_placement", "DesignResult", "dry_run", "Outcome", "simulate", "carry_out", "restore", "state_of_scene", "obs_of_state",
           "LocalSim", "SimPool", "NOOP"]
