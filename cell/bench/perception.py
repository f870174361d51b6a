"""`cell bench perception`: twin renders of random scenes at the scan viewpoints through the
perception pipeline (software-device RealSense path by default), errors against the truth,
under two camera models in one run: the clean one ("none") and a noisy one (`--noise`,
default "d435": Intel's published D435 figures, docs/perception.md). Both scan the same
renders of the same scenes; the table puts them side by side with the ratio noisy / clean.

Per model: block centre (mm, 3-D), in-plane angle (deg), length (mm), cliff gap (mm) as
median / mean / p95 / max; missing blocks (a block of the truth without an estimate; a scan
that failed misses all of its scene's blocks); the detection rate of the markers that are
visible (inside a view, facing it, not occluded — judged on the clean render); the pipeline's
frame rate at 640x480 (median of k frames + detection + depth + fusion, per input frame;
camera acquisition excluded, it is the camera's 30 frames/s).

The last line is one JSON object: the noisy model's figures at the top level (the keys of the
one-model bench before, `noise` naming the model), the clean model's under `clean` and the
ratios under `ratio`. `--noise none` runs the clean model alone.
"""
from __future__ import annotations

import json
import time

import numpy as np

GOALS = {"centre_mm": 3.0, "angle_deg": 1.0, "length_mm": 3.0, "gap_mm": 3.0, "detection": 1.0, "fps": 15.0}
ERRORS = ("centre_mm", "angle_deg", "length_mm", "gap_mm")
CLEAN = "none"


def add_args(p):
    p.add_argument("--scenes", type=int, default=50, help="random scenes (cell.core.tasks.sample_task)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene sequence")
    p.add_argument("--noise", choices=("d435", "default", "high", "none"), default="d435",
                   help="camera noise model run beside the clean one (none: the clean one alone)")
    p.add_argument("--direct", action="store_true", help="frames straight from the render, no pyrealsense2")
    p.add_argument("--frames", type=int, default=None, help="frames per viewpoint for the median (default 10)")
    p.add_argument("--json", action="store_true", help="print only the JSON summary line")


def visible_markers(cam, T_table_cam, depth, margin=4.0, tol=0.004):
    """Marker ids wholly inside the view, facing the camera and unoccluded (clean depth)."""
    from cell.perception.blocks import in_image
    K, out = cam.K, set()
    cam_pos = T_table_cam[:3, 3]
    s = cam.marker_size / 2
    local = np.array([[-s, s, 0, 1], [s, s, 0, 1], [s, -s, 0, 1], [-s, -s, 0, 1], [0, 0, 0, 1]], float)
    Tc = np.linalg.inv(T_table_cam)
    for mid, T in cam.markers():
        if T[:3, 2] @ (cam_pos - T[:3, 3]) <= 0:
            continue
        P = (T @ (local * [0.9, 0.9, 1, 1]).T).T[:, :3]
        if not in_image(T_table_cam, K, P, margin).all():
            continue
        Pc = P @ Tc[:3, :3].T + Tc[:3, 3]
        u = np.rint(K.fx * Pc[:, 0] / Pc[:, 2] + K.cx).astype(int)
        v = np.rint(K.fy * Pc[:, 1] / Pc[:, 2] + K.cy).astype(int)
        if np.all(np.abs(depth[v, u] - Pc[:, 2]) < tol):
            out.add(mid)
    return out


def _stats(x):
    x = np.asarray(x, float)
    if len(x) == 0:
        return {"median": None, "mean": None, "p95": None, "max": None}
    return {"median": round(float(np.median(x)), 3), "mean": round(float(x.mean()), 3),
            "p95": round(float(np.percentile(x, 95)), 3), "max": round(float(x.max()), 3)}


def _ratio(a, b):
    """a / b, or None where either is missing or b is 0."""
    if a is None or b is None or b == 0:
        return None
    return round(a / b, 2)


