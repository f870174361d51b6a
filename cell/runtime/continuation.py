"""`cell build --continue RECORDING`: go on with a half-built bridge after a fault (exit 3) and an
operator's clear, or after Ctrl-C. The task, the designer and the policy come from the
recording; the table is scanned as it stands and must match the recording's last scene; the
blocks already in place stay there (the designer moves only the others); the new recording
names the one it continues.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cell.core.errors import UsageError
from cell.core.scene import Scene

PLACED_MM = 10.0          # a block this far from its slot was put somewhere by the recorded build
MATCH_MM = 20.0           # the table as scanned now: every block within this of where it was last seen
LENGTH_MM, GAP_MM = 10.0, 10.0  # a fresh first-scan length: a pillar is measured from its side
PENDING_MM = MATCH_MM + 30.0      # the block of the move that was under way: the planner may have moved
                                  # its target up to 3 cm (planner/repair.py), and it settles


@dataclass
class Continuation:
    path: str
    task: Scene                     # the recorded task as it started
    last: Scene                     # the table as the recording last saw it
    placed: list = field(default_factory=list)   # block ids already in place (set from the first scan)
    pending: object = None          # the last instruction sent after the last scan: its block may have landed
    designer: str = "search"
    policy: str | None = None
    seed: int = 0
    low_level: str = "motion"
    arm: str = "twin"
    executed: bool = False          # the pending instruction's execution had begun when the build stopped

    @property
    def start(self) -> Scene:
        """The scene the continued build's twin starts from, before the first scan: the last one
        scanned, with the block of a move that had begun at its target (the arm stopped at or
        after the release, or holding it there). The twin the safety gate dry-runs the first
        scan's motions on must hold that block where the arm may have left it, not in its slot."""
        if self.pending is None or not self.executed:
            return self.last
        from cell.runtime.scanner import Scanner
        return Scanner.expect(self.last, self.pending)


def read_continuation(path: str) -> Continuation:
    """The recording's task, last scene and designer, or UsageError saying what is missing."""
    import os

    from cell.core.messages import SceneMsg
    from cell.runtime.replay import read_recording
    if not os.path.isfile(path):
        raise UsageError(f"--continue {path}: no such recording")
    try:
        rec = read_recording(path)
    except UsageError as e:
        raise UsageError(f"--continue {path}: {str(e).split(': ', 2)[-1]}") from None
    run = rec.run
    if "task" not in run:
        raise UsageError(f"--continue {path}: not a build's recording (no task in its metadata)")
    try:
        task = Scene.from_dict(run["task"])
    except Exception as e:
        raise UsageError(f"--continue {path}: its task does not read ({e})") from None
    from cell.core.messages import Instruction
    scans = [r for r in rec.of(SceneMsg) if r.msg.stage == "scan"]
    if not scans:
        raise UsageError(f"--continue {path}: holds no scanned scene to continue from")
    last = scans[-1].msg.to_scene()
    later = [r.msg for r in rec.of(Instruction) if r.t >= scans[-1].t and not r.msg.done]
    from cell.core.messages import Status
    executed = bool(later) and any(r.msg.stage == "execute" and r.msg.step == later[-1].step and r.t >= scans[-1].t
                                   for r in rec.of(Status))
    placed = placed_in(task, last)
    designer = str(run.get("designer") or "search")
    if designer == "scripted":
        designer = "search"            # the scripted plan would move placed blocks; the search keeps them
    return Continuation(path, task, last, placed, later[-1] if later else None, designer,
                        run.get("policy_path") or None, int(run.get("seed") or 0),
                        str(run.get("low_level") or "motion"), str(run.get("arm") or "twin"), executed)


def placed_in(task: Scene, scene: Scene) -> list:
    """Ids of the blocks `scene` shows away from where `task` started them: put there by a build."""
    start = {b.id: np.asarray(b.pos) for b in task.blocks}
    return [b.id for b in scene.blocks
            if b.id in start and 1000 * float(np.linalg.norm(np.asarray(b.pos) - start[b.id])) > PLACED_MM]


def check_matches(recorded: Scene, seen: Scene, pending=None) -> None:
    """UsageError naming what differs between the recording's last scene and the table as the
    camera sees it now (another task, or blocks moved since). `pending`: the instruction the
    recorded build was carrying out when it stopped; its block may be at its target instead."""
    from cell.core.scene import CLIFF_X
    diffs = []
    if len(recorded.blocks) != len(seen.blocks):
        diffs.append(f"{len(seen.blocks)} blocks seen, the recording has {len(recorded.blocks)}")
    if abs(recorded.gap - seen.gap) * 1000 > GAP_MM:
        diffs.append(f"gap {seen.gap:.3f} m seen, {recorded.gap:.3f} m recorded")
    seen_by = {b.id: b for b in seen.blocks}
    for b in recorded.blocks:
        s = seen_by.get(b.id)
        if s is None:
            diffs.append(f"block {b.id} not seen")
            continue
        if abs(s.length - b.length) * 1000 > LENGTH_MM:
            diffs.append(f"block {b.id} is {s.length:.3f} m long, recorded {b.length:.3f} m")
        d = 1000 * math.dist(s.pos, b.pos)
        limit = MATCH_MM
        if pending is not None and b.id == pending.block_id:
            d = min(d, 1000 * math.dist(s.pos, (CLIFF_X, pending.y, pending.z)))
            limit = PENDING_MM
        if d > limit:
            where = " or from where its last move was taking it" if limit == PENDING_MM else ""
            diffs.append(f"block {b.id} is {d:.0f} mm from where the recording last saw it{where}")
    if diffs:
        raise UsageError("--continue: the table is not the recording's: " + "; ".join(diffs[:4])
                         + (f" (and {len(diffs) - 4} more)" if len(diffs) > 4 else ""))
