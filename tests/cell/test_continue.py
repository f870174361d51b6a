"""`cell build --continue RECORDING`: after a fault and an operator's clear, the build goes on
from the table as it stands; the blocks already placed stay where they are; the new recording
names the one it continues; a table that is not the recording's is exit 2, saying what differs."""
import subprocess
import sys

import numpy as np
import pytest

from cell.core.messages import Instruction
from cell.core.scene import Scene, make_scene
from cell.emulator.testing import emulator  # noqa: F401  (fixture)
from cell.runtime.continuation import check_matches, read_continuation
from cell.runtime.replay import read_recording


def cell(*args, timeout=900):
    p = subprocess.run([sys.executable, "-m", "cell.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout)
    return p.returncode, p.stdout, p.stderr


@pytest.mark.slow
def test_continue_after_an_injected_fault_finishes_without_moving_the_placed_blocks(tmp_path, emulator):  # noqa: F811
    from cell.emulator.faults import parse_fault
    emu = emulator(scene=make_scene([0.2, 0.2, 0.2], gap=0.3), faults=[parse_fault("C31@1.5/release1")])
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    rc, _, err = cell("build", "--arm", "xarm", "--ip", emu.host, "--yes", "--blocks", "0.2,0.2,0.2", "--gap", 0.3,
                      "--designer", "scripted", "--speed", 1.0, "--out", first, "--png", tmp_path / "a.png")
    assert rc == 3 and "C31" in err, err
    c = read_continuation(str(first))
    assert c.pending is not None                         # stopped during a pick-and-place, after its release
    after_fault = emu.controller.block_poses()           # the emulated world as the fault left it
    start = make_scene([0.2, 0.2, 0.2], gap=0.3)
    placed = [b.id for b in start.blocks if np.linalg.norm(np.subtract(after_fault[b.id], b.pos)) > 0.01]
    assert placed == [c.pending.block_id]
    rc, _, err = cell("arm", "clear", "--ip", emu.host, "--yes")
    assert rc == 0, err
    rc, out, err = cell("build", "--arm", "xarm", "--ip", emu.host, "--yes", "--continue", first, "--speed", 1.0,
                        "--out", second, "--png", tmp_path / "b.png")
    assert rc == 0 and "bridge built and verified" in out, out + err
    rec = read_recording(second)
    assert rec.run["continues"] == str(first)
    moved = {r.msg.block_id for r in rec.of(Instruction) if not r.msg.done}
    assert moved and not moved & set(placed)
    notes = [r.msg.text for r in rec.messages if getattr(r.msg, "text", "").startswith("continuing")]
    assert notes and f"block(s) {placed[0]} in place stay" in notes[0]
    end = emu.controller.block_poses()                   # the emulated world agrees: they did not move
    for i in placed:
        assert np.linalg.norm(np.subtract(end[i], after_fault[i])) < 0.005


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
