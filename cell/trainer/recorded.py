"""Training material from the cell's own recordings (offline retraining).

* tasks: the initial scene of every recorded run (perceived or ground-truth lengths, gap, poses);
* restart states: scenes recorded right before something went wrong — a plan that failed, a
  fault, the last scans of a run that ended without a verified bridge — to seed the PMR store
  at a high priority, so training practises where the cell struggled.

A corrupt recording is skipped with a warning; one written with other message-schema versions
is refused by name and version.
"""
from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cell.core.errors import UsageError
from cell.core.messages import KINDS, LogMsg, SceneMsg, Verdict
from cell.core.scene import Scene, SceneError

LAST_SCANS = 3


@dataclass
class RecordedSet:
    tasks: list = field(default_factory=list)          # Scene per run (initial)
    restarts: list = field(default_factory=list)       # Scene right before a failure
    files: list = field(default_factory=list)          # {"file", "sha256", "tasks", "restarts"}
    skipped: list = field(default_factory=list)        # (file, reason)


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _unsupported_versions(path) -> set:
    """(kind, version) pairs in the file this build cannot read."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    bad = set()
    try:
        with open(path, "rb") as f:
            for r in StreamReader(f, validate_crcs=False).records:
                if isinstance(r, Message):
                    try:
                        env = json.loads(r.data)
                    except (ValueError, UnicodeDecodeError):
                        continue
                    cls = KINDS.get(env.get("kind")) if isinstance(env, dict) else None
                    if cls is not None and env.get("v") != cls.VERSION:
                        bad.add((env.get("kind"), env.get("v")))
    except Exception:
        pass
    return bad


def read_run(path, meta: dict | None = None):
    """-> (initial Scene, [restart Scenes]) of one recording; raises ValueError with the reason.
    `meta`, when given, gets the recording's cell [tasks] table (key "tasks")."""
    from cell.runtime.replay import read_recording
    try:
        rec = read_recording(path)
    except UsageError as e:
        raise ValueError(str(e)) from None
    scans = [r for r in rec.messages if isinstance(r.msg, SceneMsg) and r.msg.stage == "scan"]
    if not scans:
        bad = _unsupported_versions(path)
        if bad:
            names = ", ".join(f"'{k}' v{v}" for k, v in sorted(bad, key=str))
            raise ValueError(f"written with message schema versions this build does not read: {names}")
        raise ValueError(rec.problem or "no scene was recorded")
    # a perceived scene can put two blocks a few mm into each other: that scan is left out (it
    # would not load in the env); without a valid first scan there is no task to learn from
    valid = []
    for r in scans:
        try:
            valid.append((r.t, r.msg.to_scene().validate()))
        except SceneError as e:
            if r is scans[0]:
                raise ValueError(f"a recorded scene is invalid: {e}") from None
    times, scenes = [t for t, _ in valid], [s for _, s in valid]
    trouble = [r.t for r in rec.messages if isinstance(r.msg, LogMsg) and r.msg.level in ("warning", "error", "fatal")]
    restarts = []
    for t_bad in trouble:           # the last scan before each plan failure or fault
        before = [k for k, t in enumerate(times) if t <= t_bad]
        if before:
            restarts.append(scenes[before[-1]])
    verdicts = [r.msg for r in rec.messages if isinstance(r.msg, Verdict)]
    if not (verdicts and verdicts[-1].success):
        restarts += scenes[-LAST_SCANS:]
    if meta is not None:
        meta["tasks"] = _recorded_tasks(rec.run)
    return scenes[0], restarts


def _recorded_tasks(run: dict) -> dict:
    """The [tasks] table of the cell configuration a recording was made with ({} for the
    packaged tasks, and for recordings from before the cell config was recorded)."""
    t = (run or {}).get("cell_config", {}).get("tasks") or {}
    return {"lengths": t.get("lengths", []), "gap": t.get("gap", [])} if t.get("lengths") else {}


def _same_tasks(a: dict, b: dict) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def load_recordings(folder, flag: str = "--from-recordings", tasks: dict | None = None) -> RecordedSet:
    """The tasks and failure states of a folder's recordings; a skipped one is said once the set
    is usable (none usable: one line naming the first reason). `tasks`: the [tasks] table
    (lengths, gap; {} the packaged tasks) the recordings must have been made with; one made on
    another cell configuration is refused."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UsageError(f"{flag} {folder}: no such folder")
    out = RecordedSet()
    for path in sorted(folder.glob("*.mcap")):
        try:
            meta = {}
            task, restarts = read_run(path, meta)
        except ValueError as e:
            out.skipped.append((path.name, str(e)))
            continue
        if tasks is not None and not _same_tasks(meta["tasks"], tasks):
            theirs = meta["tasks"] or "the packaged tasks"
            raise UsageError(f"{flag} {folder}: {path.name} was recorded on another cell configuration "
                             f"(tasks {theirs}), not this training's ({tasks or 'the packaged tasks'})")
        out.tasks.append(task)
        out.restarts += restarts
        out.files.append(dict(file=path.name, sha256=sha256(path), tasks=1, restarts=len(restarts)))
    if not out.tasks:
        why = f"; {out.skipped[0][0]}: {out.skipped[0][1]}" if out.skipped else ""
        raise UsageError(f"{flag} {folder}: no usable recordings ({len(out.skipped)} skipped{why})")
    for name, why in out.skipped:
        print(f"skipping {name}: {why}", file=sys.stderr)
    return out


def as_task(scene: Scene) -> Scene:
    """A recorded initial scene as a training task: blocks in their own slots, at rest."""
    from cell.core.scene import make_scene
    t = make_scene([b.length for b in scene.blocks], scene.gap, scene.valley_y)
    for b, r in zip(t.blocks, scene.blocks):
        b.id, b.marker_id = r.id, r.marker_id
    t.meta = {"n": len(t.blocks), "gap": scene.gap, "recorded": True}
    return t


def restart_items(scenes, seed: int = 0):
    """World states, observations, skylines, gaps and Ns of scenes, for PMRStore.add_restart_states."""
    from cell.designer.mdp import pad_skyline
    from cell.designer.spec import observe
    from cell.sim_twin.world import FAST, World
    w = World(profile=FAST, seed=seed)
    states, obs, skies, gaps, ns = [], [], [], [], []
    for s in scenes:
        w.rebuild()
        w.load_scene(s)
        states.append(w.get_state())
        obs.append(observe(s))
        skies.append(pad_skyline(w.skyline()[0]))
        gaps.append(s.gap)
        ns.append(len(s.blocks))
    w.close()
    return states, np.stack(obs), np.stack(skies), np.array(gaps, np.float32), np.array(ns)
