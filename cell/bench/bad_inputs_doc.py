"""The bad-input table: every `cell` verb against inputs it must refuse before any work, with
exit 2 and one line on stderr. docs/bad-inputs.md is generated from it:

    .venv/bin/python -m cell.bench.bad_inputs_doc            # rewrite docs/bad-inputs.md
    .venv/bin/python -m cell.bench.bad_inputs_doc --check    # exit 1 if the doc is stale

tests/cell/test_bad_input_table.py runs the same table in-process and checks the committed doc.
Each case runs in a scratch folder holding the files of `make_fixtures` (paths in the table
are relative to it); the doc shows the line with that folder written as `.`.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from cell.core.paths import DOCS

DOC = DOCS / "bad-inputs.md"


@dataclass(frozen=True)
class Case:
    verb: str
    args: tuple          # after the verb, relative to the scratch folder
    what: str            # what is wrong, for the doc
    child: bool = False  # run in a child process (it opens a bus or installs signal handlers)
    gap: str = ""        # not refused yet: what happens today and where the fix belongs (not run)

    @property
    def argv(self) -> list:
        return [self.verb, *self.args]


def _c(verb, args: str, what: str, child: bool = False, gap: str = "") -> Case:
    return Case(verb, tuple(args.split()), what, child, gap)


TEXT = "bad-input table fixture\n"
NOT_TEXT = bytes(range(256)) * 4
VIEWS_NO_IMAGE = '{"intrinsics": {"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480}, ' \
                 '"views": [{"gripper": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}'

# (verb, arguments, what is wrong). Files: see make_fixtures (`a-file` is a file, so nothing
# can be written under it). Emulator cases name a port other than the SDK's 502.
CASES = [
    # -- build ------------------------------------------------------------------------------
    _c("build", "--frobnicate", "an unknown flag"),
    _c("build", "--seed abc", "a number that is not one"),
    _c("build", "--seed -1", "a negative seed"),
    _c("build", "--twin --step --yes", "approve each move and never ask, together"),
    _c("build", "--twin --live 70000", "a live port out of range"),
    _c("build", "--twin --continue missing.mcap", "a recording to continue that is not there"),
    _c("build", "--twin --continue text.txt", "a recording to continue that is not a recording"),
    _c("build", "--n 0", "blocks out of range"),
    _c("build", "--gap-min nan", "a NaN gap"),
    _c("build", "--blocks 0.2,0.2 --gap 1e400", "a gap of 1e400 (inf)"),
    _c("build", "--blocks 0.2,-0.1 --gap 0.3", "a negative length"),
    _c("build", "--blocks 0.1,0.12 --gap 0.5", "materials that cannot span the gap"),
    _c("build", "--scene not-text.bin", "a scene file that is not text"),
    _c("build", "--scene not-json.json", "a scene file that is not JSON"),
    _c("build", "--scene list.json", "a scene file that is not a scene"),
    _c("build", "--scene empty.json", "a scene file missing its keys"),
    _c("build", "--scene nothing.json", "a scene file that is not there"),
    _c("build", "--policy text.txt", "a policy that is a file, not a folder"),
    _c("build", "--policy empty-dir", "a policy folder without a card"),
    _c("build", "--policy card-not-json", "a policy card that is not JSON"),
    _c("build", "--policy pol-other-spec", "a policy made for another observation/action spec"),
    _c("build", "--policy pol-corrupt", "a policy whose weights are not safetensors"),
    _c("build", "--speed inf", "speed out of range"),
    _c("build", "--speed nan", "a NaN speed"),
    _c("build", "--search 0", "a search of 0 candidates"),
    _c("build", "--budget nan", "a NaN search budget"),
    _c("build", "--budget -1", "a negative search budget"),
    _c("build", "--out run.txt", "a recording that is not .mcap"),
    _c("build", "--out a-file/run.mcap", "a recording that cannot be written"),
    _c("build", "--png a-file/b.png", "a render that cannot be written"),
    _c("build", "--video a-file/b.mp4", "a video that cannot be written"),
    _c("build", "--arm xarm", "an arm without an address"),
    _c("build", "--arm xarm --ip not_an_address", "an arm address that is not an address"),
    _c("build", "--arm xarm --ip 300.1.2.3", "an arm address out of range"),
    _c("build", "--listen not-an-endpoint", "a bus endpoint that is not one"),
    _c("build", "--connect tcp/127.0.0.1:70000", "a bus port out of range"),
    _c("build", "--config nothing.toml", "a config file that is not there"),
    _c("build", "--config not-text.bin", "a config file that is not text"),
    _c("build", "--config bad-key.toml", "a config key with a bad value"),
    # -- design -----------------------------------------------------------------------------
    _c("design", "--frobnicate", "an unknown flag"),
    _c("design", "--seed -1", "a negative seed"),
    _c("design", "--search 0", "a search of 0 candidates"),
    _c("design", "--search 4 --budget nan", "a NaN search budget"),
    _c("design", "--scene not-json.json", "a scene file that is not JSON"),
    _c("design", "--scene list.json", "a scene file that is not a scene"),
    _c("design", "--policy nothing", "a policy folder that is not there"),
    _c("design", "--policy card-not-json", "a policy card that is not JSON"),
    _c("design", "--gap-min 0.7 --gap-max 0.5", "a gap range upside down"),
    # -- train ------------------------------------------------------------------------------
    _c("train", "--frobnicate", "an unknown flag"),
    _c("train", "--steps -5", "a negative step count"),
    _c("train", "--envs 0", "no envs"),
    _c("train", "--lr inf", "an infinite step size"),
    _c("train", "--mix 1.5", "a share out of range"),
    _c("train", "--blocks-choices 3,9", "blocks out of range"),
    _c("train", "--init nothing", "a starting policy that is not there"),
    _c("train", "--resume nothing", "a run that is not there"),
    _c("train", "--resume ck-not-json", "a checkpoint whose state is not JSON"),
    _c("train", "--resume ck-not-ours", "a checkpoint in no format this code reads"),
    _c("train", "--resume ck-no-keys", "a checkpoint missing its keys"),
    _c("train", "--steps nan", "a NaN step count"),
    _c("train", "--steps 1e400", "a step count of 1e400 (inf)"),
    _c("train", "--eval-every -1", "a negative evaluation period"),
    _c("train", "--checkpoint-every nan", "a NaN checkpoint period"),
    _c("train", "--release-force -1", "a negative release force"),
    _c("train", "--max-minutes nan", "a NaN time limit"),
    _c("train", "--export a-file/p", "an export folder that cannot be written"),
    _c("train", "--resume-point a-file/r", "a resume point that cannot be written"),
    _c("train", "--from-recordings no-scene", "recordings that hold no scene"),
    # -- imitate ----------------------------------------------------------------------------
    _c("imitate", "--init pol", "no --out"),
    _c("imitate", "--init pol --out out-pol --rounds 0", "no rounds"),
    _c("imitate", "--init pol --out out-pol --beta nan", "a NaN share"),
    _c("imitate", "--init pol --out out-pol --lr -1", "a negative step size"),
    _c("imitate", "--init pol --out out-pol --temperature inf", "an infinite temperature"),
    _c("imitate", "--init nothing --out out-pol", "a starting policy that is not there"),
    _c("imitate", "--init pol --out a-file/p", "an output folder that cannot be written"),
    _c("imitate", "--init pol --out pol", "the output folder is the starting one"),
    # -- eval -------------------------------------------------------------------------------
    _c("eval", "--frobnicate", "an unknown flag"),
    _c("eval", "--policy pol --episodes 0", "no episodes"),
    _c("eval", "--policy pol --envs 0", "no envs"),
    _c("eval", "--policy pol --seed -1", "a negative seed"),
    _c("eval", "--policy pol --blocks 9", "blocks out of range"),
    _c("eval", "--policy pol --gap-min 1e400", "a gap of 1e400 (inf)"),
    _c("eval", "--policy pol --search 4 --budget nan", "a NaN search budget"),
    _c("eval", "--policy pol --repair-cm nan,1", "a NaN repair radius"),
    _c("eval", "--policy pol --repair-cm 3", "a repair radius that is not SIDE,UP"),
    _c("eval", "--policy nothing", "a policy folder that is not there"),
    _c("eval", "--policy card-not-json", "a policy card that is not JSON"),
    _c("eval", "--policy pol --report a-file/r.json", "a report that cannot be written"),
    _c("eval", "--policy pol --png a-file/g.png", "a grid that cannot be written"),
    _c("eval", "--policy pol --tasks-from nothing", "a recordings folder that is not there"),
    _c("eval", "--policy pol --tasks-from no-scene", "recordings that hold no scene"),
    # -- plot -------------------------------------------------------------------------------
    _c("plot", "nothing", "a run that is not there"),
    _c("plot", "run-not-text", "scalars that are not text"),
    _c("plot", "run-no-steps", "scalars missing the env_steps column"),
    _c("plot", "run-not-numbers", "scalars that are not numbers"),
    _c("plot", "run-ok --out a-file/c.png", "a plot that cannot be written"),
    _c("plot", "run-ok --out c.txt", "a plot format that is not an image"),
    # -- replay -----------------------------------------------------------------------------
    _c("replay", "nothing.mcap", "a recording that is not there"),
    _c("replay", "not-text.bin", "a file that is not MCAP"),
    _c("replay", "text.txt", "a text file, not MCAP"),
    _c("replay", "empty-dir", "a folder, not a file"),
    _c("replay", "no-scene.mcap --twin", "a recording that holds no scene, re-driven"),
    _c("replay", "no-scene.mcap --limit -1", "a negative line limit"),
    # -- scan -------------------------------------------------------------------------------
    _c("scan", "", "no source"),
    _c("scan", "--twin --seed -1", "a negative seed"),
    _c("scan", "--twin --threshold nan", "a NaN threshold"),
    _c("scan", "--twin --threshold 2", "a threshold out of range"),
    _c("scan", "--views nothing.json", "a views file that is not there"),
    _c("scan", "--views not-text.bin", "a views file that is not text"),
    _c("scan", "--views empty.json", "a views file that is not a list"),
    _c("scan", "--views list.json", "views that are not views"),
    _c("scan", "--twin --record a-file/rec", "a recording folder that cannot be written"),
    _c("scan", "--views list.json --record rec", "--record without --twin"),
    # -- calibrate --------------------------------------------------------------------------
    _c("calibrate", "", "no source"),
    _c("calibrate", "--twin --views 2", "too few views"),
    _c("calibrate", "--twin --seed -1", "a negative seed"),
    _c("calibrate", "--data nothing.json", "a data file that is not there"),
    _c("calibrate", "--data not-text.bin", "a data file that is not text"),
    _c("calibrate", "--data list.json", "a data file that is not the format"),
    _c("calibrate", "--data empty.json", "a data file missing its keys"),
    _c("calibrate", "--data views-no-image.json", "a view missing its image"),
    _c("calibrate", "--twin --config a-file/c.toml", "a config that cannot be written"),
    _c("calibrate", "--twin --config not-toml.toml", "a config that is not TOML"),
    # -- emulate ----------------------------------------------------------------------------
    _c("emulate", "", "no controller"),
    _c("emulate", "xarm --port 0", "a port out of range"),
    _c("emulate", "xarm --port 70000", "a port out of range"),
    _c("emulate", "xarm --port 40502 --report-port -1", "a report port out of range"),
    _c("emulate", "xarm --port 40502 --report-hz nan", "a NaN report rate"),
    _c("emulate", "xarm --port 40502 --duration inf", "an infinite duration"),
    _c("emulate", "xarm --port 40502 --drop-after nan", "a NaN drop time"),
    _c("emulate", "xarm --port 40502 --fault C31", "a fault without a time"),
    _c("emulate", "xarm --port 40502 --host not_an_address", "a host that is not an address"),
    _c("emulate", "xarm --port 40502 --host 300.1.2.3", "a host address out of range"),
    _c("emulate", "xarm --port 40502 --record a-file/e.json", "a record file that cannot be written"),
    _c("emulate", "xarm --port 40502 --scene not-json.json", "a scene file that is not JSON"),
    # -- arm --------------------------------------------------------------------------------
    _c("doctor", "--ip not_an_address", "an address that is not an address"),
    _c("doctor", "--ip 300.1.2.3", "an address out of range"),
    _c("doctor", "--camera webcam", "a camera that is no source"),
    _c("doctor", "--speed 2", "a flag it does not have"),
    _c("arm", "", "no action"),
    _c("arm", "clear", "no address"),
    _c("arm", "clear --ip not_an_address", "an address that is not an address"),
    _c("arm", "clear --ip 300.1.2.3", "an address out of range"),
    # -- serve ------------------------------------------------------------------------------
    _c("serve", "", "no component"),
    _c("serve", "oven", "a component that is not one"),
    _c("serve", "designer --policy nothing", "a policy folder that is not there", child=True),
    _c("serve", "recorder --out a-file/r.mcap", "a recording that cannot be written"),
    _c("serve", "recorder --out r.txt", "a recording that is not .mcap"),
    _c("serve", "camera --camera nonsense", "a camera source that is not one"),
    _c("serve", "camera --camera emulator --ip not_an_address", "an address that is not an address"),
    _c("serve", "twin --listen not-an-endpoint", "a bus endpoint that is not one"),
    _c("serve", "twin --connect tcp/127.0.0.1:70000", "a bus port out of range"),
    _c("serve", "twin --config bad-key.toml", "a config key with a bad value"),
    # -- bench ------------------------------------------------------------------------------
    _c("bench", "", "no benchmark"),
    _c("bench", "oven", "a benchmark that is not one"),
    _c("bench", "env --placements abc", "a number that is not one"),
    _c("bench", "env --frobnicate", "an unknown flag"),
    # -- task -------------------------------------------------------------------------------
    _c("task", "--frobnicate", "an unknown flag"),
    _c("task", "--seed -1", "a negative seed"),
    _c("task", "--n 8", "blocks out of range"),
    _c("task", "--gap-max inf", "an infinite gap"),
    _c("task", "--scene not-text.bin", "a scene file that is not text"),
    _c("task", "--scene empty.json", "a scene file missing its keys"),
    _c("task", "--png a-file/t.png", "a render that cannot be written"),
]
RUN = [c for c in CASES if not c.gap]     # the cases a test runs; the rest are the known gaps


def make_fixtures(folder) -> None:
    """The files the table's cases name, in `folder`."""
    folder = Path(folder)
    (folder / "text.txt").write_text(TEXT)
    (folder / "a-file").write_text(TEXT)                  # a file where a folder should be
    (folder / "not-text.bin").write_bytes(NOT_TEXT)
    (folder / "not-json.json").write_text("{not json")
    (folder / "list.json").write_text("[1, 2, 3]")
    (folder / "empty.json").write_text("{}")
    (folder / "not-toml.toml").write_text("this = [is not toml")
    (folder / "bad-key.toml").write_text('[bus]\nmode = "bridge"\n')
    (folder / "views-no-image.json").write_text(VIEWS_NO_IMAGE)
    (folder / "empty-dir").mkdir()
    _policy(folder / "pol")
    for name in ("pol-other-spec", "pol-corrupt"):
        shutil.copytree(folder / "pol", folder / name)
    card = json.loads((folder / "pol-other-spec" / "policy.json").read_text())
    (folder / "pol-other-spec" / "policy.json").write_text(json.dumps(dict(card, spec_hash="0123456789abcdef")))
    (folder / "pol-corrupt" / "weights.safetensors").write_bytes(b"not a safetensors file")
    (folder / "card-not-json").mkdir()
    (folder / "card-not-json" / "policy.json").write_text("{not json")
    for name, text in (("ck-not-json", "{not json"), ("ck-not-ours", "{}"),
                       ("ck-no-keys", '{"format": "bridge-cell trainer checkpoint", "version": 1}')):
        (folder / name).mkdir()
        (folder / name / "trainer.json").write_text(text)
    _no_scene_recording(folder / "no-scene.mcap")
    (folder / "no-scene").mkdir()
    _no_scene_recording(folder / "no-scene" / "run.mcap")
    for name, text in (("run-not-text", None), ("run-no-steps", "iteration,loss\n1,0.5\n"),
                       ("run-not-numbers", "env_steps,success_3\nabc,def\n"),
                       ("run-ok", "env_steps,success_3\n100,0.5\n200,0.6\n")):
        (folder / name).mkdir()
        p = folder / name / "scalars.csv"
        p.write_text(text) if text is not None else p.write_bytes(NOT_TEXT)


