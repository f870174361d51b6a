"""Continuing after a fault on the whole real path: `cell emulate xarm --seed S --fault
C31@T/releaseN` (the fake controller raises a collision T seconds after the N-th block is let
go of), `cell build --arm xarm --camera emulator --yes --seed S` stops with exit 3, `cell arm
clear --yes` clears the code as an operator would after a look at the cell, and `cell build
--arm xarm --camera emulator --yes --continue RECORDING` goes on.

It reads both recordings back and the emulator's truth, and checks: the first build placed
blocks and faulted; the continued build names the first, never moves a block placed before the
fault, and ends with a bridge that the emulator's truth and the cell's verdict both call standing.

    python -m cell.bench.continue_after_fault [--seed 1 | --blocks L,L,... --gap G]
        [--fault C31@0.5/release2] [--host 127.0.0.1] [--speed F] [--out DIR] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from cell.core.paths import ROOT


def _cell(*args, timeout=3600):
    p = subprocess.run([sys.executable, "-m", "cell.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                       text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def main(argv=None) -> int:
    from cell.bench.emulated_builds import _check
    from cell.core.errors import UsageError
    from cell.core.messages import Instruction
    from cell.runtime.continuation import read_continuation
    from cell.runtime.replay import read_recording
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--blocks", help="the task's block lengths (m, comma-separated; with --gap) instead of --seed's")
    ap.add_argument("--gap", type=float)
    ap.add_argument("--fault", default="C31@0.5/release2", help="the emulator's fault (cell emulate's --fault)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--speed", type=float, default=None, help="the arm's speed (default: the config's)")
    ap.add_argument("--out", default=str(ROOT / "out" / "continue-after-fault"), help="folder for the recordings")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    task = ("--blocks", a.blocks, "--gap", a.gap) if a.blocks else ("--seed", a.seed)
    os.makedirs(a.out, exist_ok=True)
    first, second = Path(a.out) / "faulted.mcap", Path(a.out) / "continued.mcap"
    emu = subprocess.Popen([sys.executable, "-m", "cell.cli", "emulate", "xarm", "--host", a.host,
                            *map(str, task), "--fault", a.fault], cwd=ROOT, stderr=subprocess.PIPE,
                           stdout=subprocess.DEVNULL, text=True)
    row = dict(task=" ".join(map(str, task)), fault=a.fault)
    t0 = time.monotonic()
    try:
        line = emu.stderr.readline()
        if "wrist camera" not in line:
            raise RuntimeError(f"the emulator did not start: {line.strip()}")
        build = ("build", "--arm", "xarm", "--ip", a.host, "--camera", "emulator", "--yes",
                 *(("--speed", a.speed) if a.speed else ()))
        rc, out, first_err = _cell(*build, *task, "--out", first)
        row.update(first_exit=rc, first_said=(first_err.strip().splitlines() or [""])[-1])
        rc, out, err = _cell("arm", "clear", "--ip", a.host, "--yes")
        row.update(clear_exit=rc)
        try:
            c = read_continuation(str(first))
        except UsageError as e:               # the first build stopped before anything to continue
            row.update(continuation=str(e), first_err=first_err.strip().splitlines()[-3:])
        else:
            row.update(placed_before=sorted(c.placed), pending=None if c.pending is None else c.pending.block_id,
                       pending_begun=c.executed)
            rc, out, err = _cell(*build, "--continue", first, "--out", second)
            row.update(continued_exit=rc, continued_said=next((ln for ln in out.splitlines() if "bridge" in ln), "")
                       or (err.strip().splitlines() or [""])[-1])
    finally:
        emu.terminate()
        emu.wait(timeout=30)
    row["seconds"] = round(time.monotonic() - t0, 1)
    if second.exists():
        rec = read_recording(second)
        moved = sorted({m.msg.block_id for m in rec.of(Instruction) if not m.msg.done})
        row.update(names_first=rec.run.get("continues") == str(first), moved_after=moved,
                   moved_a_placed_block=bool(set(moved) & set(row["placed_before"])), **_check(second))
    ok = (row.get("first_exit") == 3 and row.get("clear_exit") == 0 and row.get("continued_exit") == 0
          and row.get("names_first") and not row.get("moved_a_placed_block") and row.get("verdict")
          and row.get("agree") and row.get("all_perception"))
    row["all_checks"] = bool(ok)
    if not a.json:
        print(f"{row['task']}, {a.fault}: first build exit {row.get('first_exit')} ({row.get('first_said')}); "
              f"placed before the fault {row.get('placed_before')}, move under way: block {row.get('pending')}; "
              f"clear exit {row.get('clear_exit')}; continued exit {row.get('continued_exit')} "
              f"({row.get('continued_said')}), moved {row.get('moved_after')}, verdict {row.get('verdict')}, "
              f"truth {row.get('truth_verdict')}; {row['seconds']} s", flush=True)
    print(json.dumps(row))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
