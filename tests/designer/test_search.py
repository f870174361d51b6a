"""Design search (cell.designer.search) and its baselines on the teleport low level.

Properties: every returned instruction was simulated from the state it is returned for;
the budget stops the search early and says so; the same seed gives the same sequence
(in-process and in worker processes); with k > 1 the search is never worse than k = 1,
task by task (the argmax rollout is simulated first and kept when it builds a bridge).
"""
import numpy as np
import pytest
import torch

from cell.core.tasks import HEADLINE, TaskConfig
from cell.designer import search as S
from cell.designer.mdp import DesignEnv
from cell.designer.policy import MASK, ActionDist, ActorCritic
from cell.designer.spec import N_BINS
from cell.sim_twin.world import FAST
from cell.trainer.baselines import Ceiling, Scripted, open_loop, random_search

HEADLINE_CFG = TaskConfig(n_choices=(7,), gap_range=HEADLINE["gap_range"])
H = 8          # a short horizon keeps failing searches cheap


def headline_state(seed):
    env = DesignEnv(HEADLINE_CFG, FAST, seed=seed)
    env.reset()
    s = env.get_state()
    env.world.close()
    return s


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    return ActorCritic().eval()


@pytest.fixture
def spy(monkeypatch):
    """Records every (state digest, instruction) that reaches the simulator."""
    seen = []
    real = S.simulate

    def rec(env, state, instr):
        seen.append((S.digest(state), S._key(instr)))
        return real(env, state, instr)
    monkeypatch.setattr(S, "simulate", rec)
    return seen


class ScriptedPrior(torch.nn.Module):
    """A stand-in policy whose argmax is the scripted plan snapped to the bins (step i = the
    number of blocks in the valley), other classes and bins nearly as likely, and an
    adversarial value head (pseudo-random in the observation): a greedy search that trusted
    it would leave the argmax path."""

    def __init__(self, plan):
        super().__init__()
        self.plan = plan
        self.cfg = ActorCritic().cfg

    def dist(self, obs):
        obs = torch.as_tensor(obs, dtype=torch.float32)
        b, t = obs.shape[0], obs.shape[1]
        idl = torch.full((b, t + 1), MASK)
        pose = torch.zeros((b, t, 3, N_BINS))
        for r in range(b):
            present = obs[r, :t - 2, 12:15].norm(dim=-1) > 0
            idl[r, 0] = 0.0
            idl[r, 1:t - 1][present] = 0.0
            i = int(((obs[r, :t - 2, 0] > -0.5) & present).sum())
            if i < len(self.plan):
                a = self.plan[i]
                idl[r, a[0]] = 1.5
                for d in range(3):
                    pose[r, a[0] - 1, d, a[1 + d]] = 1.5
            else:
                idl[r, 0] = 3.0
        return ActionDist(idl, pose)

    def value(self, obs):
        obs = torch.as_tensor(obs, dtype=torch.float32)
        return torch.tensor([float(np.random.default_rng(abs(hash(o.numpy().tobytes())) % 2 ** 32).random())
                             for o in obs])


# -- the guarantee -----------------------------------------------------------------------------------
def test_never_returns_an_instruction_it_did_not_simulate(model, spy):
    s0 = headline_state(11)
    with S.Search(model, k=6, beam=1, budget_s=None, workers=0, seed=3, horizon=H) as srch:
        r = srch.design(s0)
        assert r.steps == H and len(r.states) == H
        for st, a in zip(r.states, r.actions):
            assert (S.digest(st), S._key(a)) in spy
        assert set(srch.history) <= set(spy)
        # closed loop through step(): a twin that diverges (restitution redrawn) forces re-planning
        twin = DesignEnv(HEADLINE_CFG, FAST, seed=5)
        twin.reset(state=s0)
        s, replans = s0, 0
        for t in range(4):
            a, info = srch.step(s, t)
            assert (S.digest(s), S._key(a)) in spy
            replans += info["replanned"]
            twin.step(a)
            s = twin.get_state()
        assert replans >= 2
    # beam, and a feasibility hook that refuses every move: only the (simulated) no-op remains
    spy.clear()
    with S.Search(model, k=4, beam=3, budget_s=None, workers=0, seed=0, horizon=3,
                  feasible=lambda scene, pl: False) as srch:
        r = srch.design(s0)
        assert all(a == S.NOOP for a in r.actions)
        for st, a in zip(r.states, r.actions):
            assert (S.digest(st), S._key(a)) in spy


