"""The PPG trainer: resume reproduces the next iteration exactly; policy folders are checked."""
import json

import numpy as np
import pytest
import torch

from cell.cli import main
from cell.designer.mdp import DesignEnv
from cell.designer.policy import ActorCritic, PolicyConfig
from cell.designer.policy_file import CARD, WEIGHTS, PolicyError, load_policy, save_policy, spec_hash
from cell.designer.spec import N_BINS
from cell.trainer.ppg import TrainConfig, Trainer


def tiny(seed=0, **kw):
    return TrainConfig(n_envs=4, n_workers=2, steps_per_iter=30, minibatch=60, epochs=2, aux_epochs=2,
                       eval_every=0, seed=seed, **kw)


def _params(model):
    return torch.cat([p.detach().flatten() for p in model.parameters()])


def test_resume_reproduces_the_next_iteration(tmp_path):
    a = Trainer(tiny(), tmp_path / "a")
    a.open_envs()
    try:
        a.iteration()
        a.save_checkpoint(tmp_path / "ck")
        stats_a = a.iteration()
        after_a = _params(a.model)
    finally:
        a.close()
    b = Trainer(tiny(), tmp_path / "b")
    b.open_envs()
    try:
        b.load_checkpoint(tmp_path / "ck")
        assert b.iter == 1 and b.env_steps == 120
        stats_b = b.iteration()
        after_b = _params(b.model)
    finally:
        b.close()
    assert stats_a["policy_loss"] == pytest.approx(stats_b["policy_loss"], abs=1e-6)
    assert stats_a["value_loss"] == pytest.approx(stats_b["value_loss"], abs=1e-6)
    assert torch.allclose(after_a, after_b, atol=1e-6)
    assert stats_a["pmr_size"] == stats_b["pmr_size"]


def test_pmr_restarts_and_time_limit_bootstrap(tmp_path):
    t = Trainer(tiny(pmr="td"), tmp_path)
    t.open_envs()
    try:
        t.iteration()
        assert len(t.store) > 0
        assert sum(len(f) for f in t.fifo) > 0           # states dispatched for restarts
        roll = t.rollout()
        assert roll["done"][-1].all() and not roll["done"][:-1].any()   # 30 steps, one episode
        assert 0.0 < roll["restart_fraction"] <= 1.0
    finally:
        t.close()


def test_priorities_are_recomputed_once_per_pmr_recompute_every_transitions(tmp_path):
    """Between full recomputes each iteration restarts from the next states of the order
    fixed at the last recompute, as the reference does within one 65,536-step iteration."""
    t = Trainer(tiny(pmr="td", pmr_top_fraction=0.5, pmr_recompute_every=360), tmp_path)  # 3 iterations
    calls = []
    real = t.store.recompute
    t.store.recompute = lambda *a, **kw: (calls.append(t.iter), real(*a, **kw))[1]
    t.open_envs()
    try:
        flags, sent, queued = [], [], []
        for _ in range(4):
            queued.append([s.copy() for s in t.dispatch_queue])
            flags.append(t.iteration()["pmr_recomputed"])
            sent.append([s for f in t.fifo for s in f])
    finally:
        t.close()
    assert flags == [1, 0, 0, 1] and calls == [0, 3]
    k = len(sent[0])
    assert k == 4 and len(queued[1]) == 2 * k                 # ranked for three iterations
    for i in (1, 2):                                          # sent in the ranked order
        assert all(np.array_equal(a, b) for a, b in zip(sorted(sent[i], key=lambda s: s.tobytes()),
                                                       sorted(queued[i][:k], key=lambda s: s.tobytes())))
    assert len(t.dispatch_queue) == 2 * k                     # ranked afresh at the 4th


