"""The verbs end to end: scan --twin, calibrate --twin, bench perception."""
import json
import tomllib

from cell.cli import main


def test_scan_twin_json(capsys):
    assert main(["scan", "--twin", "--seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["scene"]["source"] == "perception"
    assert all(b["centre_mm"] < 3 and b["length_mm"] < 3 for b in out["report"]["blocks"])


def test_scan_needs_a_source(capsys):
    assert main(["scan"]) == 2
    assert "--twin" in capsys.readouterr().err


def test_scan_threshold_fails_low_confidence(capsys):
    assert main(["scan", "--twin", "--seed", "3", "--direct", "--threshold", "0.999"]) == 3
    assert "below confidence" in capsys.readouterr().err


def test_calibrate_twin_writes_config(tmp_path, capsys):
    cfg = tmp_path / "cell.toml"
    assert main(["calibrate", "--twin", "--views", "8", "--config", str(cfg), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["error_vs_truth_mm"] < 5
    he = tomllib.loads(cfg.read_text())["camera"]["hand_eye"]
    assert len(he["translation_m"]) == 3 and he["views"] == out["views"]


def test_bench_perception_last_line_is_json(capsys):
    assert main(["bench", "perception", "--scenes", "1", "--frames", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["bench"] == "perception" and out["detection_rate"] == 1.0 and not out["failures"]
