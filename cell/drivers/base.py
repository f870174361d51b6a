"""The arm interface every driver (twin, real xArm) implements, and plan execution over it.

Units: joints in rad, gripper as the opening between the pads in metres (0 .. 0.085; the
real xArm gripper's 0 .. 850). Trajectories are `cell.planner.timing.Trajectory`: the driver
plays the samples; it checks that the trajectory starts where the arm is and respects the
limits, but it does not plan and does not check collisions (the planner's `validate` did).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class ErrorCode(IntEnum):
    OK = 0
    ESTOP = 1              # emergency stop: clear_error() before moving again
    TRACKING = 2           # the arm left the commanded trajectory by more than the tolerance
    BAD_TRAJECTORY = 3     # refused: breaks a limit or does not start at the current joints
    NOT_CONNECTED = 4
    GRASP_FAILED = 5       # plan execution: the gripper closed on nothing


class WarningCode(IntEnum):
    NONE = 0
    GRASP_EMPTY = 1        # the gripper closed on nothing


class DriverError(RuntimeError):
    def __init__(self, code: ErrorCode, detail: str = ""):
        super().__init__(f"{code.name}: {detail}" if detail else code.name)
        self.code = code
        self.detail = detail


@dataclass
class ArmState:
    joints: np.ndarray
    velocities: np.ndarray
    gripper: float                      # opening between the pads [m]
    holding: bool = False
    error_code: int = ErrorCode.OK
    warning_code: int = WarningCode.NONE
    time: float = 0.0                   # driver clock [s]


class Arm(ABC):
    """A 7-joint arm with a parallel gripper."""

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def state(self) -> ArmState: ...

    @abstractmethod
    def execute(self, trajectory) -> None:
        """Play a trajectory to its end; DriverError on refusal or failure."""

    @abstractmethod
    def gripper_open(self) -> None: ...

    @abstractmethod
    def gripper_close(self) -> None: ...

    @abstractmethod
    def gripper_position(self, width: float) -> None: ...

    @abstractmethod
    def stop(self) -> None:
        """Hold the current position (a normal stop)."""

    @abstractmethod
    def estop(self) -> None:
        """Stop and latch ErrorCode.ESTOP."""

    @abstractmethod
    def clear_error(self) -> None: ...

    @abstractmethod
    def home(self) -> None:
        """A direct joint move to the home configuration (no collision check: use it only
        where the way is known to be clear)."""

    def close(self) -> None:
        pass

    # arms that can undo (the twin) override these
    transactional = False

    def save(self):
        raise NotImplementedError

    def restore(self, snapshot) -> None:
        raise NotImplementedError

    def discard(self, snapshot) -> None:
        pass


@dataclass
class ExecResult:
    ok: bool
    phase: str | None = None            # the segment that failed
    error: ErrorCode | None = None
    detail: str = ""
    restored: bool = False              # the arm (twin) was put back as it was before
    info: dict = field(default_factory=dict)

    @property
    def why(self) -> str:
        """One line: the phase, the error code, the detail."""
        return f"{self.phase}: {self.error.name if self.error else ''} {self.detail}".strip()


def run_segment(arm: Arm, seg) -> None:
    """One phase of a pick-and-place: its motion, then its gripper action (a close that
    holds nothing is GRASP_FAILED)."""
    if seg.trajectory is not None:
        arm.execute(seg.trajectory)
    if seg.gripper == "close":
        arm.gripper_close()
        if not arm.state().holding:
            raise DriverError(ErrorCode.GRASP_FAILED, "the gripper closed on nothing")
    elif seg.gripper == "open":
        arm.gripper_open()


def execute_plan(arm: Arm, plan) -> ExecResult:
    """Play a PlanResult's segments in order. A plan that failed to plan is not sent. On a
    driver error a transactional arm (the twin) is restored, so a failed step is a no-op."""
    if not plan.ok:
        return ExecResult(False, plan.phase, None, f"not planned: {plan.failure}")
    snap = arm.save() if arm.transactional else None
    phase = None
    try:
        for seg in plan.segments:
            phase = seg.name
            run_segment(arm, seg)
        return ExecResult(True)
    except DriverError as e:
        restored = False
        if snap is not None:
            arm.restore(snap)
            restored = True
        return ExecResult(False, phase, e.code, e.detail or str(e), restored)
    finally:
        if snap is not None:
            arm.discard(snap)
