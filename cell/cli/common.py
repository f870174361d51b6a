"""Arguments shared by verbs: how a task is chosen (--seed | --blocks/--gap | --scene)."""
from __future__ import annotations

import ipaddress
import math
import os
import re
from pathlib import Path

from cell.core.errors import UsageError
from cell.core.scene import MAX_BLOCKS, Scene, SceneError, make_scene
from cell.core.tasks import HEADLINE, TaskConfig, task_from_seed


def add_task_args(p, seed_default=0):
    g = p.add_argument_group("task")
    g.add_argument("--seed", type=int, default=seed_default, help="sample the task from the generator")
    g.add_argument("--blocks", help="comma-separated block lengths in metres, e.g. 0.14,0.20,0.24")
    g.add_argument("--gap", type=float, help="gap between the cliffs in metres (with --blocks)")
    g.add_argument("--scene", help="a scene JSON file")
    g.add_argument("--n", type=int, default=HEADLINE["n_blocks"], help="blocks in a sampled task (default 7)")
    g.add_argument("--gap-min", type=float, default=HEADLINE["gap_range"][0], help="sampled gap range, metres")
    g.add_argument("--gap-max", type=float, default=HEADLINE["gap_range"][1])


def parse_lengths(text: str) -> list:
    out = []
    for i, part in enumerate(text.split(",")):
        try:
            v = float(part)
        except ValueError:
            raise UsageError(f"--blocks: '{part}' is not a number") from None
        if not math.isfinite(v) or v <= 0:
            raise UsageError(f"--blocks: length {i} must be a positive number of metres, got {part}")
        out.append(v)
    if len(out) > MAX_BLOCKS:
        raise UsageError(f"--blocks: {len(out)} blocks, at most {MAX_BLOCKS} are supported")
    return out


def scene_from_args(args) -> Scene:
    if args.seed < 0:
        raise UsageError(f"--seed: 0 or more, got {args.seed}")
    try:
        if args.scene:
            return Scene.load(args.scene)
        if args.blocks:
            if args.gap is None:
                raise UsageError("--blocks needs --gap (metres)")
            if not math.isfinite(args.gap) or args.gap <= 0:
                raise UsageError(f"--gap: must be a positive number of metres, got {args.gap}")
            return make_scene(parse_lengths(args.blocks), args.gap).validate()
        if args.gap is not None:
            raise UsageError("--gap needs --blocks")
        cell = _config_tasks(args)
        if cell is not None:          # the cell's own [tasks] replace --n and the gap range
            return task_from_seed(args.seed, cell).validate()
        if not (0 < args.gap_min <= args.gap_max < math.inf):
            raise UsageError(f"--gap-min/--gap-max: need 0 < min <= max, got {args.gap_min}, {args.gap_max}")
        if not 1 <= args.n <= MAX_BLOCKS:
            raise UsageError(f"--n: between 1 and {MAX_BLOCKS}, got {args.n}")
        cfg = TaskConfig(n_choices=(args.n,), gap_range=(args.gap_min, args.gap_max))
        return task_from_seed(args.seed, cfg).validate()
    except SceneError as e:
        raise UsageError(str(e)) from None
    except UnicodeDecodeError:
        raise UsageError(f"--scene {args.scene}: not a text file (a scene is JSON)") from None


def _config_tasks(args):
    """--config's [tasks] table as a TaskConfig, or None (no --config, or a config without one:
    `cell build --config` also carries the arm, camera and bus)."""
    if not getattr(args, "config", None):
        return None
    from cell.core.config import load_config
    from cell.core.tasks import task_config_of
    return task_config_of(load_config(args.config).tasks)