def test_simulated_outcome_is_the_twin_outcome(model):
    """Exact replay: a design simulated in one process replays bit for bit in another twin."""
    s0 = headline_state(12)
    with S.Search(model, k=4, budget_s=None, workers=0, seed=1, horizon=5) as srch:
        r = srch.design(s0)
    twin = DesignEnv(profile=FAST, seed=99)
    s = s0
    for st, a in zip(r.states, r.actions):
        assert np.array_equal(st, s)
        s = S.simulate(twin, s, a).state
    assert np.array_equal(s, r.final_state)


# -- budget ---------------------------------------------------------------------------------------------
def test_tiny_budget_stops_early_and_says_so(model):
    s0 = headline_state(13)
    with S.Search(model, k=32, budget_s=0.0, workers=0, seed=0, horizon=H) as srch:
        r = srch.design(s0)
        a, info = srch.step(s0, 0)
    assert r.info["budget_exhausted"] and r.info["exhausted_at"] == 0
    assert r.sims <= H                       # the argmax rollout only: one simulation per step
    assert info["budget_exhausted"]
    with S.Search(model, k=32, budget_s=None, workers=0, seed=0, horizon=2) as srch:
        full = srch.design(s0)
    assert not full.info["budget_exhausted"] and full.sims > 32


# -- determinism ------------------------------------------------------------------------------------------
def test_same_seed_same_sequence(model):
    s0 = headline_state(14)
    runs = []
    for _ in range(2):
        with S.Search(model, k=6, beam=2, budget_s=None, workers=0, seed=7, horizon=4) as srch:
            runs.append(srch.design(s0))
    assert runs[0].actions == runs[1].actions
    assert np.array_equal(runs[0].final_state, runs[1].final_state)
    with S.Search(model, k=6, beam=2, budget_s=None, workers=0, seed=8, horizon=4) as srch:
        other = srch.design(s0)
    assert other.actions != runs[0].actions      # the seed matters


def test_worker_pool_matches_in_process(model):
    s0 = headline_state(15)
    with S.Search(model, k=5, budget_s=None, workers=0, seed=2, horizon=3) as a:
        ra = a.design(s0)
    with S.Search(model, k=5, budget_s=None, workers=2, seed=2, horizon=3) as b:
        assert isinstance(b.sim, S.SimPool)
        rb = b.design(s0)
    assert ra.actions == rb.actions and np.array_equal(ra.final_state, rb.final_state)


# -- never worse than k = 1 ---------------------------------------------------------------------------------
def test_search_never_worse_than_k1_on_fixed_tasks(model):
    """Per task: if k=1 (the argmax rollout) builds a bridge, so does every k > 1, whatever
    the value head says. Tasks where the prior's argmax is the snapped scripted plan (it
    succeeds) and the random policy (it fails) are both in the set."""
    results = []
    for seed in (100, 101, 103, 104):
        s0 = headline_state(seed)
        prior = ScriptedPrior(Scripted(quantize=True).plan(s0))
        row = []
        for k in (1, 4, 8):
            with S.Search(prior, k=k, budget_s=None, workers=0, seed=0, horizon=10) as srch:
                row.append(srch.design(s0).success)
        with S.Search(prior, k=8, budget_s=None, workers=0, seed=0, horizon=10, anchor=False) as srch:
            row.append(srch.design(s0).success)      # no anchor: the adversarial value misleads it
        with S.Search(model, k=1, budget_s=None, workers=0, horizon=4) as a, \
                S.Search(model, k=4, budget_s=None, workers=0, horizon=4) as b:
            row += [a.design(s0).success, b.design(s0).success]
        results.append(row)
    assert sum(r[0] for r in results) >= 3             # the snapped scripted plan builds bridges
    assert not all(r[3] for r in results)              # without the anchor the value head misleads it
    for r in results:
        assert r[1] >= r[0] and r[2] >= r[0]            # k=4, 8 never worse than k=1
        assert r[5] >= r[4]


