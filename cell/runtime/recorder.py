"""The recorder: every message under cell/<cell-id>/** into recordings/<YYYYmmdd-HHMMSS>-<cell-id>.mcap.

Channels:
* one per bus key, topic = the key (e.g. "cell/cell0/instruction"), message encoding json, the
  envelope {"v","kind","body"} exactly as sent, schema "cell.<Name>" (jsonschema, embedded);
* Foxglove well-known schemas (protobuf, embedded) a visualiser shows without plugins:
  /scene  foxglove.SceneUpdate   cliffs and blocks as cubes, the planned placement translucent
          (a perception scan's blocks coloured by confidence, red 0 .. green 1, where it has one)
  /tf     foxglove.FrameTransform the transform tree table -> base -> link1 .. link7 -> camera:
                                  at every camera capture (its joints, its time) and from the
                                  cell's ArmState at most `tf_hz` times a second (xArm7 FK and
                                  the configured hand-eye mount; arm_links= replaces the FK);
                                  also record_transforms
  /camera/colour      foxglove.CompressedImage   every FrameSetMsg's colour JPEG, as captured
  /camera/depth       foxglove.CompressedImage   its depth, 16-bit PNG in millimetres
  /camera/calibration foxglove.CameraCalibration its intrinsics (frame "camera", OpenCV axes)
  /camera foxglove.CompressedImage PNG/JPEG frames (record_image)
  /log    foxglove.Log            every LogMsg, and liveliness changes of components.
A FrameSetMsg's own JSON channel keeps everything but the two base64 images (emptied: they are
on /camera/colour and /camera/depth), so the images are stored once.
A metadata record "run" holds task, policy card, cell config, versions and seed.

Crash safety: the file is written without a user-space buffer, chunks are small (64 KB before
zstd) and the open chunk is closed at least every `flush_s` seconds, so a process killed with
-9 leaves a file whose written chunks read back (cell.runtime.replay reads such files tolerantly).
Thread-safe: zenoh delivers on its own threads, every write takes one lock.
"""
from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import math
import os
import platform
import re
import threading
import time
from datetime import datetime
from pathlib import Path

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from cell.core import paths, xarm7
from cell.core.geometry import inv, matrix_to_quat
from cell.core.messages import (
    ARM_STATE,
    KINDS,
    ArmState,
    FrameSetMsg,
    Instruction,
    LogMsg,
    Message,
    MessageError,
    SceneMsg,
    decode,
    key,
)

CHUNK_SIZE = 64 * 1024
FLUSH_S = 1.0
FRAME = "table"
TOPIC_SCENE, TOPIC_TF, TOPIC_CAMERA, TOPIC_LOG = "/scene", "/tf", "/camera", "/log"
TOPIC_COLOUR, TOPIC_DEPTH, TOPIC_CALIBRATION = "/camera/colour", "/camera/depth", "/camera/calibration"
BASE_FRAME, CAMERA_FRAME = "base", "camera"
LINKS = tuple(f"link{i}" for i in range(1, 8))         # F_1 .. F_7 (F_7: the flange)
TF_HZ = 10.0                                           # /tf from ArmState, at most this often
PACKAGES = ("bridge-cell", "eclipse-zenoh", "mcap", "mcap-protobuf-support", "foxglove-schemas-protobuf",
            "protobuf", "numpy", "pybullet", "torch")
_PEEK = re.compile(rb'^\{"v":(\d+),"kind":"([a-z_]+)"')   # the envelope Message.encode() writes
_CONVERTED = {"scene", "instruction", "log", "frames"}       # kinds with a Foxglove channel
_LEVELS = {"debug": Log.DEBUG, "info": Log.INFO, "warning": Log.WARNING, "warn": Log.WARNING,
           "error": Log.ERROR, "fatal": Log.FATAL}


def proto_schema(cls) -> tuple:
    """(schema encoding, bytes) of a protobuf message class: its FileDescriptorSet, as MCAP and
    the Foxglove WebSocket protocol both carry it."""
    return SchemaEncoding.Protobuf, build_file_descriptor_set(message_class=cls).SerializeToString()