def add_bus_args(p):
    g = p.add_argument_group("bus")
    g.add_argument("--config", help="cell config TOML (default: the packaged cell/core/cell.toml)")
    g.add_argument("--listen", action="append", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    g.add_argument("--connect", action="append", help="Zenoh endpoint to connect to")
    g.add_argument("--tls-ca", metavar="PEM", help="the cell's CA certificate ([bus.tls] root_ca)")
    g.add_argument("--tls-cert", metavar="PEM", help="this component's certificate ([bus.tls] cert; its "
                   "common name <cell_id>-<name> is its identity on the bus)")
    g.add_argument("--tls-key", metavar="PEM", help="this component's private key ([bus.tls] key)")
    g.add_argument("--mtls", action="store_true", default=None, help="require a certificate of every peer "
                   "([bus.tls] mtls = true); see docs/bus-security.md")


def bus_from_args(args):
    import dataclasses

    from cell.core.config import load_config
    from cell.runtime.bus import Bus
    check_inputs(args)
    config = load_config(args.config) if args.config else load_config()
    overrides = {}
    if args.listen:
        overrides["listen"] = args.listen
    if args.connect:
        overrides["connect"] = args.connect
        overrides.setdefault("listen", [])
    tls = {k: v for k, v in (("root_ca", getattr(args, "tls_ca", None)), ("cert", getattr(args, "tls_cert", None)),
                             ("key", getattr(args, "tls_key", None)), ("mtls", getattr(args, "mtls", None)))
           if v is not None}
    if tls:
        t = dataclasses.replace(config.bus.tls, **tls)
        if any((t.root_ca, t.cert, t.key)) and not all((t.root_ca, t.cert, t.key)):
            raise UsageError("--tls-ca, --tls-cert and --tls-key: set all three (or in [bus.tls])")
        overrides["tls"] = t
    return Bus.open(config, **overrides)


# -- checks before any work: where outputs go, addresses, bus endpoints, the config -------------------
_HOST = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*\.?$")
_INET = ("tcp", "udp", "tls", "quic", "ws")


def check_inputs(args, outputs=(), folders=(), addresses=("ip",)):
    """Refuse (UsageError, one line) what the verb would only find out late: the bus flags and
    --config (where the verb has them), `addresses` (attribute names: an IP or a host name),
    `outputs` (files) and `folders` that cannot be written."""
    for ep in getattr(args, "listen", None) or []:
        check_endpoint(ep, "--listen")
    for ep in getattr(args, "connect", None) or []:
        check_endpoint(ep, "--connect", connect=True)
    if getattr(args, "config", None) and "listen" in vars(args):
        from cell.core.config import load_config
        try:
            load_config(args.config)
        except UnicodeDecodeError:
            raise UsageError(f"config {args.config}: not a text file (a config is TOML)") from None
    for name in addresses:
        if getattr(args, name, None):
            check_address(getattr(args, name), f"--{name.replace('_', '-')}")
    for name in outputs:
        if getattr(args, name, None):
            check_writable(getattr(args, name), f"--{name.replace('_', '-')}")
    for name in folders:
        if getattr(args, name, None):
            check_writable(getattr(args, name), f"--{name.replace('_', '-')}", folder=True)


def check_address(value: str, flag: str) -> str:
    """An IP address or a host name (RFC 1123), else UsageError."""
    try:
        ipaddress.ip_address(value)
        return value
    except ValueError:
        pass
    if len(value) <= 253 and _HOST.match(value) and not re.fullmatch(r"[0-9.]+", value):
        return value
    raise UsageError(f"{flag} {value}: not an IP address or host name")


def check_endpoint(ep: str, flag: str, connect: bool = False) -> str:
    """A Zenoh endpoint PROTOCOL/ADDRESS; tcp/udp/tls/quic/ws ones as HOST:PORT, a port to
    connect to within 1..65535 (0 to listen on: any free port)."""
    proto, _, rest = ep.partition("/")
    if not re.fullmatch(r"[a-z0-9-]+", proto) or not rest:
        raise UsageError(f"{flag} {ep}: not an endpoint (expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447)")
    if proto in _INET:
        host, colon, port = re.split(r"[?#]", rest, maxsplit=1)[0].rpartition(":")
        if not colon or not host or not port.isdigit():
            raise UsageError(f"{flag} {ep}: expected {proto}/HOST:PORT")
        if not (1 if connect else 0) <= int(port) <= 65535:
            raise UsageError(f"{flag} {ep}: port {port} is out of range ({1 if connect else 0}..65535)")
        try:
            check_address(host[1:-1] if host.startswith("[") and host.endswith("]") else host, flag)
        except UsageError:
            raise UsageError(f"{flag} {ep}: {host} is not an IP address or host name") from None
    return ep


def check_writable(path, flag: str, folder: bool = False):
    """UsageError unless `path` (a file; with folder=True a folder) can be written: not the
    other kind already, its nearest existing parent a writable folder."""
    p = Path(path)
    if p.exists() and p.is_dir() != folder:
        raise UsageError(f"{flag} {path}: cannot write there ({path} is a {'file' if folder else 'folder'})")
    up = next(a for a in (p.parent, *p.parent.parents) if a.exists() or a == Path(a.anchor or "."))
    if not up.is_dir():
        raise UsageError(f"{flag} {path}: cannot write there ({up} is a file, not a folder)")
    if not os.access(up, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise UsageError(f"{flag} {path}: cannot write there (not writable)")