class _Model:
    """One camera model's noise, its own random stream and what its scans measured."""

    def __init__(self, name, seed):
        from cell.sim_twin.camera import noise_model
        self.name, self.noise, self.rng = name, noise_model(name), np.random.default_rng(seed)
        self.err = {k: [] for k in ERRORS}
        self.length_signed, self.conf, self.failures = [], [], []
        self.visible = self.detected = self.missing = self.extra = self.n_frames = 0
        self.t_pipe = 0.0

    def scan(self, k, cam, poses, renders, truth, cfg, direct):
        """Scan one scene's renders with this model's noise; None if the scan failed."""
        from cell.perception import PerceptionError, compare, scan_detailed
        from cell.perception.rendered import rendered_source
        cam.noise, cam.rng = self.noise, self.rng
        sources = [(rendered_source(cam, T, realsense=not direct, render=r), T) for T, r in zip(poses, renders)]
        try:
            res = scan_detailed(sources, cfg, expected_blocks=[b.marker_id for b in truth.blocks])
        except PerceptionError as e:
            self.failures.append({"scene": k, "error": str(e)})
            res = None
        finally:
            for s, _ in sources:
                s.close()
        for (T, (_, depth)), seen in zip(zip(poses, renders), res.views if res else [[]] * len(poses)):
            vis = visible_markers(cam, T, depth)
            self.visible += len(vis)
            self.detected += len(vis & set(seen))
        if res is None:
            self.missing += len(truth.blocks)
            return None
        tm = res.timing
        self.t_pipe += tm["median_s"] + tm["process_s"] + tm["fuse_s"]
        self.n_frames += tm["frames"]
        rep = compare(res.scene, truth)
        rep["blocks"] = [b for b in rep["blocks"] if not b.get("extra")]
        self.extra += len(res.scene.blocks) - len(rep["blocks"])
        self.missing += len(rep["missing"])
        for b in rep["blocks"]:
            for key in ("centre_mm", "angle_deg", "length_mm"):
                self.err[key].append(b[key])
            self.length_signed.append(b["length_signed_mm"])
            self.conf.append(b["confidence"])
        self.err["gap_mm"].append(rep["gap_mm"])
        return rep

    def summary(self, scenes, views):
        fps = self.n_frames / self.t_pipe if self.t_pipe > 0 else None
        conf = [c for c in self.conf if c is not None]
        s = {"noise": self.name, "blocks": len(self.err["centre_mm"]),
             **{k: _stats(v) for k, v in self.err.items()},
             "missing_blocks": self.missing, "extra_blocks": self.extra,
             "length_bias_mm": round(float(np.mean(self.length_signed)), 3) if self.length_signed else None,
             "confidence_min": round(float(min(conf)), 3) if conf else None,
             "detection_rate": round(self.detected / self.visible, 4) if self.visible else None,
             "visible_markers": self.visible, "detected_markers": self.detected,
             "fps": round(fps, 1) if fps else None,
             "view_latency_ms": round(1000 * self.t_pipe / max(1, scenes - len(self.failures)) / views, 1),
             "failures": self.failures}
        s["meets_goals_max"] = bool(
            not self.failures and not self.missing and s["fps"] is not None and s["fps"] >= GOALS["fps"]
            and s["detection_rate"] is not None and s["detection_rate"] >= GOALS["detection"]
            and all(s[k]["max"] is not None and s[k]["max"] <= GOALS[k] for k in ERRORS))
        return s


def _scene_line(rep):
    if rep is None:
        return "scan failed"
    if not rep["blocks"]:
        return f"no blocks, gap {rep['gap_mm']:.2f} mm"
    worst = max(rep["blocks"], key=lambda b: b["centre_mm"])
    return (f"worst {worst['id']}: centre {worst['centre_mm']:.2f} mm, max angle "
            f"{max(b['angle_deg'] for b in rep['blocks']):.2f} deg, max length "
            f"{max(b['length_mm'] for b in rep['blocks']):.2f} mm, gap {rep['gap_mm']:.2f} mm"
            + (f", missing {len(rep['missing'])}" if rep["missing"] else ""))


