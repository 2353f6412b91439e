"""The devices and the robot: status, emergency stop, clearing a fault, homing and jogging
(an operator's way out of a workspace dead end: a job that stopped with an axis at its
limit). The commands are the robot service's (``server.services.robot``)."""

from __future__ import annotations

import dataclasses

from fastapi import APIRouter

from server.api import schemas
from server.api.auth import Operator, OperatorNow, Viewer
from server.api.deps import Ctx, DbSession, Id
from server.api.problems import openapi_problem_responses
from server.rigs import Rig
from server.services import robot

router = APIRouter(prefix="/api/v1", tags=["robot"], responses=openapi_problem_responses(401, 403))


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
            state=scanner.state.value,
        ),
        hexapod=schemas.DeviceStatus(
            name=hexapod.name,
            simulated=hexapod.simulated,
            connected=hexapod.connected,
            fault=hexapod.fault,
            state=hexapod.state.value,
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
    (the stop runs on threads of its own; its audit entry is on this server's disk before the
    answer, unless the disk refuses it, which is logged, then written to the database).
    Role: operator."""
    halted = await robot.emergency_stop(ctx, actor=user.actor)
    return schemas.RobotStop(
        fault=halted.fault,
        stopped_job_id=halted.stopped_job_id,
        message=halted.message,
        halt_confirmed=True,
        halted_q=halted.halted_q,
    )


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
    fault, message = robot.clear_fault(ctx, actor=user.actor)
    return schemas.RobotStop(fault=fault, stopped_job_id=None, message=message)


def robot_pose(rig: Rig) -> schemas.RobotPose:
    return pose_out(robot.robot_pose(rig.hexapod))


def robot_pose_or_none(rig: Rig) -> schemas.RobotPose | None:
    """The pose, or None while the hexapod cannot report it: ``GET /devices`` says so
    instead of failing."""
    pose = robot.robot_pose_or_none(rig.hexapod)
    return None if pose is None else pose_out(pose)


def pose_out(pose: robot.RobotPose) -> schemas.RobotPose:
    return schemas.RobotPose(
        q=pose.q,
        T_base_platform=pose.T_base_platform,
        pivot_in_base_mm=pose.pivot_in_base_mm,
        workspace=[schemas.AxisRoom(**dataclasses.asdict(a)) for a in pose.workspace],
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
    robot.home(ctx, actor=user.actor)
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
    robot.jog(
        ctx, actor=user.actor, translation_mm=body.translation_mm, rotation_deg=body.rotation_deg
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
    robot.go_to_biopsy(ctx, session, actor=user.actor, biopsy_id=biopsy_id)
    return robot_pose(ctx.rig)
