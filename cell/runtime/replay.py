"""Reading recordings back: `read_recording(path) -> Recording`, summaries, timelines, twin replay.

The reader is tolerant: it walks the file record by record (not through the summary at the
end), so a recording cut short by a crash gives every message of every chunk that reached
the disk, and `Recording.problem` says what was wrong (truncated, a corrupt chunk skipped).
"""
from __future__ import annotations

import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field

from mcap.exceptions import EndOfFile
from mcap.records import Channel, Chunk, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk

from cell.core.errors import UsageError
from cell.core.messages import (
    EStop,
    FrameSetMsg,
    Instruction,
    LogMsg,
    MessageError,
    SceneMsg,
    Status,
    TrajectoryMsg,
    Verdict,
    decode,
)

MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Recorded:
    key: str            # the bus key (MCAP topic)
    t: float            # log time, s since the epoch
    msg: object         # the decoded cell message


@dataclass
class Recording:
    path: str
    metadata: dict = field(default_factory=dict)     # name -> {key: value}, as written
    messages: list = field(default_factory=list)     # [Recorded], in file order
    channels: Counter = field(default_factory=Counter)   # topic -> messages (every channel)
    schemas: dict = field(default_factory=dict)      # topic -> schema name
    complete: bool = False                           # the footer was reached
    problem: str | None = None                       # why it is not complete, in words
    undecodable: int = 0

    @property
    def run(self) -> dict:
        """The "run" metadata with JSON values decoded (task, policy, config, versions, seed)."""
        out = {}
        for k, v in self.metadata.get("run", {}).items():
            try:
                out[k] = json.loads(v)
            except (TypeError, ValueError):
                out[k] = v
        return out

    def of(self, cls) -> list:
        return [r for r in self.messages if isinstance(r.msg, cls)]

    @property
    def initial_scene(self):
        """The first recorded Scene (cell.core.scene.Scene), or None."""
        scenes = self.of(SceneMsg)
        return scenes[0].msg.to_scene() if scenes else None

    @property
    def final_scene(self):
        scenes = self.of(SceneMsg)
        return scenes[-1].msg.to_scene() if scenes else None

    @property
    def start(self) -> float | None:
        return min((r.t for r in self.messages), default=None)

    @property
    def duration(self) -> float:
        return (max(r.t for r in self.messages) - self.start) if self.messages else 0.0