def recording_path(cell_id: str, folder=None, now: datetime | None = None, claim: bool = False) -> Path:
    """recordings/<date>-<time>-<cell>[-k].mcap, the first name not taken. claim=True creates it
    (O_EXCL), so two recorders started in the same second never get the same file."""
    folder = Path(folder) if folder is not None else paths.RECORDINGS
    stem = f"{(now or datetime.now()).strftime('%Y%m%d-%H%M%S')}-{cell_id}"
    if claim:
        folder.mkdir(parents=True, exist_ok=True)
    for n in range(1_000_000):
        path = folder / (f"{stem}-{n}.mcap" if n else f"{stem}.mcap")
        if not claim:
            if not path.exists():
                return path
            continue
        try:
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"{folder}: no free recording name for {stem}")


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


class _Unbuffered:
    """The mcap Writer wraps raw files in a BufferedWriter; this is not one, so every record
    it writes goes to the OS at once (a killed process loses only the chunk still open)."""

    def __init__(self, path):
        self._f = open(path, "wb", buffering=0)

    def write(self, data):
        view, n = memoryview(data), 0
        while n < len(view):
            n += self._f.write(view[n:])
        return n

    def tell(self):
        return self._f.tell()

    def flush(self):
        pass

    def close(self):
        self._f.close()


