"""`cell task`: sample a task, build the full twin (table, cliffs, blocks, xArm7), render a PNG."""
from __future__ import annotations

import os

from cell.cli.common import add_task_args, check_inputs, scene_from_args
from cell.core.paths import OUT
from cell.sim_twin.world import REFERENCE, Camera, World


def add_args(p):
    add_task_args(p)
    p.add_argument("--config", metavar="CELL.toml", help="draw the task from this cell config's [tasks] table")
    p.add_argument("--png", default=None, help="where to write the render (default out/task-SEED.png)")
    p.add_argument("--gui", action="store_true", help="open a PyBullet window")
    p.add_argument("--json", action="store_true", help="print the scene as JSON")


def run(args) -> int:
    import cv2
    check_inputs(args, outputs=("png",))
    scene = scene_from_args(args)
    world = World(scene, REFERENCE, full=True, gui=args.gui, seed=args.seed)
    rgb, _ = world.render(Camera(eye=(0.35, -0.35, 1.1), target=(1.25, 0.6, 0.05)))
    png = args.png or str(OUT / f"task-{args.seed}.png")
    os.makedirs(os.path.dirname(os.path.abspath(png)), exist_ok=True)
    cv2.imwrite(png, rgb[..., ::-1])
    if args.json:
        print(scene.to_json())
        return 0
    lens = ", ".join(f"{b.length * 100:.1f}" for b in scene.blocks)
    print(f"task: {len(scene.blocks)} blocks [{lens}] cm, gap {scene.gap * 100:.1f} cm, "
          f"valley centre y {scene.valley_y:.3f} m")
    print(f"render: {png}")
    return 0
