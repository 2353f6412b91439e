"""The robot's commands: homing, jogging, going to a biopsy's axes, clearing a fault, and the
emergency stop; each written to the audit.

A command that moves is written to the audit as intended before it acts, then its outcome
(``robot_audit``). The emergency stop depends on no database connection and no request
worker: it runs on the stop lane (``server.services.runner.STOP_LANE``), and its audit is kept
in a local file first, then handed to the store writer (``audit_on_the_side``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
from sqlalchemy.orm import Session

from server.devices.interfaces import DeviceError, Hexapod, HexapodLimitError, HexapodLimits
from server.geometry.transforms import FloatArray
from server.services.context import Context
from server.services.errors import Conflict, DeviceFailure, Unprocessable
from server.services.lookups import load_biopsy
from server.services.robot_audit import audit_on_the_side, record_intent, record_outcome
from server.services.runner import EmergencyStop, on_stop_lane

#: How long a refused clearing of a fault asks a client to wait (the controller keeps it).
FAULT_KEPT_RETRY_AFTER_S = 5
Axis = Literal["X", "Y", "Z", "U", "V", "W"]
AXES: tuple[Axis, ...] = ("X", "Y", "Z", "U", "V", "W")
#: An axis this close to a limit, as a share of its range, is shown as near it.
NEAR_LIMIT_FRACTION = 0.1


@dataclasses.dataclass(frozen=True)
class AxisRoom:
    """One axis's position against its travel limits."""

    axis: Axis
    unit: Literal["mm", "deg"]
    position: float
    min: float
    max: float
    room: float
    """The distance to the nearer limit (the axis's unit)."""
    near_limit: bool
    """Within ``NEAR_LIMIT_FRACTION`` of the axis's range of a limit."""


def workspace_room(q: Sequence[float] | FloatArray, limits: HexapodLimits) -> list[AxisRoom]:
    """Each axis's position, travel limits and room to the nearer one."""
    out = []
    for i, axis in enumerate(AXES):
        lo, hi, at = float(limits.q_min[i]), float(limits.q_max[i]), float(q[i])
        room = min(at - lo, hi - at)
        out.append(
            AxisRoom(
                axis=axis,
                unit="mm" if i < 3 else "deg",
                position=at,
                min=lo,
                max=hi,
                room=room,
                near_limit=room < NEAR_LIMIT_FRACTION * (hi - lo),
            )
        )
    return out


def limit_warning(q: FloatArray, limits: HexapodLimits) -> str | None:
    """Words for a reference taken with an axis near its travel limit (None when every axis
    has room): a repositioning to it can only correct that far the other way."""
    near = [
        f"{a.axis} = {a.position:.2f}{unit} is {max(a.room, 0.0):.2f}{unit} from its "
        f"limit {limit:g}{unit}"
        for a, unit, limit in _near_limits(q, limits)
    ]
    if not near:
        return None
    return (
        f"this reference was taken near the hexapod's travel limits ({'; '.join(near)}): a "
        "repositioning to it has only that much room left to correct a sample put back "
        "further that way; to keep room, home the robot (POST /api/v1/robot/home), re-mount "
        "the sample and acquire the reference again"
    )


def start_warnings(q: FloatArray, limits: HexapodLimits) -> list[str]:
    """Words for a job started with an axis near its travel limit (``near_limit``), one per
    axis: the correction may need room the robot lacks that way (the job would then end on
    the ``home_robot`` remedy)."""
    return [
        f"the hexapod is {max(a.room, 0.0):.2f}{unit} from its {a.axis} travel limit "
        f"({limit:+g}{unit}; {a.axis} = {a.position:.2f}{unit}): the correction may "
        "need room it lacks; home the robot first (POST /api/v1/robot/home)"
        for a, unit, limit in _near_limits(q, limits)
    ]


def _near_limits(q: FloatArray, limits: HexapodLimits) -> list[tuple[AxisRoom, str, float]]:
    """Each axis near its travel limit (``near_limit``): its room, its unit in words and the
    nearer limit."""
    out = []
    for a in workspace_room(q, limits):
        if a.near_limit:
            unit = " mm" if a.unit == "mm" else "°"
            out.append((a, unit, a.min if a.position - a.min < a.max - a.position else a.max))
    return out


@dataclasses.dataclass(frozen=True)
class RobotPose:
    """The robot's pose as the hexapod reports it."""

    q: list[float]
    """Axes X, Y, Z (mm), U, V, W (deg)."""
    T_base_platform: list[list[float]]
    pivot_in_base_mm: list[float]
    workspace: list[AxisRoom]


