"""`cell doctor`: is the cell ready for a build? One line per check, with what to do when it is not.

    cell doctor                                   # the config, the policy, the bus, the disk (the twin)
    cell doctor --ip 192.168.1.200                # and the arm, its camera port or the config's RealSense
    cell doctor --ip 127.0.0.1 --camera emulator  # against `cell emulate xarm`

Checks: the config loads; the arm answers at --ip (firmware, error and warning codes, mode and
state, reduced mode: off is a warning); the camera is there (a RealSense: serial, firmware, USB
type; the emulator's port: "n/a" for those); the hand-eye calibration (the default mount passes
for the twin and the emulator only; its age and residual); the policy folder loads and matches
this code's spec; the bus opens its endpoints; disk space for recordings (under 1 GB free fails).
Nothing is moved, enabled or cleared: the arm is only read. Exit 0 when every check passes
(warnings included), 1 when one fails, 2 for a malformed flag.
"""
from __future__ import annotations

import datetime
import os
import shutil
import time

OK, WARN, FAIL = "ok", "warn", "FAIL"
MIN_FREE_BYTES = 1 << 30               # recordings need room: under 1 GB free fails
ARM_TIMEOUT_S = 3.0


def add_args(p):
    p.add_argument("--ip", help="the xArm controller's address (default: no arm, the twin)")
    p.add_argument("--camera", help="twin | emulator | realsense[:SERIAL] | FILE (.bag/.db3), as `cell build`'s")
    p.add_argument("--config", help="cell config TOML (default: the packaged one)")
    p.add_argument("--policy", help="policy folder (default: the shipped designer's)")