class Recorder:
    """Recorder(bus).start() ... close(); or write(msg, key) directly without a bus."""

    def __init__(self, bus=None, path=None, *, cell_id: str | None = None, run: dict | None = None,
                 chunk_size: int = CHUNK_SIZE, flush_s: float = FLUSH_S, foxglove: bool = True,
                 arm_links=None, config=None, tf_hz: float = TF_HZ, sinks=()):
        """run: metadata (task, policy, config, seed, ...; values JSON-encoded if not str);
        arm_links: optional q -> [(link name, pos, quat xyzw)] in the table frame, recorded on /tf
        from ArmState instead of the xArm7 FK tree; config: the cell config whose
        camera.hand_eye places the camera on the flange (None: load_config()'s default);
        tf_hz: the most /tf updates a second from the cell's ArmState (0: none); sinks: more
        places every channel and message goes, as written here (runtime/live.py's LiveView:
        sink.channel(topic, schema name, schema encoding, schema bytes, message encoding) -> a
        handle with .log(data, t_ns))."""
        self.bus = bus
        self.cell_id = cell_id or (bus.cell_id if bus is not None else "cell0")
        self.path = Path(path) if path is not None else recording_path(self.cell_id, claim=True)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.foxglove = foxglove
        self.arm_links = arm_links
        self.config = config
        self._mount = None              # T_flange_cam, from config.camera.hand_eye on first use
        self._arm_key = key(self.cell_id, ARM_STATE)
        self._tf_period_ns = int(1e9 / tf_hz) if tf_hz and tf_hz > 0 else None
        self._tf_next = 0               # log time (ns) from which an ArmState gives /tf again
        self._tf_lock = threading.Lock()
        self.count = 0
        self.bytes = 0
        self.cpu_s = 0.0                # CPU seconds spent in the recorder's own code (all its threads)
        self._cpu_lock = threading.Lock()
        self.undecodable = 0
        self._lock = threading.Lock()
        self._file = _Unbuffered(self.path)
        self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="bridge-cell recorder")
        self._schemas: dict = {}        # schema name -> id
        self._channels: dict = {}       # (topic, schema name) -> id
        self.sinks = list(sinks)
        self._sink_channels: dict = {}  # channel id -> [each sink's handle]
        self._blocks: dict = {}         # block id -> length, from the last scene (for the plan cube)
        self._closed = False
        self._subs: list = []
        meta = {"cell_id": self.cell_id, "versions": versions(), "started": datetime.now().isoformat()}
        meta.update(run or {})
        self._w.add_metadata("run", {k: v if isinstance(v, str) else json.dumps(v, default=str)
                                     for k, v in meta.items()})
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, args=(flush_s,), daemon=True,
                                         name="recorder-flush")
        self._flusher.start()

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> "Recorder":
        """Subscribe to cell/<id>/** and watch liveliness on the bus given at construction."""
        if self.bus is None:
            raise ValueError("Recorder.start needs a bus")
        self._subs.append(self.bus.subscribe("**", self._on_sample, raw=True))
        self._subs.append(self.bus.watch_alive(self._on_alive))
        return self

    def close(self):
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []
        self._stop.set()
        with self._lock:
            if not self._closed:
                self._closed = True
                self._w.finish()
                self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _flush_loop(self, every):
        while not self._stop.wait(every):
            c0 = time.thread_time()
            with self._lock:
                if self._closed:
                    return
                self._w.flush()
            self._spent(c0)

    def _spent(self, c0: float):
        dt = time.thread_time() - c0
        with self._cpu_lock:
            self.cpu_s += dt

    # -- writing -----------------------------------------------------------------------------------
    def _on_sample(self, data: bytes, k: str):
        c0 = time.thread_time()
        try:
            self._record_sample(data, k)
        finally:
            self._spent(c0)

    def _record_sample(self, data: bytes, k: str):
        # fast path: a message needing no Foxglove conversion is recorded as sent once its
        # envelope names a known kind and version (the body is decoded on replay)
        m = _PEEK.match(data)
        cls = KINDS.get(m.group(2).decode()) if m else None
        if cls is not None and int(m.group(1)) == cls.VERSION and not self._converts(cls.KIND, k):
            return self._write(cls.SCHEMA, cls, k, data, time.time_ns(), ())
        try:
            msg = decode(data)
        except MessageError:
            self.undecodable += 1
            return
        self.write(msg, k, data=data)

    def _converts(self, kind: str, k: str) -> bool:
        return self.foxglove and (kind in _CONVERTED or (kind == "arm_state" and self._tf_due(k, time.time_ns())))

    def _tf_due(self, k: str, t_ns: int, claim: bool = False) -> bool:
        """Whether an ArmState on key k at log time t_ns gives /tf (only the cell's own arm key,
        at most tf_hz a second); claim: it will, so the next one waits a period."""
        if self._tf_period_ns is None or k != self._arm_key or t_ns < self._tf_next:
            return False
        if claim:
            with self._tf_lock:
                if t_ns < self._tf_next:
                    return False
                self._tf_next = t_ns + self._tf_period_ns
        return True

    def mount(self):
        """T_flange_cam (4x4) of the config's camera.hand_eye."""
        if self._mount is None:
            from cell.core.config import HandEyeConfig, load_config
            if self.config is None:
                try:
                    self.config = load_config()
                except Exception:      # a broken default config must not stop the recording
                    self._mount = xarm7.mount_matrix(HandEyeConfig())
                    return self._mount
            self._mount = xarm7.mount_matrix(self.config.camera.hand_eye)
        return self._mount

    def _on_alive(self, component: str, alive: bool):
        self.write(LogMsg(level="info" if alive else "error",
                          text=f"{component} {'is alive' if alive else 'is gone'}", source="liveliness"),
                   key(self.cell_id, f"alive/{component}"))

    def write(self, msg: Message, k: str | None = None, t_ns: int | None = None, data: bytes | None = None):
        """Record one message on key k (default: the message's own key under this cell)."""
        t_ns = t_ns or time.time_ns()
        k = k or key(self.cell_id, msg.KEY)
        fox = self._foxglove_of(msg, t_ns, k) if self.foxglove else ()
        if isinstance(msg, FrameSetMsg) and fox:
            data = _without_images(msg, {topic for topic, _ in fox})   # the images are on their own topics
        data = data if data is not None else msg.encode()
        self._write(msg.SCHEMA, type(msg), k, data, t_ns, fox)

    def _write(self, schema: str, cls, k: str, data: bytes, t_ns: int, fox):
        with self._lock:
            if self._closed:
                return
            ch = self._channels.get((k, schema)) or self._channel(k, schema, lambda: self._json_schema(cls))
            self._w.add_message(ch, t_ns, data, t_ns)
            for h in self._sink_channels.get(ch, ()):
                h.log(data, t_ns)
            self.count += 1
            self.bytes += len(data)
            for topic, proto in fox:
                self._write_proto(topic, proto, t_ns)

    def record_transforms(self, links, t_ns: int | None = None, parent: str = FRAME):
        """links: [(child frame name, pos xyz, quat xyzw)], each relative to `parent`."""
        t_ns = t_ns or time.time_ns()
        protos = [(TOPIC_TF, _transform(name, pos, quat, parent, t_ns)) for name, pos, quat in links]
        with self._lock:
            for topic, proto in protos:
                self._write_proto(topic, proto, t_ns)

    def record_image(self, image, fmt: str = "png", frame_id: str = "camera", t_ns: int | None = None,
                     topic: str = TOPIC_CAMERA):
        """image: encoded PNG/JPEG bytes, or an HxWx3 uint8 RGB array (encoded here with OpenCV)."""
        t_ns = t_ns or time.time_ns()
        fmt = fmt.lower().replace("jpg", "jpeg")
        if not isinstance(image, (bytes, bytearray)):
            import cv2
            ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", image[..., ::-1])
            if not ok:
                raise ValueError(f"cannot encode the image as {fmt}")
            image = buf.tobytes()
        proto = CompressedImage(timestamp=_stamp(t_ns), frame_id=frame_id, data=bytes(image), format=fmt)
        with self._lock:
            self._write_proto(topic, proto, t_ns)

    # -- internals (called with the lock held) ------------------------------------------------------
    def _channel(self, topic, schema_name, schema_of, encoding=MessageEncoding.JSON):
        """The channel (topic, schema), registered on first use with schema_of() -> (schema
        encoding, schema bytes); every sink gets the same channel."""
        ch = self._channels.get((topic, schema_name))
        if ch is None:
            sid = self._schemas.get(schema_name)
            schema = schema_of() if sid is None or self.sinks else None     # built once per schema without sinks
            if sid is None:
                sid = self._schemas[schema_name] = self._w.register_schema(schema_name, *schema)
            ch = self._channels[(topic, schema_name)] = self._w.register_channel(topic, encoding, sid)
            self._sink_channels[ch] = [s.channel(topic, schema_name, *schema, encoding) for s in self.sinks]
        return ch

    @staticmethod
    def _json_schema(cls):
        return SchemaEncoding.JSONSchema, json.dumps(cls.json_schema()).encode()

    def _write_proto(self, topic, proto, t_ns):
        if self._closed:
            return
        name = type(proto).DESCRIPTOR.full_name
        ch = self._channel(topic, name, lambda: proto_schema(type(proto)), MessageEncoding.Protobuf)
        data = proto.SerializeToString()
        self._w.add_message(ch, t_ns, data, t_ns)
        for h in self._sink_channels.get(ch, ()):
            h.log(data, t_ns)

    def _foxglove_of(self, msg, t_ns, k=None) -> list:
        if isinstance(msg, SceneMsg):
            try:
                self._blocks = {int(b["id"]): float(b["length"]) for b in msg.scene.get("blocks", [])}
            except (KeyError, TypeError, ValueError):
                pass
            return [(TOPIC_SCENE, scene_update(msg.scene, t_ns))]
        if isinstance(msg, Instruction):
            return [(TOPIC_SCENE, plan_update(msg, self._blocks.get(msg.block_id, 0.20), t_ns))]
        if isinstance(msg, LogMsg):
            return [(TOPIC_LOG, Log(timestamp=_stamp(t_ns), level=_LEVELS.get(msg.level.lower(), Log.UNKNOWN),
                                    message=msg.text, name=msg.source))]
        if isinstance(msg, FrameSetMsg):
            return self._frames_of(msg, t_ns)
        if isinstance(msg, ArmState) and self._tf_due(k, t_ns, claim=True):
            return self._arm_tf(msg.q, t_ns)      # stamped like /scene and /log: the log time
        return []

    def _arm_tf(self, q, stamp_ns) -> list:
        try:
            if self.arm_links is not None:
                return [(TOPIC_TF, _transform(n, p, r, FRAME, stamp_ns)) for n, p, r in self.arm_links(q)]
            return [(TOPIC_TF, tf) for tf in arm_transforms(q, self.mount(), stamp_ns)]
        except (TypeError, ValueError):    # not 7 finite joints: no transforms
            return []

    def _frames_of(self, msg: FrameSetMsg, t_ns) -> list:
        """One capture: the colour JPEG and depth PNG as they are, the calibration, and the
        transform tree at the capture's joints, all stamped with the capture time."""
        stamp = _ns(msg.t, t_ns)
        out = []
        for topic, b64, fmt in ((TOPIC_COLOUR, msg.colour_jpeg, "jpeg"), (TOPIC_DEPTH, msg.depth_png, "png")):
            try:
                data = base64.b64decode(b64, validate=True) if b64 else b""
            except (binascii.Error, ValueError, TypeError):
                data = b""
            if data:
                out.append((topic, CompressedImage(timestamp=_stamp(stamp), frame_id=CAMERA_FRAME, data=data,
                                                   format=fmt)))
        cal = camera_calibration(msg.intrinsics, stamp)
        if cal is not None:
            out.append((TOPIC_CALIBRATION, cal))
        return out + self._arm_tf(msg.joints, stamp)


