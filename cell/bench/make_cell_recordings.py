"""Recordings of a cell's own builds, for offline retraining (`cell train --from-recordings DIR
--config CELL.toml`): tasks drawn from the cell config's [tasks] table, each built in the twin
through the bus as `cell build --config CELL.toml` builds it (the default designer and policy,
the motion low level, perception in every scan), each recording carrying its cell configuration.

    python -m cell.bench.make_cell_recordings --config cells/short-piers.toml --out DIR
        [--builds 20] [--seed 0] [--policy policies/bridge-xarm7] [--low-level motion|teleport]

Seeds SEED_BASE + seed + k: no evaluation or training stream draws there.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

SEED_BASE = 770_000


def main(argv=None) -> int:
    from cell.core.config import load_config
    from cell.core.errors import UsageError
    from cell.core.paths import default_policy
    from cell.core.progress import Progress
    from cell.core.tasks import task_config_of, task_from_seed
    from cell.runtime.build import DEFAULT_SEARCH_K, BuildOptions, run_build
    ap = argparse.ArgumentParser(prog="python -m cell.bench.make_cell_recordings", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, metavar="CELL.toml")
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--builds", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default=None)
    ap.add_argument("--low-level", choices=["motion", "teleport"], default="motion")
    a = ap.parse_args(argv)
    try:
        cfg = load_config(a.config)
        tasks = task_config_of(cfg.tasks)
        if tasks is None:
            raise UsageError(f"--config {a.config}: no [tasks] table")
        if a.builds < 1 or a.seed < 0:
            raise UsageError("--builds: 1 or more; --seed: 0 or more")
    except UsageError as e:
        print(f"make_cell_recordings: {e}", file=sys.stderr)
        return 2
    os.makedirs(a.out, exist_ok=True)
    policy = str(default_policy(a.policy))
    rows = []
    with Progress("recordings", a.builds, "builds") as bar:
        for k in range(a.builds):
            seed = SEED_BASE + a.seed + k
            scene = task_from_seed(seed, tasks).validate()
            out = Path(a.out) / f"build-{seed}.mcap"
            r = run_build(scene, BuildOptions(policy, designer="search", search=DEFAULT_SEARCH_K, low_level=a.low_level,
                                              display=None, out=str(out), seed=seed, config=cfg,
                                              config_file=a.config))
            rows.append(dict(seed=seed, file=out.name, verified=r.verified, moves=r.report.moves,
                             fault=r.report.fault))
            bar.update()
    built = sum(r["verified"] for r in rows)
    print(f"{built}/{len(rows)} verified; recordings in {a.out}")
    print(json.dumps(dict(config=a.config, policy=policy, low_level=a.low_level, rows=rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