def _policy(folder):
    from cell.designer.policy import ActorCritic
    from cell.designer.policy_file import save_policy
    save_policy(folder, ActorCritic(), dict(name="bad-input-table"))


def _no_scene_recording(path):
    """A readable recording with one log message and no scene."""
    from cell.core.messages import LogMsg
    from cell.runtime.recorder import Recorder
    rec = Recorder(path=path, flush_s=3600, foxglove=False)
    rec.write(LogMsg(level="info", text="no scene here", source="table"))
    rec.close()


def stderr_lines(err: str) -> list:
    return [ln for ln in err.splitlines() if ln.strip()]


def normalise(line: str, folder) -> str:
    for f in {str(Path(folder).resolve()), str(folder)}:
        line = line.replace(f + os.sep, "").replace(f, ".")
    return line


def run_child(case: Case, folder, timeout: float = 300) -> tuple:
    """-> (exit code, stderr lines) of `python -m cell.cli` run in `folder` (124: timed out)."""
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    env.pop("CELL_DEBUG", None)
    try:
        p = subprocess.run([sys.executable, "-m", "cell.cli", *case.argv], capture_output=True, text=True,
                           cwd=folder, timeout=timeout, env=env, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return 124, [f"timed out after {timeout:g} s"]
    return p.returncode, stderr_lines(p.stderr)


def _cell(s: str) -> str:
    return s.replace("|", "\\|")


def render(results) -> str:
    """results: [(Case, exit code, the one line)] of RUN, in table order -> the doc's text."""
    order = list(dict.fromkeys(c.verb for c in CASES))
    out = ["# Bad inputs and what each gets", "",
           "Generated by `python -m cell.bench.bad_inputs_doc` from its table, which "
           "tests/cell/test_bad_input_table.py runs (and checks this file against). A bad input is "
           "refused before any work starts -- nothing moves, nothing is recorded, trained or written: "
           "exit 2 and one line on stderr, no traceback. A check that ran and failed exits 1, a "
           "fault 3 (a component that dies mid-build: tests/cell/test_build_faults.py; a bus "
           "endpoint already in use and a truncated recording, which replays what could be read "
           "with a `note:`: tests/cell/test_bad_inputs.py).", "",
           "Paths are relative to a scratch folder holding the table's files: `a-file` is a file "
           "(nothing can be written under it), `pol` a policy, `no-scene.mcap` a recording with a "
           "log line and no scene, `*.bin` bytes that are not text.", "",
           f"{len(results)} cases over {len(order)} verbs.", "",
           "| Verb | Command | What is wrong | Exit | The line |", "|---|---|---|---|---|"]
    for c, rc, line in sorted(results, key=lambda r: order.index(r[0].verb)):
        cmd = " ".join(["cell", *c.argv])
        out.append(f"| {c.verb} | `{_cell(cmd)}` | {_cell(c.what)} | {rc} | `{_cell(line)}` |")
    gaps = [c for c in CASES if c.gap]
    if gaps:
        out += ["", "## Not refused yet", "",
                "In the table but not run: what each does today, and where its fix belongs.", "",
                "| Command | What is wrong | Today |", "|---|---|---|"]
        out += [f"| `{_cell(' '.join(['cell', *c.argv]))}` | {_cell(c.what)} | {_cell(c.gap)} |" for c in gaps]
    return "\n".join(out) + "\n"


def collect(jobs: int = 4) -> list:
    """Every RUN case in a child `python -m cell.cli` -> [(Case, exit code, its one line or
    "<N lines>")]."""
    with tempfile.TemporaryDirectory(prefix="cell-bad-inputs-") as d:
        make_fixtures(d)
        with ThreadPoolExecutor(jobs) as pool:
            got = list(pool.map(lambda c: run_child(c, d), RUN))
        return [(c, rc, normalise(lines[0], d) if len(lines) == 1 else f"<{len(lines)} lines>")
                for c, (rc, lines) in zip(RUN, got)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare with the committed doc")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="cases run at once")
    args = ap.parse_args(argv)
    results = collect(args.jobs)
    bad = [(c, rc, line) for c, rc, line in results if rc != 2 or line.startswith("<")]
    for c, rc, line in bad:
        print(f"bad_inputs_doc: cell {' '.join(c.argv)}: exit {rc}, {line}", file=sys.stderr)
    text = render(results)
    if args.check:
        same = DOC.exists() and DOC.read_text() == text
        print(f"bad_inputs_doc: {DOC} {'matches' if same else 'is stale'}")
        return 0 if same and not bad else 1
    DOC.write_text(text)
    print(f"bad_inputs_doc: {len(results)} cases -> {DOC}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