def test_policy_folder_round_trip_and_refusals(tmp_path, capsys):
    m = ActorCritic()
    save_policy(tmp_path / "p", m, dict(name="p"))
    m2, card = load_policy(tmp_path / "p")
    obs = torch.zeros(1, 9, 17)
    obs[0, 7:, 16] = 1
    obs[0, 0, :3] = 0.5
    assert torch.allclose(m.value(obs), m2.value(obs))
    # a card made for another observation spec
    card = json.loads((tmp_path / "p" / CARD).read_text())
    card["spec_hash"] = "0000"
    (tmp_path / "p" / CARD).write_text(json.dumps(card))
    with pytest.raises(PolicyError, match="spec"):
        load_policy(tmp_path / "p")
    # corrupt weights through the CLI: one line, exit 2
    save_policy(tmp_path / "q", m, dict(name="q"))
    (tmp_path / "q" / WEIGHTS).write_bytes(b"not a safetensors file")
    assert main(["design", "--policy", str(tmp_path / "q")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "corrupt" in err[0] and "Traceback" not in err[0]
    assert main(["eval", "--policy", str(tmp_path / "missing")]) == 2


def _save_paper_grid_policy(folder, seed=0):
    """A policy on the paper's 64 bins, its card saying so, as sessions before 11 saved them."""
    from cell.designer.policy_file import spec
    torch.manual_seed(seed)
    m = ActorCritic(PolicyConfig(n_bins=64))
    with torch.no_grad():                                  # peaked pose heads, as a trained policy
        for h in m.pose_heads:
            h.weight.normal_(0, 1.0)
            h.bias.normal_(0, 2.0)
    save_policy(folder, m, dict(name="paper-grid"))
    card = json.loads((folder / CARD).read_text())
    card["spec"] = spec()
    card["spec"]["action"]["bins"] = 64
    card["spec_hash"] = spec_hash(card["spec"])
    (folder / CARD).write_text(json.dumps(card))
    return m.eval()


def test_a_paper_grid_policy_loads_on_the_finer_grid_and_acts_as_before(tmp_path):
    """The paper's bin j is our bin 2j: widened with "mask" the policy puts exactly its old
    probabilities on the even bins and none in between; with "interp" (fine-tuning's start) its
    argmax is unchanged and the in-between bins get mass."""
    old = _save_paper_grid_policy(tmp_path / "p")
    masked, card = load_policy(tmp_path / "p")
    interp, _ = load_policy(tmp_path / "p", widen="interp")
    assert card["widened_from_bins"] == 64 and masked.cfg.n_bins == N_BINS == 127
    env = DesignEnv(seed=4)
    obs, o = [], env.reset()
    for _ in range(12):
        obs.append(o)
        a, _, _ = old.act(torch.as_tensor(o[None]), generator=torch.Generator().manual_seed(len(obs)))
        o = env.step(tuple(int(x) for x in a[0]))[0]
    env.world.close()
    obs = torch.as_tensor(np.stack(obs))
    p_old, p_new = old.dist(obs).pose_logp.exp(), masked.dist(obs).pose_logp.exp()
    torch.testing.assert_close(p_new[..., 0::2], p_old)
    assert p_new[..., 1::2].max() == 0.0
    a_old, lp_old, v_old = old.act(obs, deterministic=True)
    for m in (masked, interp):
        a_new, lp_new, v_new = m.act(obs, deterministic=True)
        assert torch.equal(a_new[:, 0], a_old[:, 0]) and torch.equal(a_new[:, 1:], 2 * a_old[:, 1:])
        torch.testing.assert_close(v_new, v_old)
    torch.testing.assert_close(masked.act(obs, deterministic=True)[1], lp_old)
    assert interp.dist(obs).pose_logp.exp()[..., 1::2].min() > 0.0
    # a card whose architecture does not match its grid, or a grid that does not nest, is refused
    for bins, arch in ((64, 127), (50, 50)):
        card = json.loads((tmp_path / "p" / CARD).read_text())
        card["spec"]["action"]["bins"], card["architecture"]["n_bins"] = bins, arch
        card["spec_hash"] = spec_hash(card["spec"])
        (tmp_path / "p" / CARD).write_text(json.dumps(card))
        with pytest.raises(PolicyError, match="spec"):
            load_policy(tmp_path / "p")


def test_ray_backend_runs_rollouts(tmp_path):
    pytest.importorskip("ray")
    t = Trainer(tiny(), tmp_path)
    t.open_envs("ray")
    try:
        stats = t.iteration()
        assert np.isfinite(stats["policy_loss"]) and t.env_steps == 120
    finally:
        t.close()
        import ray
        ray.shutdown()


def test_checkpoint_env_rng_states_are_checked_before_use():
    """A checkpoint written by an interrupt inside a rollout held worker replies, not RNG states."""
    from cell.trainer.ppg import _rng_states_ok
    good = [(np.random.default_rng(k).bit_generator.state, np.random.default_rng([k, 1]).bit_generator.state)
            for k in range(3)]
    assert _rng_states_ok(good, 3)
    assert not _rng_states_ok(good, 4)
    assert not _rng_states_ok([(np.zeros((9, 17)), 0.0, False, {}, None)] * 3, 3)
    assert not _rng_states_ok(None, 3)


def test_first_signal_stops_at_the_iteration_boundary_second_aborts():
    import signal

    from cell.cli.train import _StopFlag
    flag = _StopFlag()
    try:
        signal.raise_signal(signal.SIGTERM)
        assert flag.set                                  # no exception: the loop ends by itself
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    finally:
        flag.restore()
    assert signal.getsignal(signal.SIGINT) is not flag._handle


def test_scalar_columns_that_appear_later_reach_the_csv(tmp_path):
    """Evaluations arrive every eval_every iterations; their columns must not be dropped."""
    import csv

    from cell.trainer.ppg import ScalarLog
    log = ScalarLog(tmp_path)
    log.write({"iteration": 1, "env_steps": 10, "success_3": 0.5})
    log.write({"iteration": 2, "env_steps": 20, "success_3": 0.25, "eval_hard_3": 0.75})
    log.write({"iteration": 3, "env_steps": 30, "success_3": 1.0})
    rows = list(csv.DictReader(open(tmp_path / "scalars.csv")))
    assert [r["eval_hard_3"] for r in rows] == ["", "0.75", ""]
    assert [r["success_3"] for r in rows] == ["0.5", "0.25", "1.0"]
    assert ScalarLog(tmp_path).keys[-1] == "eval_hard_3"          # a resumed run keeps the header


def test_resume_may_change_how_the_learner_runs_not_what_it_learns(tmp_path, capsys):
    run = tmp_path / "r"
    common = ["--steps", "120", "--quiet", "--eval-every", "0"]
    assert main(["train", "--run", str(run), "--envs", "4", "--workers", "2", "--steps-per-iter", "30",
                 "--minibatch", "60", "--pmr-recompute-every", "240", *common]) == 0
    first = json.loads((run / "config.json").read_text())
    assert first["threads"] == 0 and first["device"] == "cpu" and first["pmr_recompute_every"] == 240
    assert main(["train", "--resume", str(run), "--threads", "1", "--steps", "240", "--quiet"]) == 0
    second = json.loads((run / "config.json").read_text())
    assert second["threads"] == 1
    assert {k: v for k, v in second.items() if k not in ("threads", "total_steps")} == \
        {k: v for k, v in first.items() if k not in ("threads", "total_steps")}
    # the reward's departures from the paper may change on resume, and the config says so
    assert main(["train", "--resume", str(run), "--reach-penalty", "0.02", "--steps", "270", "--quiet"]) == 0
    third = json.loads((run / "config.json").read_text())
    assert third["reach_penalty"] == 0.02 and third["refusal_penalty"] == 0.0 and third["repair"] is True
    # so may the step size, and the optimisers take it (their saved state holds the old one)
    assert third["lr"] == 2.5e-4
    assert main(["train", "--resume", str(run), "--lr", "1e-4", "--steps", "270", "--quiet"]) == 0
    assert json.loads((run / "config.json").read_text())["lr"] == 1e-4
    t = Trainer(TrainConfig(**json.loads((run / "config.json").read_text())), tmp_path / "lr")
    t.load_checkpoint(run / "checkpoint")
    assert {g["lr"] for o in (t.opt_pi, t.opt_aux) for g in o.param_groups} == {1e-4}
    # a checkpoint written before target repair existed resumes as it trained: without it
    ck = run / "checkpoint" / "trainer.json"
    saved = json.loads(ck.read_text())
    del saved["cfg"]["repair"]
    ck.write_text(json.dumps(saved))
    assert main(["train", "--resume", str(run), "--steps", "300", "--quiet"]) == 0
    assert json.loads((run / "config.json").read_text())["repair"] is False
    # the training tasks' gap range may narrow on resume (the in-run evaluation stays the headline)
    assert main(["train", "--resume", str(run), "--gap-min", "0.70", "--gap-max", "0.75", "--steps", "300",
                 "--quiet"]) == 0
    cfg = TrainConfig(**json.loads((run / "config.json").read_text()))
    assert list(cfg.gap_range) == [0.70, 0.75]
    from cell.core.tasks import sample_task
    rng = np.random.default_rng(0)
    task_cfg = Trainer(cfg, tmp_path / "g")._task_cfg()
    gaps = [(lambda f: f[1] - f[0])(sample_task(rng, task_cfg).faces) for _ in range(20)]
    assert all(0.70 - 1e-9 <= g <= 0.75 + 1e-9 for g in gaps)
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--threads", "-1", "--quiet"]) == 2
    assert main(["train", "--run", str(tmp_path / "x"), "--device", "tpu", "--quiet"]) == 2
    assert main(["train", "--run", str(tmp_path / "y"), "--pmr-recompute-every", "-5", "--quiet"]) == 2
    assert main(["train", "--resume", str(run), "--reach-penalty", "-0.1", "--quiet"]) == 2
    assert main(["train", "--run", str(tmp_path / "z"), "--refusal-penalty", "nan", "--quiet"]) == 2
    assert main(["train", "--run", str(tmp_path / "w"), "--gap-min", "0.7", "--quiet"]) == 2
    assert main(["train", "--resume", str(run), "--lr", "0", "--quiet"]) == 2
    assert main(["train", "--resume", str(run), "--gap-min", "0.8", "--gap-max", "0.7", "--quiet"]) == 2
    # a run on the paper's 64 bins does not resume on our 127 (its export fine-tunes with --init)
    saved = json.loads(ck.read_text())
    saved["cfg"]["policy"]["n_bins"] = 64
    ck.write_text(json.dumps(saved))
    assert main(["train", "--resume", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 9 and all(line.startswith("cell: error: --") for line in err)
    assert "64 pose bins" in err[-1] and "--init" in err[-1]


def test_the_card_names_the_policy_a_run_started_from_through_every_resume(tmp_path, bench_script):
    start = tmp_path / "start"
    save_policy(start, ActorCritic(PolicyConfig()), dict(name="start", low_level="teleport"))
    run, export = tmp_path / "r", tmp_path / "e"
    common = ["--envs", "4", "--workers", "2", "--steps-per-iter", "30", "--minibatch", "60",
              "--blocks-choices", "3", "--eval-every", "1", "--eval-episodes", "1", "--quiet"]
    assert main(["train", "--run", str(run), "--init", str(start), "--export", str(export),
                 "--steps", "120", *common]) == 0
    assert json.loads((export / CARD).read_text())["parent"] == str(start)
    ck = run / "checkpoint" / "trainer.json"
    assert json.loads(ck.read_text())["cfg"]["init"] == str(start)
    # one iteration: the checkpoint holds the exported weights, and cell/bench/checkpoint_policy.py
    # turns it into the same policy
    checkpoint_policy = bench_script("checkpoint_policy").export
    card = checkpoint_policy(ck, tmp_path / "from-ck")
    assert card["training"]["iterations"] == 1 and card["training"]["run"] == "r" and card["parent"] == str(start)
    mine, _ = load_policy(tmp_path / "from-ck")
    exported, _ = load_policy(export)
    assert all(torch.equal(a, b) for a, b in zip(mine.state_dict().values(), exported.state_dict().values()))
    # a checkpoint from before the config kept it: the export's card still names it
    saved = json.loads(ck.read_text())
    del saved["cfg"]["init"]
    ck.write_text(json.dumps(saved))
    assert main(["train", "--resume", str(run), "--export", str(export), "--steps", "240", "--quiet"]) == 0
    assert json.loads((run / "config.json").read_text())["init"] == str(start)
    assert json.loads((export / CARD).read_text())["parent"] == str(start)


def test_training_on_a_cells_own_tasks_names_its_config_and_evaluates_on_them(tmp_path):
    from pathlib import Path
    short = str(Path(__file__).resolve().parents[2] / "cells" / "short-piers.toml")
    run, export = tmp_path / "r", tmp_path / "e"
    assert main(["train", "--run", str(run), "--export", str(export), "--config", short, "--steps", "60",
                 "--envs", "2", "--workers", "2", "--steps-per-iter", "30", "--minibatch", "60",
                 "--eval-every", "1", "--eval-episodes", "1", "--quiet"]) == 0
    card = json.loads((export / CARD).read_text())
    assert card["cell_config"] == short and card["training"]["config"]["n_choices"] == [7]
    assert "eval_hard_7" in card["evaluation"]["during_training"]
    assert short in card["evaluation"]["protocol"]