def _print_table(clean, noisy):
    """The two models side by side (noisy None: the clean one alone)."""
    cols = [clean] + ([noisy] if noisy else [])
    head = f"{'':22s}" + "".join(f"{c['noise']:>12s}" for c in cols) + (f"{'ratio':>9s}" if noisy else "")
    print(head)
    for key in ERRORS:
        for stat in ("median", "p95", "max"):
            vals = [c[key][stat] for c in cols]
            row = f"{key + ' ' + stat:22s}" + "".join(f"{'-' if v is None else v:>12}" for v in vals)
            if noisy:
                r = _ratio(vals[1], vals[0])
                row += f"{'-' if r is None else f'{r}x':>9s}"
            print(row + (f"   (goal max <= {GOALS[key]})" if stat == "max" else ""))
    for key in ("missing_blocks", "extra_blocks", "detection_rate", "fps"):
        print(f"{key:22s}" + "".join(f"{'-' if c[key] is None else c[key]:>12}" for c in cols))
    print(f"{'failures':22s}" + "".join(f"{len(c['failures']):>12d}" for c in cols))


def run(args) -> int:
    """Long: one benchmark's steps in order (scenes, renders, scans per model, errors), validated first."""
    from cell.core.errors import UsageError
    from cell.core.tasks import sample_task
    from cell.perception import PerceptionConfig
    from cell.perception.camera import D435_COLOUR
    from cell.sim_twin.camera import TwinCamera, scan_poses
    from cell.sim_twin.world import REFERENCE, World

    if args.scenes < 1:
        raise UsageError("--scenes: at least 1")
    cfg = PerceptionConfig()
    if args.frames is not None:
        if args.frames < 1:
            raise UsageError("--frames: at least 1")
        cfg.median_frames = args.frames
    rng = np.random.default_rng(args.seed)
    world = World(None, REFERENCE, full=True, seed=args.seed)
    names = [CLEAN] + ([args.noise] if args.noise != CLEAN else [])
    models = [_Model(name, args.seed) for name in names]
    cam = TwinCamera(world, D435_COLOUR, noise=models[-1].noise, dictionary=cfg.dictionary,
                     marker_size=cfg.marker_size, seed=args.seed)
    poses = scan_poses()
    t_render = 0.0
    t_start = time.perf_counter()
    from cell.core.progress import Progress
    try:
        with Progress("bench perception", args.scenes, "scenes") as bar:
            for k in range(args.scenes):
                truth = sample_task(rng)
                world.load_scene(truth)
                truth = world.read_scene()
                t0 = time.perf_counter()
                renders = [cam.render(T) for T in poses]
                t_render += time.perf_counter() - t0
                reps = [m.scan(k, cam, poses, renders, truth, cfg, args.direct) for m in models]
                if not args.json:
                    print(f"scene {k:3d}: {len(truth.blocks)} blocks, gap {truth.gap * 100:5.1f} cm | "
                          + " | ".join(f"{m.name}: {_scene_line(r)}" for m, r in zip(models, reps)), flush=True)
                bar.update()
    finally:
        cam.close()
        world.close()
    views = len(poses)
    sums = [m.summary(args.scenes, views) for m in models]
    clean, noisy = sums[0], (sums[1] if len(sums) > 1 else None)
    head = {"bench": "perception", "scenes": args.scenes, "seed": args.seed,
            "path": "direct" if args.direct else "software_device", "frames_per_view": cfg.median_frames,
            "views": views}
    summary = {**head, **(noisy or clean)}
    if noisy:
        summary["clean"] = clean
        summary["ratio"] = {k: {s: _ratio(noisy[k][s], clean[k][s]) for s in ("median", "p95")} for k in ERRORS}
    summary["render_s_per_view"] = round(t_render / (args.scenes * views), 3)
    summary["wall_s"] = round(time.perf_counter() - t_start, 1)
    summary["goals"] = GOALS
    if not args.json:
        _print_table(clean, noisy)
    print(json.dumps(summary))
    return 0
