"""`cell doctor`: one line per check; exit 0 against the emulator, 1 with no arm, no camera or a
broken config (the failing check's one line says what to do), 2 for a malformed flag."""
import pytest

from cell.cli import main
from cell.emulator.testing import emulator  # noqa: F401  (fixture)


def lines(out: str) -> dict:
    rows = {}
    for ln in out.strip().splitlines()[:-1]:
        status, name, text = ln.split(None, 2)
        rows[name] = (status, text)
    return rows


def test_against_the_emulator_every_check_passes(emulator, capsys):   # noqa: F811
    emu = emulator()
    assert main(["doctor", "--ip", emu.host]) == 0
    out = capsys.readouterr().out
    rows = lines(out)
    assert set(rows) == {"config", "arm", "camera", "hand-eye", "bus", "policy", "disk"}
    assert rows["arm"][0] in ("ok", "warn") and emu.host in rows["arm"][1] and "firmware" in rows["arm"][1]
    assert rows["camera"][0] == "ok" and "emulator" in rows["camera"][1] and "n/a" in rows["camera"][1]
    assert "7 of 7 checks pass" in out.splitlines()[-1]
    # it only read the arm: nothing was enabled or streamed
    assert not emu.recording.servo


def test_no_arm_and_no_camera_fail_one_line_each(capsys):
    from cell.emulator.server import free_loopback
    host = free_loopback()                            # nothing listens there
    assert main(["doctor", "--ip", host, "--camera", "realsense:000000000000"]) == 1
    out = capsys.readouterr().out
    rows = lines(out)
    assert rows["arm"][0] == "FAIL" and "no xArm controller answers" in rows["arm"][1]
    assert rows["camera"][0] == "FAIL" and "000000000000" in rows["camera"][1]
    assert rows["hand-eye"][0] == "FAIL" and "cell calibrate" in rows["hand-eye"][1]
    assert rows["policy"][0] == "ok"
    assert out.splitlines()[-1].endswith("failed: arm, camera, hand-eye")


def test_a_config_that_does_not_load_is_a_failed_check(tmp_path, capsys):
    bad = tmp_path / "cell.toml"
    bad.write_text('[arm]\nspeed = "fast"\n')
    assert main(["doctor", "--config", str(bad)]) == 1
    rows = lines(capsys.readouterr().out)
    assert rows["config"][0] == "FAIL" and "arm.speed" in rows["config"][1]


@pytest.mark.parametrize("argv", [["--ip", "300.1.2.3"], ["--camera", "webcam"]])
def test_a_malformed_flag_is_exit_2(argv, capsys):
    assert main(["doctor", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cell: error:")
