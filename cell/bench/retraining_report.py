"""The before / after table of docs/retraining.md, from `cell eval` reports (each report's own
command is in its row):

    python -m cell.bench.retraining_report --own BEFORE AFTER SCRIPTED [SEARCH]
        --headline BEFORE AFTER SCRIPTED [SEARCH] [--motion AFTER_MOTION] [--policy DIR]

BEFORE and AFTER (the parent policy and the retrained one, read with the same seed) meet the
same tasks, so they are paired task by task (McNemar's exact test, cell/bench/paired.py); the
baselines go through the designer path of `cell eval` and carry their own intervals. Prints the
Markdown table; the card of --policy gives the training time and env steps.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def command(r: dict) -> str:
    """The `cell eval` line a report came from, read back from what it records."""
    who = "--designer scripted" if r.get("designer") == "scripted" else (
        f"--designer search --policy {r['policy']}" if r.get("designer") == "search" else f"--policy {r['policy']}")
    task = (f"--config {r['config']}" if r.get("config") else
            f"--blocks {','.join(map(str, r['blocks']))} --gap-min {r['gap'][0]} --gap-max {r['gap'][1]}")
    return f"cell eval {who} {task} --low-level {r['low_level']} --episodes {r['episodes']} --seed {r['seed']}"


def _row(name: str, r: dict) -> str:
    lo, hi = r["ci95"]
    n = r["episodes"]
    return (f"| {name} | {round(r['success_rate'] * n)}/{n} | {r['success_rate']:.3f} | {lo:.3f}–{hi:.3f} | "
            f"`{command(r)}` |")


def table(title: str, paths: list) -> list:
    from cell.bench.paired import compare
    names = ("before (parent policy, open loop)", "after (retrained, open loop)", "scripted designer",
             "default search")
    reports = [json.loads(Path(p).read_text()) for p in paths]
    lines = [f"**{title}**", "", "| designer | built | rate | 95 % CI | command |", "|---|---|---|---|---|"]
    lines += [_row(n, r) for n, r in zip(names, reports)]
    c = compare(reports[0], reports[1])
    lines += ["", f"Paired, before against after on the same {c['episodes']} tasks: both {c['both']}, only before "
                  f"{c['only_a']}, only after {c['only_b']}, neither {c['neither']}; McNemar p = {c['p']:.3g}.", ""]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cell.bench.retraining_report", description=__doc__.split("\n\n")[0])
    ap.add_argument("--own", nargs="+", required=True, metavar="REPORT")
    ap.add_argument("--headline", nargs="+", required=True, metavar="REPORT")
    ap.add_argument("--motion", metavar="REPORT", help="the after policy with the motion generator")
    ap.add_argument("--policy", metavar="DIR", help="the retrained policy (its card: time and env steps)")
    a = ap.parse_args(argv)
    try:
        for group in (a.own, a.headline):
            if not 3 <= len(group) <= 4:
                raise ValueError("--own and --headline take BEFORE AFTER SCRIPTED [SEARCH]")
        lines = table("The cell's own tasks (cells/short-piers.toml), clearance low level", a.own)
        lines += table("The headline (7 blocks, gap 0.55–0.75 m), clearance low level", a.headline)
        if a.motion:
            r = json.loads(Path(a.motion).read_text())
            lines += ["| after, motion generator | built | rate | 95 % CI | command |", "|---|---|---|---|---|",
                      _row("after (retrained), motion", r), ""]
        if a.policy:
            card = json.loads((Path(a.policy) / "policy.json").read_text())
            tr = card.get("training", {})
            lines += [f"Training ({a.policy}/policy.json): {tr.get('env_steps', '?')} env steps, "
                      f"{tr.get('hours', '?')} h; parent `{card.get('parent', '?')}`; "
                      f"{len(card.get('recordings', []))} recordings.", ""]
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"retraining_report: {e}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