# -- baselines -------------------------------------------------------------------------------------------------
def test_baselines_design(model):
    s0 = headline_state(100)
    with Scripted() as sc:
        r = sc.design(s0)
    assert r.success and 3 <= r.steps <= 7 and r.info["source"] == "scripted"
    with open_loop(model, horizon=3) as ol:
        r1 = ol.design(s0)
    assert r1.steps == 3 and r1.info["source"] == "anchor"
    with random_search(model, k=3, budget_s=None, horizon=2) as rs:
        rr = rs.design(s0)
    assert rr.info["anchor_success"] is None and rr.sims <= 6
    with Ceiling(model, k=4, beam=2) as c:
        rc = c.design(s0)
    assert rc.success and rc.info["solved_by"] == "scripted"


def test_state_of_scene_round_trip():
    env = DesignEnv(HEADLINE_CFG, FAST, seed=3)
    env.reset()
    s = env.get_state()
    st = S.state_of_scene(env.scene(), restitution=0.5)
    assert st.shape == s.shape
    assert np.allclose(np.delete(st, np.arange(21, len(st), 15)), np.delete(s, np.arange(21, len(s), 15)))
    assert np.allclose(S.obs_of_state(s), env.observe())


def test_bench_smoke(tmp_path):
    from cell.cli import main
    md, png = tmp_path / "s.md", tmp_path / "s.png"
    rc = main(["bench", "search", "--episodes", "2", "--ks", "1,2", "--ceiling-episodes", "1", "--ceiling-k", "2",
               "--ceiling-beam", "1", "--horizon", "3", "--jobs", "1", "--md", str(md), "--png", str(png), "--json"])
    assert rc == 0
    text = md.read_text()
    assert "scripted (b)" in text and "search K=2" in text and "0 mismatches" in text
    assert png.stat().st_size > 1000


def test_dry_run_in_a_diverging_twin(model):
    """`cell design --search`: the twin keeps running (no restores), the search re-plans."""
    from cell.core.tasks import task_from_seed
    scene = task_from_seed(4, HEADLINE_CFG)
    env = DesignEnv(profile=FAST, seed=0)
    with S.Search(model, k=3, budget_s=5, workers=0, seed=0, horizon=3) as srch:
        steps = S.dry_run(srch, env, scene)
    assert 1 <= len(steps) <= 3 and all(len(st.action) == 4 for st in steps)


def test_scripted_anchor_builds_what_the_scripted_designer_builds_and_only_what_it_simulated(model, spy):
    """`cell build`'s default search: an untrained policy builds nothing, the scripted anchor
    does; every returned placement was simulated; a diverged state continues the step-0 layout."""
    from cell.designer.scripted import JOINT_GAP, ClosedLoop
    from cell.designer.spec import Placement
    from cell.sim_twin.world import scene_from_state
    s0 = headline_state(11)
    with S.Search(model, k=1, budget_s=None, workers=0, seed=0, horizon=H) as plain:
        assert not plain.design(s0).success                    # the policy alone: no bridge
    with S.Search(model, k=4, budget_s=None, workers=0, seed=0, horizon=H, scripted=True) as srch:
        r = srch.design(s0)
        assert r.success and r.info["source"] == "scripted" and r.info["anchor_success"] is False
        assert all(isinstance(a, Placement) for a in r.actions)
        for st, a in zip(r.states, r.actions):
            assert (S.digest(st), S._key(a)) in spy
        plan = ClosedLoop(scene_from_state(s0)[0], JOINT_GAP).plan
        assert [a.index for a in r.actions] == [p.index for p in plan][:len(r.actions)]
        again = srch.design(s0)
        assert [S._key(a) for a in again.actions] == [S._key(a) for a in r.actions]
        # mid-build, from a state the search did not predict, it goes on with the same layout
        mid = r.states[2].copy()
        mid[-1] = 0.61                                         # another restitution: a new digest
        a, info = srch.step(mid, 2)
        assert info["replanned"] and isinstance(a, Placement) and a.index == r.actions[2].index
        assert (S.digest(mid), S._key(a)) in spy


