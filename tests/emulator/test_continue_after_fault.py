"""The whole real path continued after a fault: the emulated controller raises C31 (collision) half
a second after the second release (the gripper's first opening, before the first pick, is the
first), the build stops with exit 3, `cell arm clear --yes` clears the code, and `cell build
--continue RECORDING` finishes the bridge without moving the block placed before the fault
(cell/bench/continue_after_fault.py, on a three-move task, at half speed: the real arm's 3 mm
tracking bound holds at full speed on a quiet machine only)."""
import json

import pytest


@pytest.mark.slow
def test_a_build_continued_after_an_injected_fault_finishes_without_moving_the_placed_block(
        tmp_path, bench_script, capsys):
    from cell.emulator.server import free_loopback
    bench = bench_script("continue_after_fault")
    rc = bench.main(["--blocks", "0.2,0.3,0.3", "--gap", "0.42", "--fault", "C31@0.5/release2",
                     "--host", free_loopback(), "--speed", "0.5", "--out", str(tmp_path), "--json"])
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["first_exit"] == 3 and row["clear_exit"] == 0, row
    assert row["placed_before"], row                       # the fault came after a placement
    assert row["continued_exit"] == 0 and row["names_first"], row
    assert row["moved_after"] and not row["moved_a_placed_block"], row
    assert row["verdict"] and row["agree"] and row["all_perception"], row
    assert rc == 0
