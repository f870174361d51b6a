"""Every xArm controller error and warning code: what it means and what the cell does about it.

Source of the codes and titles: the installed SDK's own tables,
`xarm/core/config/x_code.py` (`ControllerErrorCodeMap`, `ControllerWarnCodeMap`, xarm-python-sdk
1.18.4); tests/drivers/test_xarm_errors.py fails when the SDK knows a code this table does not.
The cell's policy is the same for every code: **stop and report**. What differs is who may clear:

* `SOFTWARE` — the controller refused or aborted a command the cell sent (a bad plan, a speed
  limit, a full buffer). After the arm stopped, `XArmDriver.clear_error()` may run the SDK's
  recovery (clean_error -> motion_enable(True) -> set_state(0)); the failed motion is never resumed.
* `OPERATOR` — a person must look at the cell first (an e-stop, a collision, a hardware or
  configuration fault). `clear_error()` refuses unless called with `operator=True` (after an
  operator has checked the cell and said so).

`describe(code)` / `describe_warning(code)` give one line for the operator; `markdown_table()`
writes the table in docs/xarm.md.
"""
from __future__ import annotations

from dataclasses import dataclass

SOFTWARE, OPERATOR = "software may clear", "needs an operator"


@dataclass(frozen=True)
class Code:
    code: int
    title: str              # the SDK's English title
    action: str             # what to do, for the operator, one sentence
    clear: str              # SOFTWARE | OPERATOR
    kind: str = "error"     # error | warning

    @property
    def needs_operator(self) -> bool:
        return self.clear == OPERATOR

    def line(self) -> str:
        tag = "C" if self.kind == "error" else "W"
        return f"xArm {self.kind} {tag}{self.code} ({self.title}): {self.action} [{self.clear}]"


