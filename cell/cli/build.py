"""`cell build`: scan -> design -> plan -> execute -> verify, in the twin or on the xArm.

Exit codes: 0 built and verified, 1 finished but not verified, 2 bad input, 3 fault/abort.
"""
from __future__ import annotations

import math
import os

from cell.cli.common import add_bus_args, add_task_args, bus_from_args, scene_from_args
from cell.core.errors import UsageError
from cell.core.options import add_flags, from_flags
from cell.core.paths import DEFAULT_POLICY, DEFAULT_TELEPORT_POLICY, OUT, default_policy
from cell.runtime.build import BuildOptions


def add_args(p):
    where = p.add_mutually_exclusive_group()
    where.add_argument("--twin", action="store_true", help="build in the PyBullet twin (default)")
    where.add_argument("--arm", choices=["xarm"], help="build on a real arm")
    add_task_args(p)
    p.add_argument("--policy", help=f"policy folder (default {DEFAULT_POLICY.name}, else {DEFAULT_TELEPORT_POLICY.name})")
    p.add_argument("--png", help="render of the finished build (default out/build-SEED.png)")
    p.add_argument("--designer", choices=["auto", "policy", "scripted"], default="auto",
                   help="auto (default): search the twin over the policy's proposals, anchored on the "
                        "policy's rollout and the scripted plan; policy: the search without the scripted "
                        "anchor; scripted: the scripted geometric designer alone")
    add_flags(p, BuildOptions)
    p.add_argument("--continue", dest="continue_from", metavar="RECORDING",
                   help="go on with the build a recording stopped (a fault, then an operator's clear, or "
                        "Ctrl-C): its task, designer and policy; the table as it stands, the blocks in place stay")
    p.add_argument("--remote", action="append", default=[], choices=["designer", "planner", "twin"],
                   help="a component served by another process (cell serve ...); not started here")
    add_bus_args(p)


def _check_camera(args):
    """--camera and --ground-truth against --arm and the config's hand-eye calibration."""
    cam = args.camera
    if cam is not None and not (cam in ("twin", "emulator", "realsense") or cam.startswith("realsense:")
                                or cam.endswith((".bag", ".db3"))):
        raise UsageError(f"--camera: twin, emulator, realsense[:SERIAL] or a .bag/.db3 file, got {cam}")
    if args.arm:
        if args.ground_truth:
            raise UsageError("--ground-truth: the twin's shortcut only; a real arm's scene comes from its camera")
        if cam == "twin":
            raise UsageError("--camera twin: the twin's camera sees the twin, not the arm's table")
    elif cam not in (None, "twin"):
        raise UsageError(f"--camera {cam}: only with --arm xarm (a twin build uses the twin's camera)")
    if cam and (cam.startswith("realsense") or cam.endswith((".bag", ".db3"))):
        from cell.core.config import load_config
        cfg = load_config(args.config) if args.config else load_config()
        if not cfg.camera.hand_eye.calibrated:
            raise UsageError(f"--camera {cam}: no hand-eye calibration for a real camera; make one with "
                             "`cell calibrate --data VIEWS.json --config CELL.toml` and pass --config CELL.toml")
        if cam.endswith((".bag", ".db3")) and not os.path.isfile(cam):
            raise UsageError(f"--camera {cam}: no such file")


ANSWERS = {"y": "yes", "yes": "yes", "s": "skip", "skip": "skip", "t": "stop", "stop": "stop", "q": "stop"}


def ask_operator(step, ins, traj, dry_run: str, input_fn=input) -> str:
    """--step: one planned move on stdout, the answer from stdin (no answer: stop)."""
    segs = [name for name, *_ in (traj.segments or [])]
    dur = traj.t[-1] if traj.t else 0.0
    print(f"step {step}: block {ins.block_id} -> y {ins.y:.3f} z {ins.z:.3f} theta {math.degrees(ins.theta):.0f} deg; "
          f"{dur:.1f} s of motion ({', '.join(segs) or 'one motion'}); the twin's dry run: {dry_run}", flush=True)
    while True:
        try:
            a = input_fn("run it? [y]es / [s]kip (ask the designer again) / s[t]op: ").strip().lower()
        except EOFError:
            return "stop"
        if a in ANSWERS:
            return ANSWERS[a]
        print("answer y, s or t", flush=True)


DESIGNER_NOTE = dict(
    search="search K={k} in the twin, anchored on the policy's rollout and the scripted plan",
    policy="the learned policy (K={k}; K=1 is the paper's open loop)",
    scripted="the scripted geometric designer")