def read_recording(path) -> Recording:
    """Everything readable in an MCAP recording. UsageError if the file is missing or is not
    MCAP at all; a damaged one returns what could be read, with `problem` set."""
    path = str(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise UsageError(f"replay: {path}: no such file") from None
    except OSError as e:
        raise UsageError(f"replay: {path}: {e.strerror}") from None
    with f:
        if f.read(len(MAGIC)) != MAGIC:
            raise UsageError(f"replay: {path} is not an MCAP recording")
        f.seek(0)
        rec = Recording(path)
        _read_into(rec, f)
    return rec


def _read_into(rec: Recording, f):
    channels, schemas, bad_chunks = {}, {}, 0
    size = os.fstat(f.fileno()).st_size
    reader = StreamReader(f, emit_chunks=True, validate_crcs=False, record_size_limit=1 << 30)

    orphans = []

    def message(ch, r):
        rec.channels[ch.topic] += 1
        if ch.message_encoding == "json":
            try:
                rec.messages.append(Recorded(ch.topic, r.log_time / 1e9, decode(r.data)))
            except MessageError:
                rec.undecodable += 1

    def take(r):
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            channels[r.id] = r
            rec.schemas[r.topic] = schemas[r.schema_id].name if r.schema_id in schemas else ""
        elif isinstance(r, McapMessage):
            ch = channels.get(r.channel_id)
            if ch is None:   # its channel was in a corrupt chunk: the summary may repeat it
                orphans.append(r)
            else:
                message(ch, r)
        elif isinstance(r, Metadata):
            rec.metadata[r.name] = dict(r.metadata)
        elif isinstance(r, Footer):
            rec.complete = True

    it = reader.records
    while True:
        try:
            r = next(it)
        except StopIteration:
            break
        except Exception as e:  # a torn or corrupt record: EndOfFile, struct, length-limit errors
            at = f.tell()
            rec.problem = ("truncated" if isinstance(e, EndOfFile) or at >= size
                           else f"corrupt record near byte {at} of {size} ({type(e).__name__})")
            break
        if isinstance(r, Chunk):
            try:
                inner = breakup_chunk(r, validate_crc=True)
            except Exception:
                bad_chunks += 1
                continue
            for x in inner:
                take(x)
        else:
            take(r)
    for r in orphans:
        if r.channel_id in channels:
            message(channels[r.channel_id], r)
    if orphans:
        rec.messages.sort(key=lambda m: m.t)
    if not rec.complete and rec.problem is None:
        rec.problem = "truncated"
    if bad_chunks:
        rec.problem = (rec.problem + "; " if rec.problem else "") + f"{bad_chunks} corrupt chunk(s) skipped"


# -- summary and timeline ---------------------------------------------------------------------------
def designer_of(source: str) -> str:
    """Which designer gave an instruction, from its `source`: "search-k16+scripted (anchor)" ->
    "policy rollout", "(scripted)" -> "scripted plan", "(search)" -> "policy search"; the others
    ("policy", "scripted", "cover") as they are."""
    part = source[source.find("(") + 1:source.rfind(")")] if "(" in source else source
    return {"anchor": "policy rollout", "scripted": "scripted plan" if "(" in source else "scripted",
            "search": "policy search"}.get(part.split(" ")[0], part)


def designer_counts(instructions) -> dict:
    """{designer: moves} over instructions (done ones left out), commonest first."""
    import collections
    c = collections.Counter(designer_of(m.source) for m in instructions if not m.done)
    return dict(c.most_common())


def summary(rec: Recording) -> dict:
    stages = list(dict.fromkeys(r.msg.stage for r in rec.of(Status)))     # in order of first appearance
    verdicts = rec.of(Verdict)
    final = verdicts[-1].msg if verdicts else None
    return {"file": rec.path, "complete": rec.complete, "problem": rec.problem,
            "duration_s": round(rec.duration, 3), "messages": sum(rec.channels.values()),
            "channels": dict(sorted(rec.channels.items())), "stages": stages,
            "final_verdict": None if final is None else {"success": final.success, "step": final.step},
            "undecodable": rec.undecodable, "designers": designer_counts(m.msg for m in rec.of(Instruction)),
            **({"perception": p} if (p := perception(rec)) else {})}


_ERRORS = (("centre_mm", "centre_mm"), ("angle_deg", "angle_deg"), ("length_mm", "length_mm"))
_MAXES = {"centre_mm": "max_centre_mm", "angle_deg": "max_angle_deg", "length_mm": "max_length_mm"}


def _r(x):
    return None if x is None else round(float(x), 3)


def _stats(xs, *which) -> dict:
    import numpy as np
    xs = [float(x) for x in xs if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)]
    get = {"max": lambda: max(xs), "median": lambda: float(np.median(xs)), "p95": lambda: float(np.percentile(xs, 95))}
    return {w: _r(get[w]()) if xs else None for w in which}


def _perceived(m: SceneMsg) -> bool:
    meta = m.scene.get("meta") or {}
    return m.stage == "scan" and (m.source == "perception" or "perception_vs_truth" in meta or "confidence" in meta)


def perception(rec: Recording) -> dict | None:
    """What the camera saw, per scan (design step): captures (FrameSetMsg) and, for a perception
    scan that carries them, its blocks, lowest confidence and its error against the truth
    (scene.meta "perception_vs_truth": cell.perception.compare.compare()'s dict — per block
    centre (mm), angle (deg), length (mm), missing blocks — or only its maxima); with totals
    over every block of every scan (median, p95, max). None where the recording has neither."""
    frames = rec.of(FrameSetMsg)
    scans, scan_step = {}, None           # step -> the last perception scan of that step
    for r in rec.messages:
        m = r.msg
        if isinstance(m, Status) and m.stage == "scan":
            scan_step = m.step
        elif isinstance(m, SceneMsg) and _perceived(m):
            meta = m.scene.get("meta") or {}
            step = meta.get("step", scan_step)
            try:
                step = int(step) if step is not None else (frames[-1].msg.step if frames else 0)
            except (TypeError, ValueError):
                step = 0
            scans[step] = m
    if not frames and not scans:
        return None
    captures = Counter(int(r.msg.step) for r in frames)
    rows, every = [], {name: [] for name, _ in _ERRORS}
    maxes = {name: [] for name, _ in _ERRORS}
    missing_total = 0
    for step in sorted(set(captures) | set(scans)):
        row = {"step": step, "captures": captures.get(step, 0)}
        m = scans.get(step)
        if m is not None:
            meta = m.scene.get("meta") or {}
            conf = meta.get("confidence") if isinstance(meta.get("confidence"), dict) else {}
            conf = [v for v in conf.values() if isinstance(v, (int, float)) and not isinstance(v, bool)]
            row.update(source=m.source, blocks=len(m.scene.get("blocks", [])),
                       confidence_min=_r(min(conf)) if conf else None)
            pvt = meta.get("perception_vs_truth")
            if isinstance(pvt, dict):
                blocks = [b for b in pvt.get("blocks", []) if isinstance(b, dict)]
                matched = [b for b in blocks if not b.get("extra")]
                for name, field_ in _ERRORS:
                    vals = [b.get(field_) for b in matched]
                    st = _stats(vals, "max", "median")
                    if st["max"] is None and _MAXES[name] in pvt:   # only the maxima were kept
                        st["max"] = _r(pvt[_MAXES[name]])
                    row[name] = st
                    every[name] += [v for v in vals if v is not None]
                    if st["max"] is not None:
                        maxes[name].append(st["max"])
                missing = sorted(pvt.get("missing", []) or [])
                row["missing"] = missing
                row["extra"] = sorted(b.get("id") for b in blocks if b.get("extra"))
                if "gap_mm" in pvt:
                    row["gap_mm"] = _r(pvt["gap_mm"])
                missing_total += len(missing)
        rows.append(row)
    totals = {"scans": len(scans), "captures": len(frames),
              "compared": sum(1 for r in rows if "centre_mm" in r), "missing": missing_total}
    for name, _ in _ERRORS:
        st = _stats(every[name], "median", "p95", "max")
        if maxes[name]:
            st["max"] = _r(max(maxes[name]))
        totals[name] = st
    return {"scans": rows, "totals": totals}


