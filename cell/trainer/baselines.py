"""Baselines for the design search (cell bench search), teleport or motion low level.

Every designer here has `.design(state) -> DesignResult` (cell.designer.search): a whole
instruction sequence carried out step by step in a FAST copy of the twin from `state`
(exact replay), stopping at the first standing bridge or at the horizon.

(a) `open_loop(model)`  the paper's way: the policy's argmax at every step, no search
                        (Search with k=1: the argmax rollout itself).
(b) `Scripted`          cell.designer.scripted.plan: continuous placements from geometry,
                        carried out in order; no search, no policy.
(c) `random_search(model, k)`  k uniformly random instructions per step, simulated and ranked
                        exactly like the search (verdict, then the policy's value head) —
                        the same budget without the policy's proposals.
(d) `Ceiling`           an expensive offline search: large k and beam, no time limit, plus
                        the scripted plan (continuous, and snapped to the action bins) and
                        the open-loop rollout as candidate sequences. A task any of them
                        solves is solvable; the fraction is a lower bound on the solvable
                        fraction, an estimate of the ceiling.

On the motion low level every designer takes the same `feasible(scene, placement)` hook
(planner.service.PlanCheck): a placement that does not plan as a pick-and-place is a no-op,
as in `cell train/eval --low-level motion`; the scripted designer then leaves the gripper
its joint gap between decks.
"""
from __future__ import annotations

import time

from cell.designer import scripted
from cell.designer.search import NOOP, DesignResult, LocalSim, Search, as_placement, as_state
from cell.designer.spec import HORIZON, encode
from cell.sim_twin.world import scene_from_state


def open_loop(model, seed: int = 0, workers: int = 0, **kw) -> Search:
    """(a) argmax, k = 1."""
    return Search(model, k=1, beam=1, budget_s=None, workers=workers, seed=seed, **kw)

def random_search(model, k: int, budget_s: float | None = 30.0, seed: int = 0, workers: int = 0,
                  beam: int = 1, **kw) -> Search:
    """(c) k random instructions per step, the same scoring (value head of `model`)."""
    return Search(model, k=k, beam=beam, budget_s=budget_s, workers=workers, seed=seed, proposer="random",
                  anchor=False, **kw)

class _Sequence:
    """Carries out a fixed instruction list from a state, one simulation per step."""

    def __init__(self, sim=None, feasible=None):
        self.sim = sim or LocalSim()
        self.feasible = feasible
        self.refiner = None

    def run(self, state, instrs, horizon: int = HORIZON):
        actions, states, success, sims = [], [], False, 0
        for ins in instrs[:horizon]:
            pl = as_placement(ins)
            if self.feasible is not None and pl is not None and not self.feasible(scene_from_state(state)[0], pl):
                ins = NOOP                        # a failed plan: nothing moves
            elif self.refiner is not None and pl is not None:
                if self.feasible is not None:
                    self.refiner.feasible = lambda s, p: self.feasible(scene_from_state(s)[0], p)
                ins, info = self.refiner.refine(state, ins)
                sims += info.get("simulated", 0)
            (o,), _ = self.sim.run([(state, ins)])
            sims += 1
            actions.append(ins)
            states.append(state)
            state = o.state
            if o.success:
                success = True
                break
        return actions, states, success, state, sims

    def close(self):
        self.sim.close()

class Scripted:
    """(b) the scripted geometric designer. `quantize=True` snaps every placement to the
    policy's action bins (what the learned designer could express)."""

    def __init__(self, quantize: bool = False, feasible=None, env_kw: dict | None = None, refine: int = 0,
                 model=None):
        self.quantize = quantize
        self.feasible = feasible
        self._seq = _Sequence(LocalSim(env_kw), feasible=feasible)
        if refine > 1:       # each snapped instruction tried inside its bin, ranked by `model`'s value head
            from cell.designer.refine import Refiner
            from cell.designer.search import values_of
            self._seq.refiner = Refiner(self._seq.sim.run, lambda obs: values_of(model, obs), refine)

    def plan(self, state) -> list:
        scene, _ = scene_from_state(as_state(state))
        # teleport: decks end to end; motion: the gripper's joint gap between them
        pls = scripted.plan(scene, joint_gap=None if self.feasible is not None else 0.0)
        if self.quantize:
            return [encode(p.index, p.y, p.z, p.theta) for p in pls]
        return pls

    def design(self, state, **_) -> DesignResult:
        state = as_state(state)
        t0 = time.monotonic()
        instrs = self.plan(state)
        plan_s = time.monotonic() - t0
        actions, states, success, final, sims = self._seq.run(state, instrs)
        info = dict(source="scripted" + ("-quantized" if self.quantize else ""), planned=len(instrs),
                    no_layout=not instrs, budget_exhausted=False)
        # design time: the plan, and with the motion low level its plan checks (asked while the
        # twin carries the placements out, one simulation each: ~5 ms, counted too)
        design_s = plan_s if self.feasible is None and self._seq.refiner is None else time.monotonic() - t0
        return DesignResult(actions, states, success, final, design_s, sims, info)

    def close(self):
        self._seq.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

class Ceiling:
    """(d) expensive offline search: is the task solvable at all (by anything we have)?"""

    def __init__(self, model, k: int = 128, beam: int = 4, seed: int = 0, workers: int = 0,
                 budget_s: float | None = None, feasible=None):
        self.search = Search(model, k=k, beam=beam, budget_s=budget_s, workers=workers, seed=seed, feasible=feasible,
                             scripted=feasible is not None)
        self.scripted = Scripted(feasible=feasible)
        self.scripted_q = Scripted(quantize=True, feasible=feasible)

    def design(self, state, **_) -> DesignResult:
        state = as_state(state)
        t0 = time.monotonic()
        tried = {}
        for name, d in (("scripted", self.scripted), ("scripted-quantized", self.scripted_q)):
            r = d.design(state)
            tried[name] = r.success
            if r.success:
                return self._done(r, name, tried, t0)
        r = self.search.design(state)       # the open-loop rollout is its anchor
        tried["anchor"] = r.info.get("anchor_success")
        tried["search"] = r.success
        return self._done(r, r.info.get("source") if r.success else "none", tried, t0)

    @staticmethod
    def _done(r, source, tried, t0):
        info = dict(r.info, solved_by=source, tried=tried)
        return DesignResult(r.actions, r.states, r.success, r.final_state, time.monotonic() - t0, r.sims, info)

    def close(self):
        self.search.close()
        self.scripted.close()
        self.scripted_q.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

__all__ = ["open_loop", "random_search", "Scripted", "Ceiling", "NOOP"]
