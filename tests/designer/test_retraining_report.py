"""The retraining table pairs before and after task by task and names each row's command."""
import json

from cell.bench.retraining_report import main


def _report(path, built, designer="policy", policy="policies/p", config="cells/short-piers.toml"):
    n = len(built)
    rate = sum(built) / n
    path.write_text(json.dumps(dict(
        success_rate=rate, ci95=[max(0.0, rate - 0.1), min(1.0, rate + 0.1)], episodes=n, designer=designer,
        policy=policy, config=config, low_level="clearance", seed=11, blocks=[7], gap=[0.4, 0.6],
        outcomes=[[7, b, 0.4 + 0.01 * i] for i, b in enumerate(built)])))
    return str(path)


def test_the_table_pairs_before_and_after_and_gives_each_rows_command(tmp_path, capsys):
    before = _report(tmp_path / "b.json", [1, 0, 0, 0, 1, 0])
    after = _report(tmp_path / "a.json", [1, 1, 1, 0, 0, 1], policy="policies/short-piers")
    scripted = _report(tmp_path / "s.json", [0] * 6, designer="scripted", policy=None)
    assert main(["--own", before, after, scripted, "--headline", before, after, scripted]) == 0
    out = capsys.readouterr().out
    assert "| after (retrained, open loop) | 4/6 | 0.667 |" in out
    assert "only before 1, only after 3, neither 1" in out
    assert "`cell eval --designer scripted --config cells/short-piers.toml --low-level clearance --episodes 6 " \
           "--seed 11`" in out


def test_reports_of_different_tasks_are_refused_in_one_line(tmp_path, capsys):
    before = _report(tmp_path / "b.json", [1, 0, 0])
    other = _report(tmp_path / "o.json", [1, 0, 0, 1])
    assert main(["--own", before, other, before, "--headline", before, before, before]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("retraining_report: ") and "\n" not in err