def timeline(rec: Recording) -> list:
    """[(seconds from the start, kind, text)] for status, instruction, verdict, e-stop and
    warning/error log events."""
    t0 = rec.start or 0.0
    out = []
    for r in rec.messages:
        m, text = r.msg, None
        if isinstance(m, Status):
            text = f"{m.stage} step {m.step}" + (f": {m.detail}" if m.detail else "")
        elif isinstance(m, Instruction):
            text = ("done" if m.done else
                    f"step {m.step}: block {m.block_id} -> y {m.y:.3f} z {m.z:.3f} theta {m.theta:+.2f} ({m.source})")
        elif isinstance(m, Verdict):
            text = f"step {m.step}: {'success' if m.success else 'no bridge'}"
        elif isinstance(m, EStop):
            text = m.reason
        elif isinstance(m, LogMsg) and (m.level.lower() in ("warning", "warn", "error", "fatal")
                                        or m.source == "designer"):   # its re-designs, at any level
            text = f"{m.level}: {m.text}" + (f" [{m.source}]" if m.source else "")
        if text is not None:
            out.append((round(r.t - t0, 3), m.KIND, text))
    return out


# -- re-driving the twin ------------------------------------------------------------------------------
def replay_in_twin(rec: Recording) -> dict:
    """Rebuild the full twin from the recorded initial scene (the run's task: the twin's truth,
    not the perceived one), replay the recorded arm commands — every executed trajectory
    (pick-and-place segments with their gripper actions) or teleport — and report how far the
    blocks end from the last recorded scene (cm)."""
    from cell.core.scene import Scene
    from cell.drivers.base import execute_plan
    from cell.drivers.twin import TwinArm
    from cell.planner.service import ExecutablePlan
    from cell.sim_twin.world import PROFILES, REFERENCE, World
    task = rec.run.get("task")
    # the physics the run had: recordings from before the TWIN profile name none (REFERENCE)
    profile = PROFILES.get(rec.run.get("physics"), REFERENCE)
    scene = Scene.from_dict(task) if isinstance(task, dict) else rec.initial_scene
    if scene is None:
        raise UsageError(f"replay: {rec.path} holds no scene to build the twin from")
    executed = {r.msg.step for r in rec.of(Status) if r.msg.stage == "verify"}   # verify follows a done execute
    trajs = [r.msg for r in rec.of(TrajectoryMsg) if r.msg.ok and r.msg.step in executed]
    world = World(scene, profile, full=True)
    arm = None
    try:
        for msg in trajs:
            if msg.mode == "teleport":
                i, y, z, th = msg.target
                world.teleport(int(i), (1.3, y, z), (math.sin(th / 2), 0.0, 0.0, math.cos(th / 2)))
                world.settle()
                continue
            if arm is None:
                arm = TwinArm(world)
                arm.connect()
            execute_plan(arm, ExecutablePlan(msg))
        twin = world.read_scene()
    finally:
        world.close()
    final = rec.final_scene
    recorded = {b.id: b.pos for b in final.blocks}
    div = {b.id: 100 * math.dist(b.pos, recorded[b.id]) for b in twin.blocks if b.id in recorded}
    return {"commands": len(trajs), "max_divergence_cm": round(max(div.values(), default=0.0), 2),
            "divergence_cm": {str(k): round(v, 2) for k, v in div.items()}}