# -- Foxglove conversions -----------------------------------------------------------------------------
def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _ns(t, default_ns: int) -> int:
    """A message's own time (s since the epoch) in ns; default_ns where it has none."""
    try:
        t = float(t)
    except (TypeError, ValueError):
        return default_ns
    return int(round(t * 1e9)) if math.isfinite(t) and t > 0 else default_ns


def _without_images(msg: FrameSetMsg, topics) -> bytes:
    """The message's JSON with the base64 images that went to their own topics emptied."""
    return dataclasses.replace(msg, colour_jpeg="" if TOPIC_COLOUR in topics else msg.colour_jpeg,
                               depth_png="" if TOPIC_DEPTH in topics else msg.depth_png).encode()


def _pose_of(T) -> tuple:
    return tuple(float(x) for x in T[:3, 3]), matrix_to_quat(T[:3, :3])


def arm_transforms(q, T_flange_cam, t_ns: int) -> list:
    """The transform tree for joints q (7, rad): table -> base (cell.core.scene.ROBOT_BASE, an
    upright base), base -> link1 -> ... -> link7 (xArm7 FK frames F_1 .. F_7, each relative to
    the one before) and link7 -> camera (T_flange_cam), as FrameTransforms stamped t_ns."""
    import numpy as np

    from cell.core.scene import ROBOT_BASE
    q = np.asarray(q, float)
    if q.shape != (7,) or not np.all(np.isfinite(q)):
        raise ValueError(f"arm transforms: expected 7 finite joints, got {q.tolist()}")
    frames = xarm7.fk_all(q)
    out = [_transform(BASE_FRAME, ROBOT_BASE, (0.0, 0.0, 0.0, 1.0), FRAME, t_ns)]
    parents = (BASE_FRAME,) + LINKS[:-1]
    for i, (parent, child) in enumerate(zip(parents, LINKS)):
        pos, quat = _pose_of(inv(frames[i]) @ frames[i + 1])
        out.append(_transform(child, pos, quat, parent, t_ns))
    pos, quat = _pose_of(np.asarray(T_flange_cam, float))
    out.append(_transform(CAMERA_FRAME, pos, quat, LINKS[-1], t_ns))
    return out


