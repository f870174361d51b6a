"""`cell VERB ...`: each verb lives in cell/cli/<verb>.py with add_args(parser) and run(args).

Bad input prints one line and exits 2, faults exit 3; no traceback reaches the operator.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from cell.core.errors import Fault, UsageError

VERBS = {
    "build": "design and build a bridge (twin or xArm)",
    "design": "dry run: the instruction sequence and the twin's verdict, no motion planning",
    "train": "train a designer policy (PPG + PMR + inverse dynamics)",
    "imitate": "DAgger: a policy clones the scripted designer on the states it reaches",
    "eval": "evaluate a policy on a task distribution",
    "plot": "write PNG training curves of a run",
    "replay": "summarise or re-drive a recorded run (.mcap)",
    "scan": "estimate the scene from camera frames",
    "calibrate": "eye-in-hand calibration from arm poses and marker views",
    "emulate": "run an emulated xArm controller backed by the twin",
    "doctor": "check the cell before a run: config, arm, camera, calibration, policy, bus, disk",
    "arm": "the xArm controller's pending codes: `cell arm clear --ip IP` clears them (after a check)",
    "serve": "run one cell component alone on the bus",
    "bench": "benchmarks: env, plan, bus, perception, search, builds",
    "task": "sample a task, build the twin, render it to a PNG and print the task",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message if self.prog == "cell" else f"{self.prog[5:]}: {message}")


def _load(verb):
    try:
        return importlib.import_module(f"cell.cli.{verb}")
    except ModuleNotFoundError as e:
        if e.name == f"cell.cli.{verb}":
            return None
        raise


def main(argv=None) -> int:
    from cell.sim_twin import quiet_import
    quiet_import("pybullet")          # before anything else imports it: its banner stays off stderr
    argv = sys.argv[1:] if argv is None else argv
    parser = _Parser(prog="cell", description="Bridge Cell: design and build block bridges with an xArm7.")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=_Parser)
    verb = next((a for a in argv if not a.startswith("-")), None)
    for name, help_ in VERBS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        if name == verb:
            mod = _load(name)
            if mod is None:
                print(f"cell: error: '{name}' is not available in this version", file=sys.stderr)
                return 2
            mod.add_args(sp)
            sp.set_defaults(_run=mod.run)
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "_run", None):
            parser.print_help()
            return 2 if argv else 0
        return int(args._run(args) or 0)
    except UsageError as e:
        print(f"cell: error: {e}", file=sys.stderr)
        return 2
    except Fault as e:
        print(f"cell: fault: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("cell: aborted", file=sys.stderr)
        return 3
    except Exception as e:  # the scene model raises ValueError subclasses for bad input
        from cell.core.scene import SceneError
        if isinstance(e, SceneError):
            print(f"cell: error: {e}", file=sys.stderr)
            return 2
        if os.environ.get("CELL_DEBUG"):
            raise
        print(f"cell: fault: {type(e).__name__}: {e} (set CELL_DEBUG=1 for a traceback)", file=sys.stderr)
        return 3

