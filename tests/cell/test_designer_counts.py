"""The recording names which designer gave each instruction; the build's summary and `cell
replay` count them."""
import subprocess
import sys

from cell.core.scene import make_scene
from cell.runtime.build import BuildOptions, run_build
from cell.runtime.replay import designer_of, read_recording, summary


def test_each_source_names_its_designer():
    assert designer_of("search-k16+scripted (scripted)") == "scripted plan"
    assert designer_of("search-k16+scripted (anchor)") == "policy rollout"
    assert designer_of("search-k16 (search (anchor failed too))") == "policy search"
    assert designer_of("scripted") == "scripted" and designer_of("policy") == "policy"
    assert designer_of("cover") == "cover"


def test_the_summary_and_the_replay_count_the_moves_by_designer(tmp_path):
    out = tmp_path / "b.mcap"
    r = run_build(make_scene([0.2, 0.25, 0.25], gap=0.4),
                  BuildOptions("", designer="scripted", low_level="teleport", scan="ground_truth", search=1,
                               display=None, out=str(out)))
    assert r.verified and f"(moves by designer: scripted {r.report.moves})" in r.summary()
    assert summary(read_recording(out))["designers"] == {"scripted": r.report.moves}
    p = subprocess.run([sys.executable, "-m", "cell.cli", "replay", str(out), "--limit", "0"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0 and f"instructions by designer: scripted {r.report.moves}" in p.stdout
