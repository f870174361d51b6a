"""`cell calibrate`: eye-in-hand calibration (camera pose on the gripper) from arm poses and
views of a marker board; writes the [camera.hand_eye] table of the cell config (--config).

    cell calibrate --twin [--views 15] [--seed 0]     synthetic: the twin camera at known poses
    cell calibrate --data views.json                  recorded: {"intrinsics": {fx, fy, cx, cy,
        width, height[, distortion]}, "views": [{"gripper": 4x4 T_base_gripper, "image": "a.png"}]}
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from cell.core.errors import UsageError
from cell.perception.calibration import METHODS


def add_args(p):
    src = p.add_mutually_exclusive_group()
    src.add_argument("--twin", action="store_true", help="synthetic calibration with the twin camera")
    src.add_argument("--data", help="JSON file of recorded arm poses and board images")
    p.add_argument("--views", type=int, default=15, help="twin: number of views (default 15)")
    p.add_argument("--seed", type=int, default=0, help="twin: seed of the view poses and noise")
    p.add_argument("--method", choices=sorted(METHODS), default="park", help="cv2.calibrateHandEye method")
    p.add_argument("--config", help="cell config TOML to write the [camera.hand_eye] table into")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def _from_data(path, method):
    import cv2

    from cell.perception.calibration import BoardSpec, board_pose, calibrate_hand_eye
    from cell.perception.camera import Intrinsics
    from cell.perception.config import PerceptionConfig
    try:
        with open(path) as f:
            data = json.load(f)
        K = Intrinsics(**{**data["intrinsics"], "distortion": tuple(data["intrinsics"].get("distortion", (0,) * 5))})
        views = data["views"]
        bad = next((i for i, v in enumerate(views) if not (isinstance(v, dict) and {"gripper", "image"} <= set(v))), None)
        if bad is not None:
            raise ValueError(f"view {bad}: expected {{\"gripper\": 4x4, \"image\": FILE}}")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UsageError(f"--data {path}: {e}") from None
    cfg, spec = PerceptionConfig(), BoardSpec(**data.get("board", {}))
    grippers, targets, used = [], [], []
    base = os.path.dirname(os.path.abspath(path))
    for i, v in enumerate(views):
        img = cv2.imread(os.path.join(base, v["image"]), cv2.IMREAD_COLOR)
        if img is None:
            raise UsageError(f"--data {path}: view {i}: cannot read image {v['image']}")
        bp = board_pose(img[..., ::-1], K, spec, cfg)
        if bp is None:
            continue
        grippers.append(np.asarray(v["gripper"], float))
        targets.append(bp[0])
        used.append({"view": i, "markers": bp[1], "reproj_px": round(bp[2], 3)})
    he = calibrate_hand_eye(grippers, targets, method)
    return he, {"views_given": len(views), "views_used": len(used), "per_view": used}, K


def _check_config(path):
    import tomllib

    from cell.cli.common import check_inputs
    check_inputs(argparse.Namespace(config=path), outputs=("config",))
    if os.path.exists(path):
        try:
            with open(path, "rb") as f:
                tomllib.load(f)
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise UsageError(f"--config {path}: not valid TOML ({e}); not touching it") from None


def run(args) -> int:
    from cell.perception.calibration import write_hand_eye
    from cell.runtime.twin_camera import calibrate_twin
    if not args.twin and not args.data:
        raise UsageError("calibrate: give --twin (synthetic) or --data FILE (recorded views)")
    if args.seed < 0:
        raise UsageError(f"--seed: 0 or more, got {args.seed}")
    if args.config:   # written at the end: it must be writable and, if there, TOML
        _check_config(args.config)
    if args.twin:
        if args.views < 3:
            raise UsageError("--views: at least 3")
        from cell.perception.camera import D435_COLOUR
        he, _, info = calibrate_twin(args.views, args.seed, method=args.method)
        source, K = "twin", D435_COLOUR
    else:
        he, info, K = _from_data(args.data, args.method)
        source = args.data
    rep = he.report()
    out = {"source": source, **rep, **{k: v for k, v in info.items() if k != "per_view"}}
    if args.config:
        # the camera it was made with: a build refuses a camera whose intrinsics differ
        intrinsics = dict(fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy, width=K.width, height=K.height)
        import datetime
        made = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        write_hand_eye(args.config, {**rep, "source": source, "intrinsics": intrinsics, "calibrated_at": made})
        out["config"] = args.config
    if args.json:
        print(json.dumps({**out, "per_view": info["per_view"]}))
        return 0
    t, q = rep["translation_m"], rep["rotation_quat_xyzw"]
    print(f"hand-eye ({source}, {rep['method']}, {rep['views']} views): camera in gripper frame "
          f"t = ({t[0] * 1000:.2f}, {t[1] * 1000:.2f}, {t[2] * 1000:.2f}) mm, q = ({', '.join(f'{x:.5f}' for x in q)})")
    print(f"residual: translation rms {rep['residual_translation_mm_rms']:.3f} mm (max "
          f"{rep['residual_translation_mm_max']:.3f}), rotation rms {rep['residual_rotation_deg_rms']:.3f} deg "
          f"(max {rep['residual_rotation_deg_max']:.3f})")
    if "error_vs_truth_mm" in info:
        print(f"against the twin's true mount: {info['error_vs_truth_mm']:.3f} mm, "
              f"{info['error_vs_truth_deg']:.3f} deg")
    if args.config:
        print(f"written: [camera.hand_eye] in {args.config}")
    return 0
