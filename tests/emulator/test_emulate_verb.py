"""`cell emulate xarm`: bad flags are usage errors (exit 2); a run ends with its summary."""
import json

import pytest

from cell.cli import main
from cell.emulator.testing import free_loopback


@pytest.mark.parametrize("argv", [
    ["emulate", "xarm", "--fault", "C99@1"], ["emulate", "xarm", "--fault", "31"],
    ["emulate", "xarm", "--drop-after", "-1"], ["emulate", "xarm", "--report-hz", "0"],
    ["emulate", "xarm", "--port", "70000"], ["emulate", "xarm", "--record", "x.txt"], ["emulate", "ur5"],
])
def test_bad_flags_exit_2(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("cell: error:") and err.count("\n") == 1


def test_runs_and_records(tmp_path, capsys):
    out = tmp_path / "emu.json"
    host = free_loopback()
    assert main(["emulate", "xarm", "--host", host, "--duration", "0.5", "--fault", "C31@1", "--record", str(out),
                 "--blocks", "0.2,0.2", "--gap", "0.3"]) == 0
    err = capsys.readouterr().err
    assert f"on {host}:502" in err and "faults: C31@1" in err and "0 violations, units rad" in err
    assert json.loads(out.read_text())["summary"]["units"] == "rad"