_E = [
    (1, "The Emergency Stop Button on the xArm Controller is pushed in to stop",
     "Find out why the e-stop was pressed; release it, then clear and re-enable.", OPERATOR),
    (2, "The Emergency IO of the Control Box is triggered",
     "Check the safety circuit on the control box's emergency inputs (EI); restore it, then clear.", OPERATOR),
    (3, "The Emergency Stop Button of the Three-state Switch is pressed",
     "Release the three-state switch's e-stop once the cell is safe, then clear.", OPERATOR),
    (10, "Servo motor error", "Power-cycle the arm with the control box e-stop; call support if it repeats.",
     OPERATOR),
    *[(10 + j, f"Servo motor {j} error",
       f"Joint {j} drive fault: power-cycle with the control box e-stop; call support if it repeats.", OPERATOR)
      for j in range(1, 8)],
    (18, "Force Torque Sensor Communication Error", "Check the force-torque sensor cable (none is fitted in this "
     "cell: check the controller's configuration).", OPERATOR),
    (19, "End Effector Communication Error", "Check the gripper cable and the tool RS-485 baud rate (2 Mbit/s).",
     OPERATOR),
    (21, "Kinematic Error", "The controller could not follow the command: re-plan the motion.", SOFTWARE),
    (22, "Self-Collision Error", "Re-plan; if it repeats, move the arm clear in manual mode first.", SOFTWARE),
    (23, "Joints Angle Exceed Limit", "A joint is at its limit: move it back into range in manual mode.",
     OPERATOR),
    (24, "Speed Exceeds Limit", "A command exceeded a joint speed limit: lower --speed or re-plan.", SOFTWARE),
    (25, "Planning Error", "The controller's planner failed: re-plan or lower the speed.", SOFTWARE),
    (26, "Linux RT Error", "Controller real-time fault: power-cycle; call support if it repeats.", OPERATOR),
    (27, "Command Reply Error", "Retry once; if it repeats, power-cycle the controller.", SOFTWARE),
    (28, "End Module Communication Error", "Power-cycle with the control box e-stop; call support if it repeats.",
     OPERATOR),
    (30, "Feedback Speed Exceeds limit", "A joint moved faster than commanded: inspect the arm, call support.",
     OPERATOR),
    (31, "Collision Caused Abnormal Current", "The arm hit something: inspect the cell, check the payload "
     "settings and the collision sensitivity before clearing.", OPERATOR),
    (32, "Three-point drawing circle calculation error", "Not used by the cell: re-send the command.", SOFTWARE),
    (33, "Controller GPIO Error", "Check the controller GPIO module and power-cycle.", OPERATOR),
    (34, "Recording Timeout", "Not used by the cell (trajectory recording over 5 min): clear.", SOFTWARE),
    (35, "Safety Boundary Limit", "The TCP reached the controller's fence: move it back inside in manual mode "
     "and check the fence settings.", OPERATOR),
    (36, "The number of delay commands exceeds the limit", "Too many delayed commands queued: clear and re-send.",
     SOFTWARE),
    (37, "Abnormal movement in Manual Mode", "Check the TCP payload and mounting settings.", OPERATOR),
    (38, "Abnormal Joint Angle", "Press the control box e-stop and call support.", OPERATOR),
    (39, "Abnormal Communication Between Master and Slave IC of Power Board", "Call support.", OPERATOR),
    (40, "Solution failure of error-free joint trajectory", "Move the arm to another position and re-plan.",
     SOFTWARE),
    (41, "The content of the friction file is invalid.", "Power-cycle; call support if it repeats.", OPERATOR),
    (42, "The content of the calibration file is invalid.", "Power-cycle; call support if it repeats.", OPERATOR),
    (50, "Six-axis Force Torque Sensor read error", "Check the force-torque sensor.", OPERATOR),
    (51, "Six-axis Force Torque Sensor set mode error", "Check the force-torque sensor.", OPERATOR),
    (52, "Six-axis Force Torque Sensor set zero error", "Check the force-torque sensor.", OPERATOR),
    (53, "Six-axis Force Torque Sensor is overloaded or the reading exceeds the limit",
     "Remove the load from the sensor and check it.", OPERATOR),
    (60, "Linear speed exceeded limit in servo_j mode.", "The streamed trajectory moved the TCP too fast: "
     "lower --speed.", SOFTWARE),
    (110, "Robot Arm Base Board Communication Error", "Call support.", OPERATOR),
    (111, "Control Box External 485 Device Communication Error", "Check the control box RS-485 device; call "
     "support.", OPERATOR),
]
_W = [
    (11, "Current controller cache is full", "The controller dropped commands (buffer full): stop, clear, "
     "re-send slower.", SOFTWARE),
    (12, "User instruction parameter error", "The controller refused a command's parameters: a driver bug — "
     "report it.", SOFTWARE),
    (13, "User command control code does not exist", "The firmware does not know a command: check the "
     "firmware version against the SDK.", SOFTWARE),
    (14, "User instructions and parameters have no solution", "No IK / path for the command: re-plan.",
     SOFTWARE),
    (15, "Modbus cmd full", "Too many tool RS-485 (gripper) commands queued: clear and retry.", SOFTWARE),
]

ERRORS = {c: Code(c, t, a, k) for c, t, a, k in _E}
WARNINGS = {c: Code(c, t, a, k, "warning") for c, t, a, k in _W}
UNKNOWN_ERROR = "Unknown controller error: stop; check the code in the UFACTORY manual before clearing."
UNKNOWN_WARNING = "Unknown controller warning: stop; check the code in the UFACTORY manual."


def error(code: int) -> Code:
    return ERRORS.get(code) or Code(code, "Other Errors", UNKNOWN_ERROR, OPERATOR)


def warning(code: int) -> Code:
    return WARNINGS.get(code) or Code(code, "Other Warnings", UNKNOWN_WARNING, SOFTWARE, "warning")


def describe(code: int) -> str:
    return error(code).line()


def describe_warning(code: int) -> str:
    return warning(code).line()


def markdown_table() -> str:
    rows = ["| Code | SDK title | What the cell does / the operator does | Who clears |", "|---|---|---|---|"]
    for kind, table in (("C", ERRORS), ("W", WARNINGS)):
        for c in table.values():
            rows.append(f"| {kind}{c.code} | {c.title} | stop and report; {c.action} | {c.clear} |")
    rows.append(f"| C (other) | Other Errors | stop and report; {UNKNOWN_ERROR} | {OPERATOR} |")
    rows.append(f"| W (other) | Other Warnings | stop and report; {UNKNOWN_WARNING} | {SOFTWARE} |")
    return "\n".join(rows)