def _continuation(args):
    """--continue: the recording's task, designer and policy in args (a task or designer flag
    given beside it is refused: the recording decides)."""
    if not args.continue_from:
        return None
    if args.blocks is not None or args.gap is not None:
        raise UsageError("--continue: the task comes from the recording; drop --blocks/--gap")
    from cell.runtime.continuation import read_continuation
    c = read_continuation(args.continue_from)
    if (args.arm or "twin") != c.arm:
        raise UsageError(f"--continue {c.path}: that build ran on the {c.arm}, not the {args.arm or 'twin'}")
    args.seed = c.seed
    if not args.policy and c.policy:
        args.policy = c.policy
    if args.designer == "auto" and c.designer == "policy":
        args.designer = "policy"
    if args.low_level == BuildOptions.low_level and c.low_level != args.low_level:
        args.low_level = c.low_level
    print(f"continue: {c.path}: the table is scanned as it stands; the blocks in place stay, the designer "
          "places the rest")
    return c


def choose_designer(choice: str, policy: str, explicit: bool, search: int) -> str:
    """auto: the design search over the learned policy's proposals, anchored on the policy's own
    rollout and on the scripted designer's plan ("search"); with --search 1 the paper's
    open-loop policy ("policy"). A policy named with --policy must load (exit 2 otherwise); a
    broken default one is passed over for the scripted designer, with a note."""
    from cell.designer.policy_file import load_policy
    if choice == "scripted" and not explicit:
        return choice
    try:
        load_policy(policy)
    except UsageError as e:
        if explicit or choice == "policy":   # a policy asked for by name must load: exit 2 if not
            raise
        print(f"designer: scripted ({e})")
        return "scripted"
    if choice == "scripted":
        return choice
    if choice == "policy" or search == 1:
        return "policy"
    return "search"


def run(args) -> int:
    if args.arm and not args.ip:
        raise UsageError("--arm xarm needs --ip ADDRESS")
    if not 0 < args.speed <= 1:
        raise UsageError(f"--speed: must be within (0, 1], got {args.speed}")
    if args.video and not args.video.endswith(".mp4"):
        raise UsageError(f"--video: expected a .mp4 file, got {args.video}")
    if args.search < 1 or not 0 < args.budget < float("inf"):
        raise UsageError("--search must be >= 1 and --budget > 0")
    from cell.designer.refine import MAX_REFINE
    if not 0 <= args.refine <= MAX_REFINE:
        raise UsageError(f"--refine: 0..{MAX_REFINE} poses per instruction, got {args.refine}")
    if args.out and not args.out.endswith(".mcap"):
        raise UsageError(f"--out: a recording must end in .mcap, got {args.out}")
    from cell.cli.common import check_inputs
    check_inputs(args, outputs=("out", "png", "video"))    # bus flags, --config, --ip, outputs
    _check_camera(args)
    if args.live is not None:          # before anything starts: a port in use is a bad input
        from cell.cli.common import check_address
        from cell.runtime.live import check_port
        check_address(args.live_host, "--live-host")
        check_port(args.live_host, args.live)
    if args.step and args.yes:
        raise UsageError("--step and --yes: one asks the operator before each move, the other never asks")
    continues = _continuation(args)
    scene = scene_from_args(args) if continues is None else continues.start
    from cell.core.tasks import cannot_span
    why = cannot_span(scene.lengths, scene.gap)
    if why:
        raise UsageError(f"materials cannot span the gap: {why} (nothing moved)")
    from cell.core.config import load_config
    designer = choose_designer(args.designer, default_policy(args.policy), explicit=bool(args.policy),
                               search=args.search)
    print(f"designer: {DESIGNER_NOTE[designer].format(k=args.search)}")
    from cell.runtime.build import run_build
    local = tuple(c for c in ("designer", "planner", "twin") if c not in args.remote)
    opts = from_flags(BuildOptions, args, policy=default_policy(args.policy), arm=args.arm or "twin",
                      seed=args.seed, designer=designer, serve_local=local,
                      config=load_config(args.config) if args.config else None, config_file=args.config or "",
                      search=1 if designer == "scripted" else args.search,
                      approve=ask_operator if args.step else None, continues=continues)
    result = run_build(scene, opts, bus=bus_from_args(args))
    if result.report.fault:
        from cell.core.errors import Fault
        if result.recording:
            print(f"recording: {result.recording}")
        raise Fault(result.report.fault)
    png = args.png or str(OUT / f"build-{args.seed}.png")
    os.makedirs(os.path.dirname(os.path.abspath(png)), exist_ok=True)
    result.save_render(png)
    print(result.summary())
    print(f"render: {png}")
    return 0 if result.verified else 1
