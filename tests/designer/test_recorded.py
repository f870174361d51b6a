"""Offline retraining material: tasks and restart states read back from recordings."""
import numpy as np
import pytest

from cell.core.tasks import TaskConfig, task_from_seed
from cell.designer.policy import ActorCritic
from cell.designer.policy_file import save_policy
from cell.runtime.build import BuildOptions, run_build
from cell.runtime.replay import read_recording
from cell.sim_twin.world import FAST, World
from cell.trainer.recorded import as_task, load_recordings, read_run, restart_items


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    pol = d / "policy"
    save_policy(pol, ActorCritic(), dict(name="untrained"))
    cfg = TaskConfig(n_choices=(5,), gap_range=(0.4, 0.5))
    scenes = [task_from_seed(s, cfg) for s in (1, 2)]
    for k, sc in enumerate(scenes):     # an untrained designer: runs end without a bridge
        run_build(sc, BuildOptions(str(pol), low_level="teleport", out=str(d / f"run{k}.mcap"), display=None,
                                   max_steps=4, scan="ground_truth", search=1))
    (d / "corrupt.mcap").write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 10)
    return d, scenes


def test_tasks_from_recordings_reproduce_the_initial_scene(recordings):
    d, scenes = recordings
    got = load_recordings(d)
    assert [s for s, _ in got.skipped] == ["corrupt.mcap"]          # skipped with a reason, no crash
    assert len(got.tasks) == 2 and {f["file"] for f in got.files} == {"run0.mcap", "run1.mcap"}
    for k, (task, truth) in enumerate(zip(got.tasks, scenes)):
        recorded = read_recording(d / f"run{k}.mcap").initial_scene       # exactly what was recorded
        assert task.to_json() == recorded.validate().to_json()
        for a, b in zip(task.blocks, truth.blocks):                        # ... which is the twin's truth
            assert a.length == b.length and np.allclose(a.pos, b.pos, atol=1e-3)
        assert [c.pos for c in task.cliffs] == [tuple(c.pos) for c in truth.cliffs]
        t = as_task(task)
        assert t.lengths == truth.lengths and t.gap == pytest.approx(truth.gap, abs=1e-12)


def test_failure_state_restores_in_the_twin_to_the_recorded_poses(recordings):
    d, _ = recordings
    _, restarts = read_run(d / "run0.mcap")
    assert restarts, "a run that ended without a bridge gives restart states"
    scene = restarts[-1]
    states, obs, sky, gaps, ns = restart_items([scene])
    w = World(profile=FAST)
    w.rebuild()
    w.set_state(states[0])
    got = w.read_scene()
    for a, b in zip(got.blocks, scene.blocks):
        assert np.allclose(a.pos, b.pos, atol=1e-9) and np.allclose(a.quat, b.quat, atol=1e-9)
    assert gaps[0] == pytest.approx(scene.gap, abs=1e-6) and ns[0] == len(scene.blocks)


def test_old_schema_version_is_refused_by_name(tmp_path):
    from mcap.writer import Writer
    with open(tmp_path / "old.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("cell/cell0/scene", "json", 0)
        w.add_message(ch, 1, b'{"v": 0, "kind": "scene", "body": {}}', 1)
        w.finish()
    with pytest.raises(ValueError, match="'scene' v0"):
        read_run(tmp_path / "old.mcap")


@pytest.fixture(scope="module")
def cell_recordings(tmp_path_factory):
    """A scripted build on cells/short-piers.toml with perception in every scan (teleported
    placements: the scans are what is under test, not the motions)."""
    from pathlib import Path

    from cell.core.config import load_config
    from cell.core.tasks import task_config_of
    short = Path(__file__).resolve().parents[2] / "cells" / "short-piers.toml"
    d = tmp_path_factory.mktemp("cellrec")
    cfg = load_config(short)
    scene = task_from_seed(7, task_config_of(cfg.tasks))
    r = run_build(scene, BuildOptions("", designer="scripted", low_level="teleport", out=str(d / "run0.mcap"),
                                      display=None, max_steps=2, search=1, config=cfg, config_file=str(short)))
    assert r.report.fault is None, r.report.fault
    return d, cfg, scene


def test_a_recording_with_perception_scans_gives_the_perceived_scenes(cell_recordings):
    d, _, truth = cell_recordings
    rec = read_recording(d / "run0.mcap")
    from cell.core.messages import SceneMsg
    scans = [m.msg for m in rec.messages if isinstance(m.msg, SceneMsg) and m.msg.stage == "scan"]
    assert scans and all(s.source == "perception" for s in scans)
    task, _ = read_run(d / "run0.mcap")
    seen = scans[0].to_scene()
    assert task.to_json() == seen.validate().to_json()          # what the camera saw ...
    err = max(abs(a.pos[1] - b.pos[1]) + abs(a.length - b.length) for a, b in zip(task.blocks, truth.blocks))
    assert 0 < err < 0.01                                          # ... a few millimetres off the truth


def test_a_recording_of_another_cell_configuration_is_refused_with_one_line(cell_recordings):
    from cell.core.errors import UsageError
    d, cfg, _ = cell_recordings
    own = {"lengths": cfg.tasks.lengths, "gap": cfg.tasks.gap}
    assert len(load_recordings(d, tasks=own).tasks) == 1
    with pytest.raises(UsageError) as e:
        load_recordings(d, tasks={})
    assert "recorded on another cell configuration" in str(e.value) and "\n" not in str(e.value)


def test_a_perceived_scan_with_blocks_into_each_other_is_left_out_not_the_recording(recordings, monkeypatch):
    """Perception can put two blocks a few mm into each other: that scan is left out of the
    restarts, the recording's task stays; an invalid first scan leaves no task (the reason)."""
    from cell.core.messages import SceneMsg
    d, _ = recordings
    task, _ = read_run(d / "run0.mcap")
    real, calls = SceneMsg.to_scene, []

    def into_each_other(self, after=1):
        s = real(self)
        calls.append(1)
        if len(calls) > after:
            s.blocks[1].pos = s.blocks[0].pos
        return s

    monkeypatch.setattr(SceneMsg, "to_scene", into_each_other)
    task2, restarts2 = read_run(d / "run0.mcap")
    assert task2.to_json() == task.to_json()
    assert restarts2 and all(r.to_json() == task.to_json() for r in restarts2)   # the one valid scan
    calls.clear()
    monkeypatch.setattr(SceneMsg, "to_scene", lambda self: into_each_other(self, after=0))
    with pytest.raises(ValueError, match="a recorded scene is invalid: .*overlaps"):
        read_run(d / "run0.mcap")
