"""Faults the emulator injects: controller error and warning codes, dropped connections, stalls.

Times count from the first motion command the emulator receives (a servo sample or a joint
target), so "31@0.5" means: half a second into the first motion, raise C31.

    C31@0.5 / 31@0.5   controller error 31 (the arm stops, state 4, the error flag on every reply)
    C1@0.5!            ... sticky: clean_error does not clear it (an e-stop button still pressed)
    W11@0.2            controller warning 11 (motion goes on, the warning flag on every reply)
    drop@1.0           every connection closed (new connections are accepted again)
    stall@1.0          no more replies and no more reports (sockets stay open); the arm holds
    C31@0.5/release1   counted from the first block the gripper lets go of instead (a fault
                       after a placement: the block stays where it was put)
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from cell.core.errors import UsageError

KINDS = ("error", "warning", "drop", "stall")
_SPEC = re.compile(r"^(?:(?P<tag>[CcWw])?(?P<code>\d+)|(?P<word>drop|stall))@(?P<at>[0-9]*\.?[0-9]+)(?P<sticky>!?)"
                   r"(?:/release(?P<release>[1-9][0-9]*))?$")


@dataclass
class FaultSpec:
    kind: str                  # error | warning | drop | stall
    at: float                  # s after the first motion command
    code: int = 0
    sticky: bool = False       # errors: survive clean_error
    release: int = 0           # > 0: `at` counts from the release-th block let go of, not the first motion
    fired: bool = False

    def __str__(self):
        head = {"error": f"C{self.code}", "warning": f"W{self.code}"}.get(self.kind, self.kind)
        return f"{head}@{self.at:g}{'!' if self.sticky else ''}{f'/release{self.release}' if self.release else ''}"


def parse_fault(text: str) -> FaultSpec:
    """'C31@0.5', '31@0.5', 'C1@0!', 'W11@0.2', 'drop@1', 'stall@1', 'C31@0.5/release1' -> FaultSpec;
    UsageError otherwise."""
    from cell.drivers import errors_xarm
    m = _SPEC.match(text.strip())
    if not m:
        raise UsageError(f"--fault {text!r}: expected CODE@SECONDS (e.g. C31@0.5, W11@0.2, C1@0!), "
                         "drop@SECONDS or stall@SECONDS, each with /releaseN to count from the N-th release")
    at = float(m["at"])
    if m["word"]:
        if m["sticky"]:
            raise UsageError(f"--fault {text!r}: '!' (sticky) applies to error codes only")
        return FaultSpec(m["word"], at, release=int(m["release"] or 0))
    code = int(m["code"])
    warning = (m["tag"] or "C").upper() == "W"
    table = errors_xarm.WARNINGS if warning else errors_xarm.ERRORS
    if code not in table:
        kind = "warning" if warning else "error"
        raise UsageError(f"--fault {text!r}: {kind} code {code} is not in the SDK's table "
                         f"(known: {', '.join(map(str, table))})")
    if warning and m["sticky"]:
        raise UsageError(f"--fault {text!r}: '!' (sticky) applies to error codes only")
    return FaultSpec("warning" if warning else "error", at, code, bool(m["sticky"]), int(m["release"] or 0))


def check_after(flag: str, value) -> float | None:
    if value is None:
        return None
    if not (value >= 0):
        raise UsageError(f"{flag}: seconds >= 0, got {value}")
    return float(value)
