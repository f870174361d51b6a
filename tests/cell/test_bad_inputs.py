"""Every bad input of the operator's table (docs/bad-inputs.md): one line, exit 2 (3 for
faults), no traceback, nothing moved, nothing already recorded lost."""
import json
import socket
import subprocess
import sys

import pytest

from cell.designer.policy import ActorCritic
from cell.designer.policy_file import CARD, save_policy


def cell(*args, cwd=None):
    p = subprocess.run([sys.executable, "-m", "cell.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=120, cwd=cwd)
    return p.returncode, p.stdout, p.stderr


def one_line(err):
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def policy(tmp_path):
    save_policy(tmp_path / "pol", ActorCritic(), dict(name="t"))
    return tmp_path / "pol"


def build(tmp_path, *extra):
    out = tmp_path / "run.mcap"
    rc, so, se = cell("build", "--twin", "--low-level", "teleport", "--out", out, *extra)
    return rc, se, out


def test_malformed_scene_file(tmp_path, policy):
    f = tmp_path / "s.json"
    f.write_text("{not json")
    rc, se, out = build(tmp_path, "--scene", f, "--policy", policy)
    assert rc == 2 and "not valid JSON" in one_line(se) and not out.exists()


@pytest.mark.parametrize("lengths,what", [("0.2,-0.1", "positive"), ("0.2,nan", "positive"), ("0.2,abc", "not a number")])
def test_bad_lengths(tmp_path, policy, lengths, what):
    rc, se, out = build(tmp_path, "--blocks", lengths, "--gap", 0.3, "--policy", policy)
    assert rc == 2 and what in one_line(se) and not out.exists()


def test_materials_that_cannot_span(tmp_path, policy):
    rc, se, out = build(tmp_path, "--blocks", "0.1,0.12", "--gap", 0.5, "--policy", policy)
    line = one_line(se)
    assert rc == 2 and "cannot span" in line and "nothing moved" in line and not out.exists()


def test_unknown_and_mismatched_policy(tmp_path, policy):
    rc, se, out = build(tmp_path, "--seed", 1, "--policy", tmp_path / "nope")
    assert rc == 2 and "no such folder" in one_line(se) and not out.exists()
    card = json.loads((policy / CARD).read_text())
    card["spec_hash"] = "deadbeef"
    (policy / CARD).write_text(json.dumps(card))
    rc, se, out = build(tmp_path, "--seed", 1, "--policy", policy)
    assert rc == 2 and "spec" in one_line(se) and not out.exists()


def test_corrupt_and_truncated_mcap(tmp_path, policy):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not mcap")
    rc, so, se = cell("replay", bad)
    assert rc == 2 and "not an MCAP" in one_line(se)
    rc, se, out = build(tmp_path, "--seed", 2, "--designer", "scripted", "--policy", policy)
    assert rc in (0, 1) and out.exists()
    data = out.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    rc, so, se = cell("replay", cut)
    assert rc == 0 and "Traceback" not in se
    assert out.read_bytes() == data          # the original recording is untouched


def test_unknown_flag(tmp_path):
    rc, so, se = cell("build", "--twin", "--frobnicate")
    assert rc == 2 and "unrecognized arguments" in one_line(se)


@pytest.mark.parametrize("radius,what", [("3", "expected SIDE,UP"), ("a,b", "expected SIDE,UP"),
                                         ("20,1", "within 0..10"), ("1,1 --strict-targets", "choose one")])
def test_bad_repair_radius(tmp_path, policy, radius, what):
    """`cell eval --repair-cm` is read before any policy or env is loaded."""
    rc, so, se = cell("eval", "--policy", policy, "--low-level", "clearance", "--episodes", 1,
                      "--report", tmp_path / "r.json", "--repair-cm", *radius.split())
    assert rc == 2 and what in one_line(se)
    assert not (tmp_path / "r.json").exists()


def test_endpoint_in_use(tmp_path, policy):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        rc, se, out = build(tmp_path, "--seed", 1, "--policy", policy, "--listen", f"tcp/127.0.0.1:{port}")
    finally:
        s.close()
    assert rc == 2 and "already in use" in one_line(se) and not out.exists()