def robot_pose(hexapod: Hexapod) -> RobotPose:
    return RobotPose(
        q=hexapod.q().tolist(),
        T_base_platform=hexapod.T_base_platform().tolist(),
        pivot_in_base_mm=hexapod.pivot_in_base_mm().tolist(),
        workspace=workspace_room(hexapod.q(), hexapod.limits),
    )


def robot_pose_or_none(hexapod: Hexapod) -> RobotPose | None:
    """The pose, or None while the hexapod cannot report it (not connected, a lost link)."""
    if not hexapod.connected:
        return None
    try:
        return robot_pose(hexapod)
    except DeviceError:
        return None


def move(ctx: Context, *, actor: str, what: str, action: str, motion: Callable[[], None]) -> None:
    """Refuse a faulted hexapod, claim the rig, record the intent, move, record the outcome."""
    rig = ctx.rig
    if rig.hexapod.fault is not None:
        raise Conflict(
            f"the hexapod is faulted ({rig.hexapod.fault}); clear the fault first "
            "(POST /api/v1/robot/clear-fault)",
            kind="hexapod-fault",
        )
    try:
        q_before = rig.hexapod.q().tolist()
    except DeviceError as exc:
        raise DeviceFailure(f"{what} is refused: {exc}", kind="device") from None
    rig.try_claim(what)
    try:
        record_intent(ctx, actor=actor, action=action, what=what, detail={"from": q_before})
        motion()
    except HexapodLimitError as exc:
        record_outcome(
            ctx, actor=actor, action=action, detail={"from": q_before, "refused": str(exc)}
        )
        raise Unprocessable(
            f"that move would leave the hexapod's workspace ({exc}); jog the other way "
            "or home the robot",
            kind="outside-workspace",
        ) from None
    except DeviceError as exc:
        record_outcome(
            ctx, actor=actor, action=action, detail={"from": q_before, "failed": str(exc)}
        )
        raise DeviceFailure(
            f"{what} did not complete: {exc}", kind="device", extra={"from_q": q_before}
        ) from None
    finally:
        rig.release()
    pose = robot_pose_or_none(rig.hexapod)
    to = pose.q if pose else None
    record_outcome(ctx, actor=actor, action=action, detail={"from": q_before, "to": to})


def home(ctx: Context, *, actor: str) -> None:
    """Move the hexapod to the rig's home axes."""
    hexapod, home_q = ctx.rig.hexapod, ctx.rig.home_q
    move(
        ctx,
        actor=actor,
        what="homing the robot",
        action="robot.home",
        motion=lambda: hexapod.move_absolute(home_q),
    )


def jog(
    ctx: Context, *, actor: str, translation_mm: Sequence[float], rotation_deg: Sequence[float]
) -> None:
    """Move the platform's pivot by a small step in the hexapod's base frame, within the
    rig's largest step and the travel limits (Unprocessable, nothing moves, beyond them)."""
    safety, hexapod = ctx.rig.safety, ctx.rig.hexapod
    t, r = np.asarray(translation_mm), np.asarray(rotation_deg)
    if np.linalg.norm(t) > safety.max_step_mm or np.linalg.norm(r) > safety.max_step_deg:
        raise Unprocessable(
            f"a jog moves at most {safety.max_step_mm:g} mm and {safety.max_step_deg:g}° at a "
            "time on this rig; split it into smaller steps",
            kind="jog-too-large",
        )
    target = hexapod.q_after_relative(translation_mm=t, rotation_deg=r)
    limits = hexapod.limits
    if not limits.contains(target):  # refused here, so the hexapod is not faulted by it
        beyond = limits.beyond_words(target)
        raise Unprocessable(
            f"that jog would leave the hexapod's workspace: {', '.join(beyond)}; jog the "
            "other way or home the robot (POST /api/v1/robot/home)",
            kind="outside-workspace",
        )
    move(
        ctx,
        actor=actor,
        what="jogging the robot",
        action="robot.jog",
        motion=lambda: hexapod.move_relative(translation_mm=t, rotation_deg=r),
    )


def go_to_biopsy(ctx: Context, session: Session, *, actor: str, biopsy_id: int) -> None:
    """Move the hexapod back to the axes a biopsy of this rig was acquired at."""
    biopsy = load_biopsy(session, biopsy_id)
    rig = ctx.rig
    if biopsy.rig_id != rig.rig_id:
        raise Conflict(
            f"biopsy {biopsy_id} was taken on rig {biopsy.rig_id!r}, this is {rig.rig_id!r}: "
            "its robot pose is that rig's hexapod's and says nothing of this one; reposition "
            f"to it instead (POST /api/v1/biopsies/{biopsy_id}/reposition: the servo matches "
            "the sample's pose under the scanner, with this rig's own calibration)",
            kind="other-rig",
        )
    target = np.asarray(biopsy.robot_q, dtype=np.float64)
    if target.shape != (6,) or not rig.hexapod.limits.contains(target):
        raise Unprocessable(
            f"biopsy {biopsy_id} was taken at axes outside this rig's travel limits; home the "
            "robot (POST /api/v1/robot/home) instead",
            kind="outside-workspace",
        )
    move(
        ctx,
        actor=actor,
        what=f"moving the robot to biopsy {biopsy_id}'s pose",
        action="robot.go-to-biopsy",
        motion=lambda: rig.hexapod.move_absolute(target),
    )