def run(args) -> int:
    from cell.cli.common import check_address
    if args.ip:
        check_address(args.ip, "--ip")
    cam = args.camera
    if cam is not None and not (cam in ("twin", "emulator", "realsense") or cam.startswith("realsense:")
                                or cam.endswith((".bag", ".db3"))):
        from cell.core.errors import UsageError
        raise UsageError(f"--camera: twin, emulator, realsense[:SERIAL] or a .bag/.db3 file, got {cam}")
    results = []
    config = _check(results, "config", lambda: _config(args.config))
    if config is not None:
        arm_ok = _check(results, "arm", lambda: _arm(args.ip)) if args.ip else _skip(results, "arm", "no --ip: the twin")
        camera = _camera_choice(args, config, arm_ok is not None)
        _check(results, "camera", lambda: _camera(camera, args.ip, config))
        _check(results, "hand-eye", lambda: _hand_eye(camera, config))
        _check(results, "bus", lambda: _bus(config))
    _check(results, "policy", lambda: _policy(args.policy))
    _check(results, "disk", _disk)
    width = max(len(name) for _, name, _ in results)
    for status, name, line in results:
        print(f"{status:4s}  {name:{width}s}  {line}")
    failed = [name for status, name, _ in results if status == FAIL]
    print(f"cell doctor: {len(results) - len(failed)} of {len(results)} checks pass"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


# -- the checks: each returns (status, line) and raises for a failure it describes ------------------
class _Failed(Exception):
    pass


def _check(results: list, name: str, fn):
    """Run one check; its value (or None when it failed) is what later checks may use."""
    try:
        status, line, value = fn()
    except _Failed as e:
        results.append((FAIL, name, str(e)))
        return None
    except Exception as e:                      # a check that broke is a failed check, said in one line
        results.append((FAIL, name, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"))
        return None
    results.append((status, name, line))
    return value if value is not None else True


def _skip(results: list, name: str, why: str):
    results.append((OK, name, f"skipped ({why})"))
    return None


def _config(path):
    from cell.core.config import load_config
    try:
        cfg = load_config(path)
    except Exception as e:
        raise _Failed(f"{path or 'the packaged config'} does not load: {e}; fix the file "
                      f"(the packaged cell/core/cell.toml shows every key)") from None
    return OK, f"{path or 'the packaged config (cell/core/cell.toml)'} loads (cell {cfg.cell_id})", cfg


def _arm(ip: str):
    from cell.drivers import errors_xarm
    from cell.drivers.xarm import XArmDriver, XArmError
    d = XArmDriver(ip, connect_timeout=ARM_TIMEOUT_S, retries=1)
    try:
        try:
            d.open()
            err, warn = d.codes()
        except XArmError as e:
            raise _Failed(f"no xArm controller answers at {ip} ({e.detail or e}); check the address, the "
                          "cable and that the controller is on") from None
        api = d.api
        version = str(getattr(api, "version", "") or "?").strip()
        code, reduced = api.get_reduced_mode()
        reduced = bool(getattr(api, "is_reduced_mode", False) or (code == 0 and reduced))
        line = (f"xArm at {ip}: firmware {version}, mode {api.mode}, state {api.state}, "
                f"reduced mode {'on' if reduced else 'off'}")
        if err or warn:
            what = "; ".join(x for x in (errors_xarm.describe(err) if err else "",
                                         errors_xarm.describe_warning(warn) if warn else "") if x)
            raise _Failed(f"{line}; pending {what}: look at the cell, then `cell arm clear --ip {ip}`")
        if not reduced:
            return WARN, line + " (reduced mode off: a first run is safer with it on, docs/xarm.md)", None
        return OK, line + ", no error or warning pending", None
    finally:
        d.close()


def _camera_choice(args, config, arm_answers: bool) -> str:
    if args.camera:
        return args.camera
    if not args.ip:
        return "twin"
    if arm_answers:
        from cell.runtime.build import camera_choice
        return camera_choice(None, "xarm", args.ip, config)
    return config.camera.source if config.camera.source != "twin" else "realsense"


def _camera(choice: str, ip, config):
    if choice == "twin":
        return OK, "the twin's renderer (serial, firmware, USB: n/a)", None
    if choice == "emulator":
        from cell.emulator.camera import CAMERA_PORT, emulator_has_camera
        host = ip or config.arm.ip
        if not emulator_has_camera(host, CAMERA_PORT, timeout=2.0):
            raise _Failed(f"no emulated camera answers at {host}:{CAMERA_PORT}; start `cell emulate xarm` "
                          "(its camera is on by default)")
        return OK, f"the emulator's wrist camera at {host}:{CAMERA_PORT} (a fake; serial, firmware, USB: n/a)", None
    if choice.startswith("realsense"):
        serial = choice.split(":", 1)[1] if ":" in choice else None
        return _realsense(serial)
    if not os.path.isfile(choice):
        raise _Failed(f"{choice}: no such recording (.bag/.db3) and not twin, emulator or realsense[:SERIAL]")
    return OK, f"recorded frames from {choice} (serial, firmware, USB: n/a)", None


def _realsense(serial):
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise _Failed(f"pyrealsense2 does not load ({e}); run bin/setup (it needs libusb-1.0)") from None
    info = rs.camera_info
    found = []
    for dev in rs.context().query_devices():
        def get(k, dev=dev):
            return dev.get_info(k) if dev.supports(k) else "?"
        found.append((get(info.serial_number), get(info.name), get(info.firmware_version), get(info.usb_type_descriptor)))
    if serial:
        found = [f for f in found if f[0] == serial]
    if not found:
        raise _Failed(f"no RealSense {'with serial ' + serial + ' ' if serial else ''}is connected; "
                      "plug it into a USB 3 port (`rs-enumerate-devices` lists what the system sees)")
    s, name, fw, usb = found[0]
    line = f"{name} serial {s}, firmware {fw}, USB {usb}"
    if not str(usb).startswith("3"):
        return WARN, line + " (below USB 3: depth at 640x480 may drop frames; use a USB 3 port)", None
    return OK, line, None


def _hand_eye(camera: str, config):
    he = config.camera.hand_eye
    if not he.calibrated:
        if camera in ("twin", "emulator"):
            return OK, f"the default mount (serves the {camera} only; a real camera needs `cell calibrate`)", None
        raise _Failed("no hand-eye calibration for a real camera: run `cell calibrate --config FILE` "
                      "(docs/perception.md) and pass that --config")
    age = ""
    if he.calibrated_at:
        try:
            made = datetime.datetime.fromisoformat(he.calibrated_at)
            days = (datetime.datetime.now(datetime.timezone.utc) - made).total_seconds() / 86400
            age = f", {days:.0f} days old"
        except ValueError:
            age = f", made {he.calibrated_at}"
    else:
        age = ", age unknown (written before calibrations were dated)"
    line = (f"calibrated from {he.source} ({he.views} views{age}; residual {he.residual_translation_mm_rms:.2f} mm, "
            f"{he.residual_rotation_deg_rms:.2f} deg rms)")
    if he.residual_translation_mm_rms > 2.0 or he.residual_rotation_deg_rms > 0.5:
        return WARN, line + ": a large residual, calibrate again with more varied poses", None
    return OK, line, None


def _bus(config):
    from cell.runtime.bus import Bus
    t0 = time.monotonic()
    try:
        b = Bus.open(config)
    except Exception as e:
        raise _Failed(f"the bus cannot open {config.bus.listen} ({str(e).splitlines()[0]}); free the port or "
                      "change [bus] listen") from None
    try:
        return OK, f"zenoh {config.bus.mode} opened {', '.join(config.bus.listen) or 'no listener'} in " \
                   f"{time.monotonic() - t0:.2f} s", None
    finally:
        b.close()


def _policy(folder):
    from cell.core.paths import default_policy
    from cell.designer.policy_file import load_policy
    path = default_policy(folder)
    try:
        _, card = load_policy(path)
    except Exception as e:
        raise _Failed(f"{path} does not load: {str(e).splitlines()[0] if str(e) else type(e).__name__}; "
                      "pass --policy with a folder `cell train` wrote") from None
    return OK, f"{path} loads ({card.get('name', '?')}, spec {card.get('spec_hash', '?')} matches this code)", None


def _disk():
    from cell.core.paths import ROOT
    where = ROOT / "recordings"
    probe = where if where.exists() else ROOT
    free = shutil.disk_usage(probe).free
    line = f"{free / 2 ** 30:.1f} GB free for recordings at {where}"
    if free < MIN_FREE_BYTES:
        raise _Failed(line + ": under 1 GB; make room before a build (each writes its camera frames)")
    return OK, line, None
