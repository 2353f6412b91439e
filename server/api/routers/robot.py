"""The devices and the robot: status, emergency stop, clearing a fault, homing and jogging
(an operator's way out of a workspace dead end: a job that stopped with an axis at its
limit)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from fastapi import APIRouter
from sqlalchemy.orm import Session

from server.api import schemas
from server.api.auth import Operator, OperatorNow, Principal, Viewer
from server.api.deps import Ctx, DbSession, Id
from server.api.problems import ProblemError, conflict, openapi_problem_responses, rig_busy
from server.devices.interfaces import DeviceError, HexapodLimitError, HexapodLimits
from server.geometry.transforms import FloatArray
from server.services.lookups import load_biopsy
from server.services.meshes import Rig, RigBusyError
from server.services.runner import EmergencyStop, on_stop_lane
from server.store import repository as repo
from server.store.faults import storage_fault
from server.store.pending import (
    audit_entry,
    forget_local_audit,
    keep_audit_locally,
    replay_audit,
)

router = APIRouter(prefix="/api/v1", tags=["robot"], responses=openapi_problem_responses(401, 403))
#: How long the writer retries a stop's audit (a full disk, a locked database) before it
#: gives up (the stop itself has happened; the log keeps it).
AUDIT_RETRY_S = 600.0


@router.get("/devices", response_model=schemas.Devices)
def get_devices(ctx: Ctx, user: Viewer) -> schemas.Devices:
    """The drivers (simulated or not, connected, fault), the scan grid and the robot's pose as
    the hexapod reports it. Role: viewer."""
    rig = ctx.rig
    scanner, hexapod = rig.scanner, rig.hexapod
    return schemas.Devices(
        rig_id=rig.rig_id,
        rig_file=rig.config_path.name if rig.config_path is not None else None,
        scanner=schemas.DeviceStatus(
            name=scanner.name,
            simulated=scanner.simulated,
            connected=scanner.connected,
            fault=None,
        ),
        hexapod=schemas.DeviceStatus(
            name=hexapod.name,
            simulated=hexapod.simulated,
            connected=hexapod.connected,
            fault=hexapod.fault,
        ),
        grid=schemas.ScanGrid(
            preset=rig.preset.name,
            shape=scanner.shape,
            voxel_size_um=scanner.voxel_size_um,
            fov_mm=rig.preset.fov_mm,
        ),
        robot=robot_pose_or_none(rig),
        busy=rig.holder,
        sample=rig.sim.sample.name if rig.sim is not None else None,
    )


@router.post(
    "/robot/stop",
    response_model=schemas.RobotStop,
    responses=openapi_problem_responses(503),
)
async def emergency_stop(ctx: Ctx, user: OperatorNow) -> schemas.RobotStop:
    """Emergency stop: halts the robot now and ends any servo job, running or starting
    (``stopped`` within one control step, the reason says emergency; follow it at
    ``/api/v1/jobs/{id}/events``). The hexapod stays faulted until ``POST
    /api/v1/robot/clear-fault``. Answers 200 only once the controller confirmed that no axis
    moves; 503 ``halt-unconfirmed`` when it could not (a lost link it could not reconnect, a
    controller that does not answer): then press the controller's own stop button. Whatever
    else the server is doing, no database connection and no request worker stand in its way
    (the stop runs on threads of its own; the audit is logged locally first, then written).
    Role: operator."""
    done = await on_stop_lane(ctx.runner.emergency_stop, reason=f"emergency stop by {user.actor}")
    fault = ctx.rig.hexapod.fault
    message = _stop_message(done, fault=fault)
    detail: dict[str, object] = {
        "stopped_job_id": done.stopped_job_id,
        "halt_confirmed": done.halt.confirmed,
        "halt": done.halt.detail,
    }
    if done.ended_job_id is not None:
        detail |= {"ended_job_id": done.ended_job_id, "ended_state": done.ended_state}
    await on_stop_lane(
        audit_on_the_side,
        ctx,
        actor=user.actor,
        action="robot.stop",
        detail=detail | {"message": message},
    )
    if not done.halt.confirmed:
        raise ProblemError(
            503,
            message,
            kind="halt-unconfirmed",
            extra={"fault": fault, "stopped_job_id": done.stopped_job_id, "halt_confirmed": False},
        )
    return schemas.RobotStop(
        fault=fault,
        stopped_job_id=done.stopped_job_id,
        message=message,
        halt_confirmed=True,
        halted_q=list(done.halt.q) if done.halt.q is not None else None,
    )


def audit_on_the_side(ctx: Ctx, *, actor: str, action: str, detail: dict[str, object]) -> None:
    """An audit entry that must not wait for (or depend on) the database: kept in a local
    file first (replayed into the audit at the next start if the database never takes it),
    then handed to the store writer, which retries and removes the file once written."""
    entry = audit_entry(
        actor=actor, action=action, target="rig/0", detail=detail, rig_id=ctx.rig.rig_id
    )
    kept = keep_audit_locally(ctx.data_dir, entry)

    def write(session: Session) -> None:
        replay_audit(session, entry)

    ctx.writer.submit(
        write,
        what=f"the audit of {action}",
        give_up_after_s=AUDIT_RETRY_S,
        on_written=(lambda: forget_local_audit(kept)) if kept is not None else None,
    )


def _stop_message(done: EmergencyStop, *, fault: str | None) -> str:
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


@router.post(
    "/robot/clear-fault",
    response_model=schemas.RobotStop,
    responses=openapi_problem_responses(503),
)
def clear_robot_fault(ctx: Ctx, user: Operator) -> schemas.RobotStop:
    """Clear the hexapod's fault (after an emergency stop or a limit) so it may move again.
    Written to the audit first: with the database down it is refused (503) and the fault
    stays. A driver that lost its controller link reconnects, halts and reads the motion
    state first; 503 (the fault stays) while the controller cannot be reached or reports
    motion. Role: operator."""
    was = ctx.rig.hexapod.fault
    action = "robot.clear-fault"
    record_intent(ctx, user, action=action, what="clearing the fault", detail={"was": was})
    try:
        ctx.rig.hexapod.clear_fault()
    except DeviceError as exc:
        record_outcome(ctx, user, action=action, detail={"was": was, "refused": str(exc)})
        raise ProblemError(
            503,
            f"the fault is not cleared: {exc}",
            kind="hexapod-fault-kept",
            headers={"Retry-After": "5"},
        ) from None
    fault = ctx.rig.hexapod.fault
    record_outcome(ctx, user, action=action, detail={"was": was, "now": fault})
    message = (
        "the fault is cleared: the robot may move again"
        if fault is None
        else f"the hexapod is still faulted ({fault})"
    )
    return schemas.RobotStop(fault=fault, stopped_job_id=None, message=message)


_AXES = ("X", "Y", "Z", "U", "V", "W")
#: An axis this close to a limit, as a share of its range, is shown as near it.
NEAR_LIMIT_FRACTION = 0.1
#: Home: every axis at zero (the platform level and centred over its base).


def workspace_room(rig: Rig) -> list[schemas.AxisRoom]:
    """Each axis's position, travel limits and room to the nearer one."""
    q, limits = rig.hexapod.q(), rig.hexapod.limits
    out = []
    for i, axis in enumerate(_AXES):
        lo, hi = float(limits.q_min[i]), float(limits.q_max[i])
        room = min(float(q[i]) - lo, hi - float(q[i]))
        out.append(
            schemas.AxisRoom(
                axis=axis,  # type: ignore[arg-type]
                unit="mm" if i < 3 else "deg",
                position=float(q[i]),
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
    near = []
    for i, axis in enumerate(_AXES):
        lo, hi = float(limits.q_min[i]), float(limits.q_max[i])
        room = min(float(q[i]) - lo, hi - float(q[i]))
        if room < NEAR_LIMIT_FRACTION * (hi - lo):
            unit = " mm" if i < 3 else "°"
            limit = lo if float(q[i]) - lo < hi - float(q[i]) else hi
            near.append(
                f"{axis} = {float(q[i]):.2f}{unit} is {max(room, 0.0):.2f}{unit} from its limit "
                f"{limit:g}{unit}"
            )
    if not near:
        return None
    return (
        f"this reference was taken near the hexapod's travel limits ({'; '.join(near)}): a "
        "repositioning to it has only that much room left to correct a sample put back "
        "further that way; to keep room, home the robot (POST /api/v1/robot/home), re-mount "
        "the sample and acquire the reference again"
    )


def robot_pose(rig: Rig) -> schemas.RobotPose:
    hexapod = rig.hexapod
    return schemas.RobotPose(
        q=hexapod.q().tolist(),
        T_base_platform=hexapod.T_base_platform().tolist(),
        pivot_in_base_mm=hexapod.pivot_in_base_mm().tolist(),
        workspace=workspace_room(rig),
    )


def robot_pose_or_none(rig: Rig) -> schemas.RobotPose | None:
    """The pose, or None while the hexapod cannot report it (not connected, a lost link):
    ``GET /devices`` says so instead of failing."""
    if not rig.hexapod.connected:
        return None
    try:
        return robot_pose(rig)
    except DeviceError:
        return None


def record_intent(
    ctx: Ctx, user: Principal, *, action: str, what: str, detail: dict[str, object]
) -> None:
    """Write a robot command to the audit as intended, before it acts: no motion without a
    record. 503 in words (nothing acts) when the database cannot take it."""
    try:
        with ctx.db.session() as s:
            repo.audit(
                s,
                actor=user.actor,
                action=f"{action}.intended",
                target="rig/0",
                detail=detail,
                rig_id=ctx.rig.rig_id,
            )
    except Exception as exc:
        fault = storage_fault(exc)
        if fault is None:
            raise
        raise ProblemError(
            503,
            f"{what} is refused: it could not be written to the audit first ({fault.summary}), "
            f"and the robot does nothing unrecorded; nothing moved. {fault.advice} (the "
            "emergency stop still works: POST /api/v1/robot/stop)",
            kind="audit-unavailable",
            headers={"Retry-After": "10"},
        ) from None


def record_outcome(ctx: Ctx, user: Principal, *, action: str, detail: dict[str, object]) -> None:
    """The outcome of a command whose intent was recorded, written before the answer; if the
    database went away meanwhile, handed to the store writer, which retries (the command has
    acted: its answer does not wait for the database)."""
    rig_id = ctx.rig.rig_id

    def write(session: Session) -> None:
        repo.audit(
            session, actor=user.actor, action=action, target="rig/0", detail=detail, rig_id=rig_id
        )

    try:
        with ctx.db.session() as s:
            write(s)
    except Exception as exc:
        if storage_fault(exc) is None:
            raise
        ctx.writer.submit(write, what=f"the audit of {action}", give_up_after_s=AUDIT_RETRY_S)


def _move(ctx: Ctx, user: Principal, *, what: str, action: str, move: Callable[[], None]) -> None:
    """Claim the rig, refuse a faulted hexapod, record the intent, move, record the outcome."""
    rig = ctx.rig
    if rig.hexapod.fault is not None:
        raise conflict(
            f"the hexapod is faulted ({rig.hexapod.fault}); clear the fault first "
            "(POST /api/v1/robot/clear-fault)",
            kind="hexapod-fault",
        )
    try:
        q_before = rig.hexapod.q().tolist()
    except DeviceError as exc:
        raise ProblemError(503, f"{what} is refused: {exc}", kind="device") from None
    try:
        rig.try_claim(what)
    except RigBusyError as exc:
        raise rig_busy(exc) from None
    try:
        record_intent(ctx, user, action=action, what=what, detail={"from": q_before})
        move()
    except HexapodLimitError as exc:
        record_outcome(ctx, user, action=action, detail={"from": q_before, "refused": str(exc)})
        raise ProblemError(
            422,
            f"that move would leave the hexapod's workspace ({exc}); jog the other way "
            "or home the robot",
            kind="outside-workspace",
        ) from None
    except DeviceError as exc:
        record_outcome(ctx, user, action=action, detail={"from": q_before, "failed": str(exc)})
        raise ProblemError(
            503, f"{what} did not complete: {exc}", kind="device", extra={"from_q": q_before}
        ) from None
    finally:
        rig.release()
    pose = robot_pose_or_none(rig)
    record_outcome(
        ctx, user, action=action, detail={"from": q_before, "to": pose.q if pose else None}
    )


@router.post(
    "/robot/home", response_model=schemas.RobotPose, responses=openapi_problem_responses(409, 503)
)
def home_robot(ctx: Ctx, user: Operator) -> schemas.RobotPose:
    """Move the hexapod to its home pose (the rig file's ``home_q``; by default every axis at
    0: level, centred), e.g. after a job
    ended with an axis at its travel limit. The sample moves with the platform: take a new
    reference or put the sample back afterwards. 409 while the rig is busy or the hexapod is
    faulted. Role: operator."""
    _move(
        ctx,
        user,
        what="homing the robot",
        action="robot.home",
        move=lambda: ctx.rig.hexapod.move_absolute(ctx.rig.home_q),
    )
    return robot_pose(ctx.rig)


@router.post(
    "/robot/jog",
    response_model=schemas.RobotPose,
    responses=openapi_problem_responses(409, 422, 503),
)
def jog_robot(body: schemas.JogRequest, ctx: Ctx, user: Operator) -> schemas.RobotPose:
    """Move the platform's pivot by a small step (at most 1 mm per axis and 5° per θu
    component, and within the rig's largest step) in the hexapod's base frame. 422 when the
    step would leave the workspace (the robot does not move). Role: operator."""
    safety = ctx.rig.safety
    t, r = np.asarray(body.translation_mm), np.asarray(body.rotation_deg)
    if np.linalg.norm(t) > safety.max_step_mm or np.linalg.norm(r) > safety.max_step_deg:
        raise ProblemError(
            422,
            f"a jog moves at most {safety.max_step_mm:g} mm and {safety.max_step_deg:g}° at a "
            "time on this rig; split it into smaller steps",
            kind="jog-too-large",
        )
    target = ctx.rig.hexapod.q_after_relative(translation_mm=t, rotation_deg=r)
    limits = ctx.rig.hexapod.limits
    if not limits.contains(target):  # refused here, so the hexapod is not faulted by it
        beyond = limits.beyond_words(target)
        raise ProblemError(
            422,
            f"that jog would leave the hexapod's workspace: {', '.join(beyond)}; jog the "
            "other way or home the robot (POST /api/v1/robot/home)",
            kind="outside-workspace",
        )
    _move(
        ctx,
        user,
        what="jogging the robot",
        action="robot.jog",
        move=lambda: ctx.rig.hexapod.move_relative(translation_mm=t, rotation_deg=r),
    )
    return robot_pose(ctx.rig)


@router.post(
    "/robot/go-to-biopsy/{biopsy_id}",
    response_model=schemas.RobotPose,
    responses=openapi_problem_responses(404, 409, 422, 503),
)
def go_to_biopsy(biopsy_id: Id, ctx: Ctx, session: DbSession, user: Operator) -> schemas.RobotPose:
    """Move the hexapod back to the axes a biopsy was acquired at (its ``robot_q``), e.g. to
    look at a sample again where its reference was taken. The sample moves with the platform.
    422 when that pose lies outside this rig's travel limits (the robot does not move); 409
    while the rig is busy or the hexapod is faulted, or when the biopsy was taken on another
    rig (its axes are that rig's hexapod's, about that rig's base: they say nothing of where
    the sample would lie here). Role: operator."""
    biopsy = load_biopsy(session, biopsy_id)
    if biopsy.rig_id != ctx.rig.rig_id:
        raise ProblemError(
            409,
            f"biopsy {biopsy_id} was taken on rig {biopsy.rig_id!r}, this is {ctx.rig.rig_id!r}: "
            "its robot pose is that rig's hexapod's and says nothing of this one; reposition "
            f"to it instead (POST /api/v1/biopsies/{biopsy_id}/reposition: the servo matches "
            "the sample's pose under the scanner, with this rig's own calibration)",
            kind="other-rig",
        )
    target = np.asarray(biopsy.robot_q, dtype=np.float64)
    limits = ctx.rig.hexapod.limits
    if target.shape != (6,) or not limits.contains(target):
        raise ProblemError(
            422,
            f"biopsy {biopsy_id} was taken at axes outside this rig's travel limits; home the "
            "robot (POST /api/v1/robot/home) instead",
            kind="outside-workspace",
        )
    _move(
        ctx,
        user,
        what=f"moving the robot to biopsy {biopsy_id}'s pose",
        action="robot.go-to-biopsy",
        move=lambda: ctx.rig.hexapod.move_absolute(target),
    )
    return robot_pose(ctx.rig)