# -- faults and the emergency stop ----------------------------------------------------------
def clear_fault(ctx: Context, *, actor: str) -> tuple[str | None, str]:
    """Clear the hexapod's fault, recorded first: (the fault now, what happened in words).
    DeviceFailure (the fault stays) when the controller refuses."""
    hexapod = ctx.rig.hexapod
    was = hexapod.fault
    action = "robot.clear-fault"
    record_intent(ctx, actor=actor, action=action, what="clearing the fault", detail={"was": was})
    try:
        hexapod.clear_fault()
    except DeviceError as exc:
        record_outcome(ctx, actor=actor, action=action, detail={"was": was, "refused": str(exc)})
        raise DeviceFailure(
            f"the fault is not cleared: {exc}",
            kind="hexapod-fault-kept",
            retry_after_s=FAULT_KEPT_RETRY_AFTER_S,
        ) from None
    fault = hexapod.fault
    record_outcome(ctx, actor=actor, action=action, detail={"was": was, "now": fault})
    message = (
        "the fault is cleared: the robot may move again"
        if fault is None
        else f"the hexapod is still faulted ({fault})"
    )
    return fault, message


@dataclasses.dataclass(frozen=True)
class Halted:
    """An emergency stop whose halt the controller confirmed."""

    fault: str | None
    stopped_job_id: int | None
    message: str
    halted_q: list[float] | None


async def emergency_stop(ctx: Context, *, actor: str) -> Halted:
    """Halt the robot now and end any job, running or starting; audited on the side. Returns
    only once the controller confirmed the halt; DeviceFailure ``halt-unconfirmed`` (what to
    do in words) when it could not."""
    done, fault, message = await on_stop_lane(_halt_and_audit, ctx, actor=actor)
    if not done.halt.confirmed:
        raise DeviceFailure(
            message,
            kind="halt-unconfirmed",
            extra={"fault": fault, "stopped_job_id": done.stopped_job_id, "halt_confirmed": False},
        )
    halted_q = list(done.halt.q) if done.halt.q is not None else None
    return Halted(
        fault=fault, stopped_job_id=done.stopped_job_id, message=message, halted_q=halted_q
    )


def _halt_and_audit(ctx: Context, *, actor: str) -> tuple[EmergencyStop, str | None, str]:
    """The halt, then its audit entry on disk, in one trip to the stop lane (under a flood
    each trip back to the event loop waits for the GIL): what it did, the fault, in words."""
    done = ctx.runner.emergency_stop(reason=f"emergency stop by {actor}")
    fault = ctx.rig.hexapod.fault
    message = stop_message(done, fault=fault)
    detail: dict[str, object] = {
        "stopped_job_id": done.stopped_job_id,
        "halt_confirmed": done.halt.confirmed,
        "halt": done.halt.detail,
    }
    if done.ended_job_id is not None:
        detail |= {"ended_job_id": done.ended_job_id, "ended_state": done.ended_state}
    audit_on_the_side(ctx, actor=actor, action="robot.stop", detail=detail | {"message": message})
    return done, fault, message


def stop_message(done: EmergencyStop, *, fault: str | None) -> str:
    """What an emergency stop did, as it happened: a job whose end won the race is not said
    to have been stopped by it, and the robot is said to be halted only when its controller
    confirmed it."""
    halted = (
        "the robot is halted (the controller confirmed it)"
        if done.halt.confirmed
        else f"the halt is NOT confirmed: {done.halt.detail}"
    )
    if done.stopped_job_id is not None:
        what = (
            f"{halted}; job {done.stopped_job_id} is stopped (it ends 'stopped' within one "
            "control step and begins no scan or move)"
        )
    elif done.ended_job_id is not None:
        what = f"no job was running (job {done.ended_job_id} had just {done.ended_state}); {halted}"
    else:
        what = f"no job was running; {halted}"
    if fault is not None and done.halt.confirmed:
        what += "; it stays faulted until an operator clears it (POST /api/v1/robot/clear-fault)"
    return what
