"""The cell configuration: one TOML file (default: cell/core/cell.toml, which documents every key).

    cfg = load_config()                 # the packaged defaults
    cfg = load_config("my-cell.toml")   # only the keys you set differ from the defaults

Every value is checked on load; a bad one raises UsageError naming its key
(`config my-cell.toml: bus.mode: expected one of peer, client, router, got 'bridge'`), and
unknown keys are refused, so a typo never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import ipaddress
import math
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from cell.core.errors import UsageError

DEFAULT_PATH = Path(__file__).with_name("cell.toml")
MODES = ("peer", "client", "router")
ARM_TYPES = ("twin", "xarm")
_ENDPOINT = re.compile(r"^[a-z0-9]+/\S+$")
_CELL_ID = re.compile(r"^[A-Za-z0-9_-]+$")
# the marker dictionaries cv2.aruco knows (checked here without importing OpenCV)
ARUCO_DICTS = tuple(f"DICT_{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)) + (
    "DICT_ARUCO_ORIGINAL", "DICT_ARUCO_MIP_36h12", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9",
    "DICT_APRILTAG_36h10", "DICT_APRILTAG_36h11")


@dataclass
class TlsConfig:
    root_ca: str | None = None         # PEM paths; all three unset: plain TCP
    cert: str | None = None
    key: str | None = None
    mtls: bool = False                  # also require a client certificate


_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")


def endpoint_is_loopback(endpoint: str) -> bool:
    """True when a zenoh endpoint ("tcp/127.0.0.1:7447", "tls/[::1]:0", "tcp/localhost:7447",
    "unixsock-stream/path") can only be reached from this machine."""
    proto, _, rest = endpoint.partition("/")
    if proto in _LOCAL_PROTOCOLS:
        return True
    host = re.split(r"[?#]", rest, maxsplit=1)[0]
    host = host[1:host.index("]")] if host.startswith("[") and "]" in host else host.rsplit(":", 1)[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False        # a host name: assume it reaches beyond this machine


@dataclass
class BusConfig:
    mode: str = "peer"
    listen: list = field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    connect: list = field(default_factory=list)
    multicast_scouting: bool = False
    lease_ms: int | None = None         # transport lease; None: zenoh's default (10 s)
    adminspace: bool = False            # needed by Bus.locators() (the actual listen ports)
    tls: TlsConfig = field(default_factory=TlsConfig)
    access_control: dict = field(default_factory=dict)   # passed as zenoh's access_control


@dataclass
class ArmConfig:
    type: str = "twin"                  # twin | xarm
    ip: str = ""                        # required with type = "xarm"
    speed: float = 0.3                  # fraction of the joint velocity limits, (0, 1]
    collision_sensitivity: int = 3      # xArm controller, 1 .. 5 (0, detection off, is refused)
    reduced_mode: bool = False


# The default mount of the D435 on the xArm7's flange (T_flange_cam, OpenCV camera axes): 7 cm off
# the flange axis, 4 cm along it, looking along the tool, rolled 90 degrees. It serves the twin and
# the emulator; a real camera needs `cell calibrate`'s result.
DEFAULT_MOUNT_T = [0.07, 0.0, 0.04]
DEFAULT_MOUNT_Q = [0.011784, -0.015712, 0.707048, 0.706893]   # rotvec (1.5, -2.0, 90.0) deg as xyzw


@dataclass
class HandEyeConfig:
    """Where the camera sits on the hand: T_flange_cam (`cell calibrate` writes this table)."""
    translation_m: list = field(default_factory=lambda: list(DEFAULT_MOUNT_T))
    rotation_quat_xyzw: list = field(default_factory=lambda: list(DEFAULT_MOUNT_Q))
    source: str = "default"             # default: the twin's mount; else where the calibration came from
    method: str = ""
    views: int = 0
    residual_translation_mm_rms: float = 0.0
    residual_translation_mm_max: float = 0.0
    residual_rotation_deg_rms: float = 0.0
    residual_rotation_deg_max: float = 0.0
    intrinsics: dict = field(default_factory=dict)   # the calibrated camera's: fx fy cx cy width height
    calibrated_at: str = ""             # ISO time `cell calibrate` wrote it (cell doctor reports its age)

    @property
    def calibrated(self) -> bool:
        return self.source not in ("default", "twin")      # a twin-made calibration fits the twin only


@dataclass
class CameraConfig:
    dictionary: str = "DICT_ARUCO_ORIGINAL"
    marker_size: float = 0.04           # metres, black border edge to edge
    source: str = "twin"                # twin | emulator | realsense[:SERIAL] | a recorded .bag / .db3
    hand_eye: HandEyeConfig = field(default_factory=HandEyeConfig)


@dataclass
class FenceConfig:
    """The workspace box (table frame, metres) the tool centre point must stay inside."""
    min: list = field(default_factory=lambda: [0.40, -0.20, 0.00])
    max: list = field(default_factory=lambda: [1.70, 1.40, 0.90])


@dataclass
class TasksConfig:
    """The tasks this cell is given (empty: the paper's headline, 7 blocks over 0.55-0.75 m).
    `lengths`: one entry per block, a length in metres or a [low, high] range drawn uniformly;
    `gap`: [low, high] metres between the cliff faces; `shift`: the valley centre 0.6 +- shift."""
    lengths: list = field(default_factory=list)
    gap: list = field(default_factory=list)
    shift: float = 0.1

    @property
    def given(self) -> bool:
        return bool(self.lengths)


TASK_LENGTH_RANGE = (0.04, 0.40)     # m: what the gripper holds and the slots take
TASK_GAP_RANGE = (0.05, 0.95)        # m: cliff faces apart on the table


@dataclass
class CellConfig:
    cell_id: str = "cell0"
    bus: BusConfig = field(default_factory=BusConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    fence: FenceConfig = field(default_factory=FenceConfig)
    tasks: TasksConfig = field(default_factory=TasksConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def load_config(path=None) -> CellConfig:
    """Read a TOML file (None: the packaged cell/core/cell.toml) into a checked CellConfig."""
    path = Path(path) if path is not None else DEFAULT_PATH
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise UsageError(f"config {path}: no such file") from None
    except OSError as e:
        raise UsageError(f"config {path}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"config {path}: not valid TOML ({e})") from None
    return config_from_dict(data, where=f"config {path}")


def config_from_dict(data: dict, where: str = "config") -> CellConfig:
    try:
        cfg = _build(CellConfig, data, "")
        _check(cfg)
    except _Bad as e:
        raise UsageError(f"{where}: {e}") from None
    return cfg


class _Bad(Exception):
    pass


def _build(cls, data, prefix):
    if not isinstance(data, dict):
        raise _Bad(f"{prefix.rstrip('.') or 'config'}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise _Bad(f"{prefix}{k}: unknown key (known: {', '.join(sorted(names))})")
    kw = {}
    for k, v in data.items():
        t = hints[k]
        kw[k] = _build(t, v, f"{prefix}{k}.") if dataclasses.is_dataclass(t) else _value(t, v, prefix + k)
    return cls(**kw)


def _value(t, v, key):
    """Type check one TOML value against the annotation (str, int, float, bool, list, dict, X | None)."""
    args = typing.get_args(t)
    if type(None) in args:          # optional: TOML has no null, so any given value must be of the type
        t = next(a for a in args if a is not type(None))
    ok = {str: isinstance(v, str), bool: isinstance(v, bool), dict: isinstance(v, dict),
          list: isinstance(v, list),
          int: isinstance(v, int) and not isinstance(v, bool),
          float: isinstance(v, (int, float)) and not isinstance(v, bool)}[t]
    if not ok:
        raise _Bad(f"{key}: expected {t.__name__}, got {v!r}")
    return float(v) if t is float else v


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _choice(key, v, options):
    if v not in options:
        raise _Bad(f"{key}: expected one of {', '.join(options)}, got {v!r}")


def _check(c: CellConfig):
    if not _CELL_ID.match(c.cell_id):
        raise _Bad(f"cell_id: letters, digits, '-' and '_' only (it is a key expression chunk), got {c.cell_id!r}")
    b = c.bus
    _choice("bus.mode", b.mode, MODES)
    for name in ("listen", "connect"):
        for i, ep in enumerate(getattr(b, name)):
            if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                raise _Bad(f"bus.{name}[{i}]: expected an endpoint like 'tcp/127.0.0.1:7447', got {ep!r}")
    if b.mode == "client" and not b.connect:
        raise _Bad("bus.connect: a client needs at least one endpoint to connect to")
    if b.lease_ms is not None and b.lease_ms < 100:
        raise _Bad(f"bus.lease_ms: at least 100, got {b.lease_ms}")
    t = b.tls
    if any((t.root_ca, t.cert, t.key)) and not all((t.root_ca, t.cert, t.key)):
        raise _Bad("bus.tls: set root_ca, cert and key together")
    if t.mtls and not t.root_ca:
        raise _Bad("bus.tls.mtls: needs root_ca, cert and key (the peers' CA and this component's certificate)")
    tls_eps = [ep for ep in list(b.listen) + list(b.connect) if ep.startswith(("tls/", "quic/"))]
    if tls_eps and not t.root_ca:
        raise _Bad(f"bus.tls: {tls_eps[0]} needs root_ca, cert and key")
    if b.access_control and not isinstance(b.access_control.get("enabled", False), bool):
        raise _Bad(f"bus.access_control.enabled: expected true or false, got {b.access_control['enabled']!r}")
    a = c.arm
    _choice("arm.type", a.type, ARM_TYPES)
    if a.type == "xarm" and not a.ip:
        raise _Bad("arm.ip: required with arm.type = \"xarm\"")
    if not (0 < a.speed <= 1):
        raise _Bad(f"arm.speed: a fraction of the joint limits in (0, 1], got {a.speed}")
    if not 1 <= a.collision_sensitivity <= 5:
        raise _Bad(f"arm.collision_sensitivity: 1..5 (0 would turn the arm's collision detection off), "
                   f"got {a.collision_sensitivity}")
    _choice("camera.dictionary", c.camera.dictionary, ARUCO_DICTS)
    if not (math.isfinite(c.camera.marker_size) and 0 < c.camera.marker_size < 1):
        raise _Bad(f"camera.marker_size: metres in (0, 1), got {c.camera.marker_size}")
    src = c.camera.source
    if not (src in ("twin", "emulator", "realsense") or src.startswith("realsense:")
            or src.endswith((".bag", ".db3"))):
        raise _Bad(f"camera.source: twin, emulator, realsense[:SERIAL] or a .bag/.db3 file, got {src!r}")
    he = c.camera.hand_eye
    if len(he.translation_m) != 3 or not all(_finite(x) for x in he.translation_m):
        raise _Bad(f"camera.hand_eye.translation_m: expected [x, y, z] in metres, got {he.translation_m!r}")
    q = he.rotation_quat_xyzw
    if len(q) != 4 or not all(_finite(x) for x in q) or abs(math.sqrt(sum(x * x for x in q)) - 1) > 1e-3:
        raise _Bad(f"camera.hand_eye.rotation_quat_xyzw: expected a unit quaternion [x, y, z, w], got {q!r}")
    he.translation_m, he.rotation_quat_xyzw = [float(x) for x in he.translation_m], [float(x) for x in q]
    bad = set(he.intrinsics) - {"fx", "fy", "cx", "cy", "width", "height", "distortion"}
    if bad:
        raise _Bad(f"camera.hand_eye.intrinsics: unknown key {sorted(bad)[0]} (known: fx, fy, cx, cy, width, height, distortion)")
    for name in ("min", "max"):
        v = getattr(c.fence, name)
        if len(v) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                  for x in v):
            raise _Bad(f"fence.{name}: expected [x, y, z] in metres, got {v!r}")
        setattr(c.fence, name, [float(x) for x in v])
    if not all(lo < hi for lo, hi in zip(c.fence.min, c.fence.max)):
        raise _Bad(f"fence: min {c.fence.min} must be below max {c.fence.max} on every axis")
    _check_tasks(c.tasks)


def _check_tasks(t: TasksConfig):
    from cell.core.scene import MAX_BLOCKS
    if not t.lengths and not t.gap:
        return
    if not t.lengths or not t.gap:
        raise _Bad("tasks: set lengths and gap together")
    if len(t.lengths) > MAX_BLOCKS:
        raise _Bad(f"tasks.lengths: {len(t.lengths)} blocks, the policy has {MAX_BLOCKS} slots")
    lo, hi = TASK_LENGTH_RANGE
    out = []
    for i, v in enumerate(t.lengths):
        r = v if isinstance(v, list) else [v]
        if len(r) not in (1, 2) or not all(_finite(x) and lo <= x <= hi for x in r) or (len(r) == 2 and r[0] >= r[1]):
            raise _Bad(f"tasks.lengths[{i}]: a length or a [low, high] range within {lo}..{hi} m, got {v!r}")
        out.append(float(r[0]) if len(r) == 1 else [float(r[0]), float(r[1])])
    t.lengths = out
    glo, ghi = TASK_GAP_RANGE
    if len(t.gap) != 2 or not all(_finite(x) and glo <= x <= ghi for x in t.gap) or t.gap[0] > t.gap[1]:
        raise _Bad(f"tasks.gap: [low, high] within {glo}..{ghi} m, low <= high, got {t.gap!r}")
    t.gap = [float(x) for x in t.gap]
    if not (_finite(t.shift) and 0 <= t.shift <= 0.2):
        raise _Bad(f"tasks.shift: metres in [0, 0.2], got {t.shift}")


def require_secure(config: CellConfig | BusConfig, real_arm: bool) -> None:
    """The rule for a bus that carries a real arm's commands: if it reaches beyond loopback (an
    endpoint off this machine, or multicast scouting) it needs mutual TLS on every endpoint and a
    deny-by-default access control. UsageError, one line, naming what is missing. `config`: the
    cell config, or the BusConfig a bus was opened with (Bus.bus_config: flags included)."""
    b = config.bus if isinstance(config, CellConfig) else config
    eps = list(b.listen) + list(b.connect)
    wide = [ep for ep in eps if not endpoint_is_loopback(ep)] + (["multicast scouting"] if b.multicast_scouting else [])
    if not real_arm or not wide:
        return
    missing = []
    t = b.tls
    if not (t.root_ca and t.cert and t.key and t.mtls):
        missing.append("[bus.tls] root_ca, cert, key and mtls = true")
    plain = [ep for ep in eps if not ep.startswith(("tls/", "quic/"))]
    if plain:
        missing.append(f"tls/ endpoints only (not {plain[0]})")
    if b.multicast_scouting:
        missing.append("multicast_scouting = false")
    a = b.access_control
    if not (a.get("enabled") is True and a.get("default_permission", "deny") == "deny" and a.get("policies")):
        missing.append('[bus.access_control] enabled = true, default_permission = "deny" and policies '
                       "(python -m cell.runtime.bus_security acl)")
    if missing:
        raise UsageError(f"bus: {wide[0]} reaches beyond loopback and a real arm is on the bus: it needs "
                         f"{'; '.join(missing)} (docs/bus-security.md)")
