"""Refinement inside the action grid's bin: candidates in a fixed order around the bin's centre,
ranked by a standing bridge, then the value head, then nearness; a refused pose is passed over;
the search sends the refined instruction it simulated, the same one every time."""
from dataclasses import dataclass

import numpy as np
import pytest

from cell.designer.refine import MAX_REFINE, T_BIN, Y_BIN, Z_BIN, Refiner, candidates
from cell.designer.spec import Placement, encode

CENTRE = Placement(2, 0.60, 0.225, 0.0)


def test_candidates_start_at_the_centre_and_stay_within_a_bin():
    c = candidates(CENTRE, MAX_REFINE)
    assert c[0] == (CENTRE, 0.0) and len(c) == MAX_REFINE == len({p for p, _ in c})
    for p, d in c:
        assert p.index == 2 and abs(p.y - CENTRE.y) <= Y_BIN + 1e-12
        assert abs(p.z - CENTRE.z) <= Z_BIN / 2 + 1e-12 and abs(p.theta) <= T_BIN / 2 + 1e-12
    assert [d for _, d in c] == [d for _, d in candidates(CENTRE, MAX_REFINE)]     # a fixed order
    assert candidates(CENTRE, 3) == c[:3]


@dataclass
class _Out:
    success: bool
    obs: float


def _refiner(outcome_of, n=MAX_REFINE, feasible=None):
    """A refiner whose simulator answers from `outcome_of(placement)` and whose value is obs."""
    calls = []

    def run(jobs, deadline):
        calls.append(len(jobs))
        return [outcome_of(instr) for _, instr in jobs], False
    return Refiner(run, lambda obs: np.array(obs, float), n, feasible=feasible), calls


def test_a_standing_pose_beats_the_centre_and_a_higher_value_beats_a_lower():
    target = candidates(CENTRE, MAX_REFINE)[4][0]
    r, calls = _refiner(lambda p: _Out(p == target, 0.0))
    best, info = r.refine(None, CENTRE)
    assert best == target and info["offset_mm"] == pytest.approx(1000 * (target.y - CENTRE.y), abs=0.01)
    assert calls == [MAX_REFINE]
    r, _ = _refiner(lambda p: _Out(False, -abs(p.y - 0.603)))       # the value peaks 3 mm off centre
    best, _ = r.refine(None, CENTRE)
    assert abs(best.y - 0.603) <= Y_BIN / 4 + 1e-9


def test_all_equal_keeps_the_centre_and_a_refused_pose_is_passed_over():
    r, _ = _refiner(lambda p: _Out(False, 0.0))
    assert r.refine(None, CENTRE)[0] == CENTRE
    target = candidates(CENTRE, MAX_REFINE)[1][0]
    r, _ = _refiner(lambda p: _Out(p == target, 0.0), feasible=lambda s, p: p != target)
    assert r.refine(None, CENTRE)[0] != target


def test_the_paper_grid_and_the_no_op_are_left_as_they_are():
    r, calls = _refiner(lambda p: _Out(True, 1.0), n=0)
    a = encode(2, 0.6, 0.225, 0.0)
    assert r.refine(None, a)[0] == a and calls == []
    r, calls = _refiner(lambda p: _Out(True, 1.0))
    assert r.refine(None, (0, 0, 0, 0))[0] == (0, 0, 0, 0) and calls == []
    with pytest.raises(ValueError):
        Refiner(None, None, MAX_REFINE + 1)


def test_the_search_sends_a_refined_instruction_it_simulated_the_same_each_time():
    from cell.designer.policy_file import load_policy
    from cell.designer.search import Search
    from cell.trainer.evaluate import eval_task_state
    model, _ = load_policy("policies/bridge-xarm7")
    state = eval_task_state(3, seed=11)
    firsts = []
    for _ in range(2):
        with Search(model, k=1, budget_s=None, workers=0, seed=4, refine=5) as s:
            a, info = s.step(state, 0)
            assert isinstance(a, Placement) and s.was_simulated(state, a)
            assert s.refiner.stats["instructions"] >= 1 and s.refiner.stats["simulations"] >= 5
            firsts.append(a)
    assert firsts[0] == firsts[1]