def camera_calibration(intr, t_ns: int, frame_id: str = CAMERA_FRAME):
    """foxglove.CameraCalibration of an intrinsics dict (fx fy cx cy width height distortion;
    plumb_bob, D padded to 5); None where it lacks fx/fy/cx/cy."""
    try:
        fx, fy, cx, cy = (float(intr[n]) for n in ("fx", "fy", "cx", "cy"))
        w, h = int(intr.get("width", 0)), int(intr.get("height", 0))
        d = [float(x) for x in (intr.get("distortion") or [])]
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    d = (d + [0.0] * 5)[:max(5, len(d))]
    return CameraCalibration(timestamp=_stamp(t_ns), frame_id=frame_id, width=w, height=h,
                             distortion_model="plumb_bob" if len(d) == 5 else "rational_polynomial", D=d,
                             K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                             P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])


def confidence_colour(c: float) -> tuple:
    """RGBA from red (confidence 0) through amber to green (1)."""
    c = min(1.0, max(0.0, float(c)))
    return (0.9 - 0.65 * c, 0.2 + 0.6 * c, 0.2 + 0.15 * c, 1.0)


def _cube(pos, quat, size, rgba) -> CubePrimitive:
    return CubePrimitive(pose=Pose(position=Vector3(x=pos[0], y=pos[1], z=pos[2]),
                                   orientation=Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3])),
                         size=Vector3(x=size[0], y=size[1], z=size[2]), color=Color(r=rgba[0], g=rgba[1],
                                                                                     b=rgba[2], a=rgba[3]))


def _transform(child, pos, quat, parent, t_ns) -> FrameTransform:
    return FrameTransform(timestamp=_stamp(t_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=pos[0], y=pos[1], z=pos[2]),
                          rotation=Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]))


