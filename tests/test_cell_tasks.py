"""A cell's own tasks: the [tasks] table of a cell config, drawn by `cell task`, `cell build`,
`cell eval` and `cell train` with --config; bad tables refused with one line."""
import json
from pathlib import Path

import pytest
from test_cli import assert_usage_error, cell

from cell.core.config import config_from_dict
from cell.core.errors import UsageError
from cell.core.tasks import task_config_of, task_from_seed

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "cells" / "short-piers.toml"


def test_the_shipped_cell_draws_its_own_blocks_and_gaps():
    from cell.core.config import load_config
    cfg = task_config_of(load_config(SHORT).tasks)
    for seed in range(20):
        s = task_from_seed(seed, cfg)
        lengths = [b.length for b in s.blocks]
        assert len(lengths) == 7 and lengths[:3] == [0.19] * 3
        assert all(0.10 <= x <= 0.18 for x in lengths[3:5]) and all(0.22 <= x <= 0.25 for x in lengths[5:])
        assert 0.40 <= s.gap <= 0.60


def test_no_table_is_the_papers_tasks():
    assert task_config_of(config_from_dict({}).tasks) is None


@pytest.mark.parametrize("tasks, words", [
    ({"lengths": [0.2] * 8, "gap": [0.4, 0.5]}, ("tasks.lengths", "8 blocks", "7 slots")),
    ({"lengths": [0.2, [0.3, 0.1]], "gap": [0.4, 0.5]}, ("tasks.lengths[1]",)),
    ({"lengths": [0.2, "long"], "gap": [0.4, 0.5]}, ("tasks.lengths[1]",)),
    ({"lengths": [0.2, 0.2], "gap": [0.5]}, ("tasks.gap",)),
    ({"lengths": [0.2, 0.2], "gap": [0.6, 0.5]}, ("tasks.gap",)),
    ({"lengths": [0.2, 0.2]}, ("lengths and gap together",)),
    ({"lengths": [0.2], "gap": [0.4, 0.5], "shift": 1.0}, ("tasks.shift",)),
])
def test_a_bad_tasks_table_is_named(tasks, words):
    with pytest.raises(UsageError) as e:
        config_from_dict({"tasks": tasks})
    for w in words:
        assert w in str(e.value)


def test_cell_task_draws_from_the_config_and_refuses_too_many_blocks(tmp_path):
    rc, out, err = cell("task", "--config", SHORT, "--seed", 4, "--json", "--png", tmp_path / "t.png")
    assert rc == 0, err
    scene = json.loads(out)
    assert len(scene["blocks"]) == 7
    bad = tmp_path / "eight.toml"
    bad.write_text("[tasks]\nlengths = [0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]\ngap = [0.4, 0.5]\n")
    assert_usage_error(*cell("task", "--config", bad, "--png", tmp_path / "t.png"), "8 blocks", "7 slots")


def test_cell_eval_reads_the_scripted_designer_on_the_cells_tasks(tmp_path):
    rc, out, err = cell("eval", "--designer", "scripted", "--config", SHORT, "--low-level", "clearance",
                        "--episodes", 3, "--seed", 1, "--json", timeout=600)
    assert rc == 0, err
    r = json.loads(out.strip().splitlines()[-1])
    assert r["designer"] == "scripted" and r["policy"] is None and r["episodes"] == 3
    assert r["gap"] == [0.40, 0.60] and r["config"] == str(SHORT)


def test_train_and_eval_refuse_a_config_without_tasks(tmp_path):
    plain = tmp_path / "plain.toml"
    plain.write_text('cell_id = "cellA"\n')
    assert_usage_error(*cell("eval", "--designer", "scripted", "--config", plain), "no [tasks] table")
    assert_usage_error(*cell("train", "--config", plain, "--steps", 30, "--run", "x"), "no [tasks] table")


def test_train_takes_the_cells_blocks_and_gap():
    import argparse

    from cell.cli import train
    p = argparse.ArgumentParser()
    train.add_args(p)
    cfg = train._config_from_args(p.parse_args(["--config", str(SHORT)]))
    assert cfg.n_choices == (7,) and tuple(cfg.gap_range) == (0.40, 0.60)
    assert cfg.task_lengths[0] == 0.19 and list(cfg.task_lengths[6]) == [0.22, 0.25]
    assert cfg.cell_config == str(SHORT)


def test_a_headline_share_mixes_headline_tasks_into_the_cells_and_zero_changes_no_draw():
    import dataclasses

    from cell.core.config import load_config
    cfg = task_config_of(load_config(SHORT).tasks)
    mixed = dataclasses.replace(cfg, headline=0.5)
    kinds = []
    for seed in range(40):
        s = task_from_seed(seed, mixed)
        lengths = [b.length for b in s.blocks]
        headline = 0.55 <= s.gap <= 0.75 and lengths[:3] == [0.2] * 3
        assert headline or (lengths[:3] == [0.19] * 3 and 0.40 <= s.gap <= 0.60)
        kinds.append(headline)
    assert 10 <= sum(kinds) <= 30                   # about half of 40
    # a share of 0 draws exactly the cell's tasks, seed for seed
    zero = dataclasses.replace(cfg, headline=0.0)
    assert all(task_from_seed(s, zero).to_dict() == task_from_seed(s, cfg).to_dict() for s in range(10))


def test_train_takes_a_headline_share_with_a_config_only():
    import argparse

    from cell.cli import train
    p = argparse.ArgumentParser()
    train.add_args(p)
    cfg = train._config_from_args(p.parse_args(["--config", str(SHORT), "--headline-share", "0.3"]))
    assert cfg.headline_share == 0.3
    assert_usage_error(*cell("train", "--headline-share", "0.3", "--steps", 30, "--run", "x"), "--headline-share",
                       "--config")
    assert_usage_error(*cell("train", "--config", SHORT, "--headline-share", "1.5", "--steps", 30, "--run", "x"),
                       "--headline-share", "[0, 1]")


def test_the_headline_share_mixes_training_tasks_and_leaves_the_in_run_evaluation_on_the_cells():
    import argparse
    from types import SimpleNamespace

    from cell.cli import train
    from cell.trainer.ppg import Trainer
    p = argparse.ArgumentParser()
    train.add_args(p)
    cfg = train._config_from_args(p.parse_args(["--config", str(SHORT), "--headline-share", "0.7"]))
    me = SimpleNamespace(cfg=cfg, recorded=None, hard_ratio={7: 0.01})
    assert Trainer._task_cfg(me).headline == 0.7
    ev = Trainer._eval_cfg(me, 7)
    assert ev.headline == 0.0 and ev.lengths and tuple(ev.gap_range) == (0.40, 0.60)
