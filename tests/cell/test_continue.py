"""`cell build --continue RECORDING`: after a fault and an operator's clear, the build goes on
from the table as it stands; the blocks already placed stay where they are; the new recording
names the one it continues; a table that is not the recording's is exit 2, saying what differs."""
import subprocess
import sys

import pytest

from cell.core.messages import Instruction
from cell.core.scene import Scene, make_scene
from cell.runtime.continuation import check_matches, read_continuation
from cell.runtime.replay import read_recording


def cell(*args, timeout=900):
    p = subprocess.run([sys.executable, "-m", "cell.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def test_continue_a_stopped_build_finishes_without_moving_the_placed_blocks(tmp_path):
    """A twin build stopped by the operator after two placements (--step), continued: the
    blocks in place are never moved again and the bridge is built; the recording names the first."""
    from cell.core.paths import DEFAULT_POLICY
    from cell.core.tasks import TaskConfig, task_from_seed
    from cell.runtime.build import BuildOptions, run_build
    answers = iter(["yes", "yes", "stop"])
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    scene = task_from_seed(1, TaskConfig(n_choices=(5,), gap_range=(0.3, 0.4)))
    r = run_build(scene, BuildOptions(policy=str(DEFAULT_POLICY), designer="search", search=4, scan="ground_truth",
                                      approve=lambda *a: next(answers), out=str(first), display=None))
    assert r.report.stopped and r.report.moves == 2
    c = read_continuation(str(first))
    r2 = run_build(c.last, BuildOptions(policy=c.policy, designer="search", search=4, scan="ground_truth",
                                        continues=c, out=str(second), display=None))
    assert c.placed and len(c.placed) == 2
    rec = read_recording(second)
    assert rec.run["continues"] == str(first)
    moved = {m.msg.block_id for m in rec.of(Instruction) if not m.msg.done}
    assert moved and not moved & set(c.placed)
    assert r2.verified


def test_a_table_that_is_not_the_recordings_is_named():
    rec = make_scene([0.2, 0.25, 0.3], gap=0.3)
    seen = Scene.from_dict(rec.to_dict())
    check_matches(rec, seen)                                       # the same: no complaint
    seen.blocks[1].pos = (seen.blocks[1].pos[0], seen.blocks[1].pos[1] + 0.05, seen.blocks[1].pos[2])
    seen.blocks[2].length = 0.35
    with pytest.raises(Exception) as e:
        check_matches(rec, seen)
    msg = str(e.value)
    assert "block 1 is 50 mm from where the recording last saw it" in msg and "block 2 is 0.350 m long" in msg


def test_continue_refuses_a_file_that_is_no_build_recording(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap")
    rc, _, err = cell("build", "--twin", "--continue", bad)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "--continue" in err
    rc, _, err = cell("build", "--twin", "--continue", tmp_path / "missing.mcap")
    assert rc == 2 and "no such recording" in err


def test_the_twin_starts_with_the_block_of_a_move_under_way_at_its_target():
    """Stopped after the last scan with a move begun: the gate's twin must hold that block where
    the arm may have left it (a dry run of the first scan's motion against a twin with the block
    back in its slot passed the arm through it); a move never begun leaves the scene as scanned."""
    from cell.runtime.continuation import Continuation
    last = make_scene([0.2, 0.25, 0.3], gap=0.3)
    ins = Instruction(block_id=last.blocks[1].id, index=1, y=0.52, z=0.226, theta=0.0, step=2, source="search")
    begun = Continuation("r.mcap", last, last, pending=ins, executed=True).start
    assert begun.blocks[1].pos[1:] == (0.52, 0.226) and begun.blocks[0].pos == last.blocks[0].pos
    assert Continuation("r.mcap", last, last, pending=ins, executed=False).start is last
    assert Continuation("r.mcap", last, last).start is last