def test_bench_chart_takes_a_row_that_builds_every_bridge(tmp_path):
    """A 100/100 row: Wilson's upper end is 1 up to rounding; the chart must still draw."""
    from cell.bench.search import plot
    from cell.trainer.evaluate import wilson
    rows = [dict(designer=name, success_rate=k / 100, ci95=list(wilson(k, 100)), design_s_median=0.1,
                 design_s_p95=0.4) for name, k in (("search K=16 + scripted plan", 100), ("open loop", 66))]
    plot(dict(rows=rows, episodes=100, solvable_fraction=1.0, policy_env_steps=1), tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_scripted_first_goes_before_the_policys_rollout(model):
    s0 = headline_state(11)
    with S.Search(model, k=4, budget_s=None, workers=0, seed=0, horizon=H, scripted="first") as srch:
        r = srch.design(s0)
        assert r.success and r.info["source"] == "scripted" and r.info["anchor_success"] is None
    with pytest.raises(ValueError):
        S.Search(model, scripted="last")


class Refuses:
    """A feasibility hook (the motion low level's place) that refuses every placement of
    the given blocks and records what it was asked."""

    def __init__(self, blocks):
        self.blocks, self.asked = set(blocks), []

    def __call__(self, scene, pl):
        ok = pl.index not in self.blocks
        self.asked.append((pl.index, ok))
        return ok


def test_a_refused_placement_is_never_returned(model, spy):
    """With a feasibility hook, every placement the search returns was accepted by the hook
    on the state it is returned for; the scripted anchor stops at its first refused block."""
    s0 = headline_state(11)
    hook = Refuses({0, 1, 2, 3, 4, 5, 6})                 # nothing may move: no bridge
    with S.Search(model, k=4, budget_s=None, workers=0, seed=0, horizon=H, scripted="first", feasible=hook) as srch:
        r = srch.design(s0)
    assert not r.success and hook.asked
    assert all(S.as_placement(a) is None for a in r.actions)
    hook = Refuses({r0 for r0 in range(7)} - {0, 1, 2, 3, 4})   # two blocks may not move
    with S.Search(model, k=4, budget_s=None, workers=0, seed=0, horizon=H, scripted="first", feasible=hook) as srch:
        r = srch.design(s0)
        for st, a in zip(r.states, r.actions):
            pl = S.as_placement(a)
            assert pl is None or pl.index not in hook.blocks
            assert srch.was_simulated(st, a)


def test_scripted_baseline_turns_a_refused_placement_into_a_no_op(model):
    s0 = headline_state(100)
    with Scripted(feasible=Refuses(set(range(7)))) as sc:
        r = sc.design(s0)
    assert not r.success and r.actions and all(a == S.NOOP for a in r.actions)
    with Scripted(feasible=Refuses(set())) as sc:
        r = sc.design(s0)
    assert r.success and all(isinstance(a, S.Placement) for a in r.actions)


def test_bench_motion_smoke(tmp_path):
    """`cell bench search --low-level motion`: the planner is asked, the table says so. In a
    process of its own: OMPL seeds its RNG once per process, and planning here would change
    the RRT paths of every later test in this one (noticed once, kept as a guard)."""
    import subprocess
    import sys
    md = tmp_path / "s.md"
    r = subprocess.run([sys.executable, "-m", "cell.cli", "bench", "search", "--low-level", "motion", "--episodes", "1",
                        "--ks", "1", "--ceiling-episodes", "0", "--horizon", "2", "--jobs", "1", "--md", str(md),
                        "--png", "", "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    text = md.read_text()
    assert "motion low level" in text and "bench:search:motion:start" in text and "Plan checks per bridge" in text


def test_a_block_the_cell_refused_is_not_asked_again_from_that_scene(model):
    """The cell's planner refused the search's next move (it plans from the arm's real joints):
    from the same scene the search designs afresh without moving that block, and from the next
    scene the block is free again."""
    s0 = headline_state(11)
    with S.Search(model, k=4, budget_s=None, workers=0, seed=0, horizon=H, scripted=True) as srch:
        a, _ = srch.step(s0, 0)
        first = S.as_placement(a)
        assert first is not None
        b, info = srch.step(s0, 1, refused={first.index})
        assert info["replanned"]
        pl = S.as_placement(b)
        assert pl is None or pl.index != first.index
        assert srch.was_simulated(s0, b)
        mid = s0.copy()
        mid[-1] = 0.61                                        # the scene changed: nothing refused
        c, _ = srch.step(mid, 2)
        assert S.as_placement(c) is not None and S.as_placement(c).index == first.index
