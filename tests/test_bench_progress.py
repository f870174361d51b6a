"""`cell bench WHAT` shows its progress on stderr (one plain line when stderr is a pipe), never
on stdout, whose last line stays one JSON object; CELL_NO_PROGRESS=1 silences it."""
import json
import os
import re
import subprocess
import sys

import pytest

# the smallest runs each bench accepts: a second or two apiece
BENCHES = {
    "plan": (["--instructions", 2, "--source", "scripted", "--no-reference", "--no-twin"], "instructions"),
    "perception": (["--scenes", 1, "--noise", "none", "--direct", "--frames", 1], "scenes"),
    "env": (["--placements", 2, "--runner-steps", 1], "placements"),
    "search": (["--episodes", 1, "--ks", 1, "--random-ks", 0, "--ceiling-episodes", 0, "--horizon", 2, "--jobs", 1,
                "--no-reference", "--md", "", "--png", ""], "designs"),
}


def progress_line(label=r"bench \w+", unit=r"\w+"):
    """The line Progress prints off a terminal: label [bar] done/total unit (pct) rate elapsed ETA."""
    return re.compile(rf"^{label} \[#* *\] \d+/\d+ {unit} \((\d+)%\) \S+ {unit}/s "
                      rf"elapsed \d+:\d\d ETA \S+", re.M)


def bench(name, **env):
    args, _ = BENCHES[name]
    environ = {k: v for k, v in os.environ.items() if k != "CELL_NO_PROGRESS"} | env
    r = subprocess.run([sys.executable, "-m", "cell.cli", "bench", name, *map(str, args), "--json"],
                       capture_output=True, text=True, timeout=120, env=environ)   # stderr: a pipe
    assert r.returncode == 0, r.stderr
    json.loads(r.stdout.strip().splitlines()[-1])
    return r.stdout, r.stderr


@pytest.mark.parametrize("name", BENCHES)
def test_a_bench_shows_its_progress_on_stderr_only(name):
    out, err = bench(name)
    done = progress_line(f"bench {name}", BENCHES[name][1]).findall(err)
    assert done and done[-1] == "100", err                   # the last line, at the end: all of them
    assert not progress_line().search(out), out


@pytest.mark.parametrize("name", BENCHES)
def test_cell_no_progress_silences_it(name):
    out, err = bench(name, CELL_NO_PROGRESS="1")
    assert not progress_line().search(err + out), err