def scene_update(scene: dict, t_ns: int) -> SceneUpdate:
    """Cliffs (brown) and blocks (by length: short blue, standard sand, long red) as cubes; a
    scene with meta "confidence" ({block id: 0..1}, a perception scan) colours its blocks by it
    (red 0 .. green 1), and each block carries its length and confidence as entity metadata."""
    from cell.core.scene import BLOCK_HALF_W, L
    conf = (scene.get("meta") or {}).get("confidence") or {}
    conf = conf if isinstance(conf, dict) else {}
    ents = []
    for c in scene.get("cliffs", []):
        half = c.get("half", (0.1, 0.1, 0.1))
        ents.append(SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME, id=f"cliff-{c.get('id')}",
                                cubes=[_cube(c["pos"], (0, 0, 0, 1), [2 * h for h in half], (0.55, 0.45, 0.35, 1))]))
    for b in scene.get("blocks", []):
        n = b["length"]
        rgba = (0.85, 0.75, 0.55, 1) if abs(n - L) < 1e-6 else (0.55, 0.75, 0.9, 1) if n < L else (0.9, 0.55, 0.5, 1)
        meta = [KeyValuePair(key="length_m", value=f"{n:.4f}")]
        c = conf.get(str(b.get("id")))
        if isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c):
            rgba = confidence_colour(c)
            meta.append(KeyValuePair(key="confidence", value=f"{c:.3f}"))
        ents.append(SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME, id=f"block-{b.get('id')}", metadata=meta,
                                cubes=[_cube(b.get("pos", (0, 0, 0)), b.get("quat", (0, 0, 0, 1)),
                                             (2 * BLOCK_HALF_W, n, 2 * BLOCK_HALF_W), rgba)]))
    return SceneUpdate(entities=ents)


def plan_update(ins: Instruction, length: float, t_ns: int) -> SceneUpdate:
    """The planned placement as a translucent green cube (entity "plan"); done removes it."""
    from cell.core.scene import BLOCK_HALF_W, CLIFF_X
    if ins.done:
        return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=_stamp(t_ns), id="plan")])
    quat = (math.sin(ins.theta / 2), 0.0, 0.0, math.cos(ins.theta / 2))
    cube = _cube((CLIFF_X, ins.y, ins.z), quat, (2 * BLOCK_HALF_W, length, 2 * BLOCK_HALF_W), (0.2, 0.9, 0.3, 0.35))
    return SceneUpdate(entities=[SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME, id="plan", cubes=[cube])])


def recorder_cpu_probe(n: int = 2000, tmpdir=None) -> float:
    """CPU seconds the recorder spends per ArmState message (decode + write), measured in this
    thread on n messages written to a temporary file (used by `cell bench bus`)."""
    import tempfile

    from cell.core.messages import ArmState
    with tempfile.TemporaryDirectory(dir=tmpdir) as d:
        rec = Recorder(path=os.path.join(d, "probe.mcap"), flush_s=3600)
        data = [ArmState(t=time.time(), q=[0.1 * i] * 7, qd=[0.0] * 7).encode() for i in range(n)]
        k = key("cell0", "arm/state")
        t0 = time.thread_time()
        for d_ in data:
            rec._on_sample(d_, k)
        cpu = time.thread_time() - t0
        rec.close()
    return cpu / n


def main(argv=None) -> int:
    """`python -m cell.runtime.recorder`: the recorder alone in its own process, until SIGINT/SIGTERM.
    Prints "recording PATH" once subscribed and "recorded N messages" at the end."""
    import argparse
    import signal

    from cell.core.config import load_config
    from cell.runtime.bus import Bus
    ap = argparse.ArgumentParser(prog="python -m cell.runtime.recorder", description=main.__doc__)
    ap.add_argument("--config", help="cell config TOML (default cell/core/cell.toml)")
    ap.add_argument("--connect", action="append", default=[], help="endpoint to connect to (repeatable)")
    ap.add_argument("--out", help="the .mcap to write (default recordings/<time>-<cell-id>.mcap)")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    bus = Bus.open(cfg, **({"listen": [], "connect": args.connect} if args.connect else {}))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rec = Recorder(bus, args.out, run={"config": cfg.to_dict()}, config=cfg).start()
    print(f"recording {rec.path}", flush=True)
    stop.wait()
    rec.close()
    bus.close()
    print(f"recorded {rec.count} messages", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
