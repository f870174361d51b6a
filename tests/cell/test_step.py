"""`cell build --step`: each planned move is shown with the twin's dry run of it and waits for
the operator. Skip: the designer is asked again with that block aside; stop: the build ends,
nothing more moves; every answer is in the recording. `--step --yes` is exit 2."""
import json

from cell.cli import main
from cell.core.paths import DEFAULT_POLICY
from cell.runtime.build import BuildOptions, run_build


def test_skip_yes_stop_with_scripted_answers(tmp_path):
    from cell.core.tasks import TaskConfig, task_from_seed
    answers, seen = iter(["skip", "yes", "stop"]), []

    def operator(step, ins, traj, dry_run):
        seen.append((step, ins.block_id, dry_run))
        return next(answers)
    out = tmp_path / "step.mcap"
    scene = task_from_seed(1, TaskConfig(n_choices=(5,), gap_range=(0.3, 0.4)))
    r = run_build(scene, BuildOptions(policy=str(DEFAULT_POLICY), designer="policy", search=1, scan="ground_truth",
                                      low_level="motion", approve=operator, out=str(out), display=None))
    rep = r.report
    assert [a for *_, a in rep.answers] == ["skip", "yes", "stop"]
    assert all(d == "ok" for *_, d in seen)                          # the twin played each one first
    assert seen[1][1] != seen[0][1]                                  # the skipped block was set aside
    assert rep.moves == 1 and rep.stopped and not rep.verified and rep.fault is None
    assert "stopped by the operator" in r.summary()
    from mcap.reader import make_reader
    with open(out, "rb") as f:
        logs = [json.loads(m.data)["body"]["text"] for _, ch, m in make_reader(f).iter_messages()
                if ch.topic.endswith("/log") and b'"operator"' in m.data]
    assert [t.split(":")[1].split()[0] for t in logs] == ["skip", "yes", "stop"]      # every answer recorded


def test_step_and_yes_together_are_exit_2(capsys):
    assert main(["build", "--twin", "--step", "--yes", "--seed", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--step and --yes" in err[0]


def test_the_console_prompt_reads_yes_skip_stop_and_eof_is_stop(capsys):
    from cell.cli.build import ask_operator
    from cell.core.messages import Instruction, TrajectoryMsg
    ins = Instruction(block_id=2, index=2, y=0.6, z=0.1, theta=1.5708, step=3, source="test")
    traj = TrajectoryMsg(t=[0.0, 1.5], q=[[0.0] * 7] * 2, rate=100.0, segments=[["fetch", 0, 1, ""]])
    said = iter(["maybe", "S"])
    assert ask_operator(3, ins, traj, "ok", input_fn=lambda _: next(said)) == "skip"
    assert ask_operator(3, ins, traj, "ok", input_fn=lambda _: "y") == "yes"

    def eof(_):
        raise EOFError
    assert ask_operator(3, ins, traj, "ok", input_fn=eof) == "stop"
    out = capsys.readouterr().out
    assert "step 3: block 2 -> y 0.600 z 0.100 theta 90 deg" in out and "answer y, s or t" in out
