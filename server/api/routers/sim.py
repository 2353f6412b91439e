"""Simulator controls: put the sample back at a pose, upload sample meshes (404 on real
devices)."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, File, Form, Path, Response, UploadFile, status

from server.api import schemas
from server.api.auth import Operator, Viewer
from server.api.deps import Ctx
from server.api.problems import (
    ProblemError,
    conflict,
    not_found,
    openapi_problem_responses,
    rig_busy,
)
from server.devices.sim.rig import SimulatedRig
from server.devices.sim.samples import SampleMeshError, SampleModel, visible_margin_mm
from server.geometry.transforms import T_to_pose, pose_to_T
from server.services.meshes import MESH_KINDS, RigBusyError
from server.store import repository as repo

MESH_NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,63}$"
MeshName = schemas.label(max_length=64, pattern=MESH_NAME_PATTERN)
"""An uploaded mesh's name (as ``devices.MESH_NAME``, which the library checks again)."""
#: A mesh's kind (``devices.MESH_KINDS``, which the library checks again), an enum here.
MeshKind = Literal[MESH_KINDS]  # type: ignore[valid-type]

router = APIRouter(
    prefix="/api/v1/sim",
    tags=["simulator"],
    responses=openapi_problem_responses(401, 403, 404, 422),
)


def _sim(ctx: Ctx) -> SimulatedRig:
    if ctx.rig.sim is None:
        raise ProblemError(
            404, "the rig runs real devices: there is no simulator to control", kind="no-simulator"
        )
    return ctx.rig.sim


def _mesh_out(model: SampleModel, *, procedural: bool) -> schemas.Mesh:
    V = np.asarray(model.mesh.vertices)
    return schemas.Mesh(
        name=model.name,
        kind=model.kind,
        procedural=procedural,
        n_vertices=len(V),
        n_triangles=len(model.mesh.triangles),
        extent_mm=(V.max(axis=0) - V.min(axis=0)).tolist() if len(V) else [0.0, 0.0, 0.0],
    )


def _model(ctx: Ctx, name: str) -> SampleModel:
    try:
        return ctx.meshes.get(name)
    except KeyError:
        raise ProblemError(
            422,
            f"unknown sample {name!r}; choose one of {', '.join(ctx.meshes.names())} "
            "or upload a mesh (POST /api/v1/sim/meshes)",
            kind="unknown-sample",
        ) from None
    except SampleMeshError as exc:
        raise ProblemError(422, str(exc), kind="bad-mesh") from None


@router.post(
    "/placement", response_model=schemas.Placement, responses=openapi_problem_responses(409)
)
def place_sample(body: schemas.PlacementRequest, ctx: Ctx, user: Operator) -> schemas.Placement:
    """A person puts the sample back: its frame at ``translation_mm``/``rotation_deg`` in the
    oct frame (table2.json's pose), or at a random pose (``random``, ``seed``). Answers with
    the true pose set. It is another day by default (``new_session``): the simulated scanner
    starts a new session. 422 when the sample would leave the field of view, 409 while the
    rig is busy. Role: operator."""
    sim = _sim(ctx)
    # With a change and no sample named, the change applies to the current sample's reference.
    chosen = _model(ctx, body.sample) if body.sample is not None else None
    try:
        ctx.rig.try_claim("a sample placement")
    except RigBusyError as exc:
        raise rig_busy(exc) from None
    try:
        previous = (sim.sample, sim.T_platform_mesh.copy())
        try:
            if body.random:
                T = sim.place_sample_randomly(seed=body.seed, sample=chosen, change=body.change)
            else:
                assert body.translation_mm is not None
                assert body.rotation_deg is not None
                pose = [*body.translation_mm, *body.rotation_deg]
                T = sim.place_sample(
                    T_oct_sample=pose_to_T(pose), sample=chosen, change=body.change
                )
        except ValueError as exc:  # a change that leaves too little of the sample
            sim.set_sample(previous[0])
            sim.T_platform_mesh = previous[1]
            raise ProblemError(
                422, f"the change cannot be applied: {exc}; ask for less", kind="bad-change"
            ) from None
        model = sim.sample  # the changed one, if changed
        margin = visible_margin_mm(model, T_oct_sample=T, fov_mm=ctx.rig.preset.fov_mm)
        if margin < 0:
            sim.set_sample(previous[0])
            sim.T_platform_mesh = previous[1]
            raise ProblemError(
                422,
                f"the sample would leave the field of view by {-margin:.3f} mm; "
                "choose a pose closer to the middle (the FOV is "
                f"{' x '.join(f'{v:.2f}' for v in ctx.rig.preset.fov_mm)} mm)",
                kind="out-of-view",
            )
        if body.new_session:
            sim.new_session()
    finally:
        ctx.rig.release()
    pose6 = T_to_pose(T)
    session = sim.scanner.session
    with ctx.db.session() as s:
        repo.audit(
            s,
            actor=user.actor,
            action="sim.placement",
            target="rig/0",
            detail={
                "sample": model.name,
                "pose": pose6,
                "random": body.random,
                "seed": body.seed,
                "change": [c.model_dump(exclude_none=True) for c in body.change or []],
                "new_session": body.new_session,
            },
        )
    return schemas.Placement(
        sample=model.name,
        translation_mm=pose6[:3].tolist(),
        rotation_deg=pose6[3:].tolist(),
        T_oct_sample=T.tolist(),
        visible_margin_mm=margin,
        true_scale_change_pct=sim.true_scale_change_pct(),
        session_brightness_db=None if session is None else session.brightness_db,
        session_noise_floor_db=None if session is None else session.noise_floor_db,
    )


@router.post(
    "/meshes",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.Mesh,
    responses=openapi_problem_responses(409, 413),
)
def upload_mesh(
    ctx: Ctx,
    user: Operator,
    response: Response,
    file: Annotated[UploadFile, File(description="STL, PLY or OBJ, in mm")],
    name: Annotated[
        MeshName,
        Form(description="1-64 lowercase letters, digits, '-' or '_' (its URL and file name)"),
    ],
    kind: Annotated[MeshKind, Form(description=f"one of {', '.join(MESH_KINDS)}")] = "tissue",
) -> schemas.Mesh:
    """Upload a sample mesh (STL, PLY or OBJ: a file name ending .stl, .ply or .obj; in mm,
    fitting the 8 x 9 x 3.5 mm field of view) for later placements. Its header is checked
    before it is parsed: a vertex or face count the file's size cannot hold, or above the
    limits, is a 422 that says which. 422 with the reason when it cannot be used. Role:
    operator."""
    _sim(ctx)
    try:
        schemas.refuse_invisible(file.filename or "")
    except ValueError as exc:
        raise ProblemError(422, f"the file name {exc}", kind="bad-mesh") from None
    data = file.file.read()
    try:
        model = ctx.meshes.add(name=name, filename=file.filename or "", data=data, kind=kind)
    except FileExistsError as exc:
        raise conflict(str(exc), kind="mesh-exists") from None
    except (SampleMeshError, ValueError) as exc:
        raise ProblemError(422, str(exc), kind="bad-mesh") from None
    with ctx.db.session() as s:
        repo.audit(
            s,
            actor=user.actor,
            action="sim.mesh.upload",
            target=f"mesh/{model.name}",
            detail={"filename": file.filename, "bytes": len(data), "kind": kind},
        )
    response.headers["Location"] = f"/api/v1/sim/meshes/{model.name}"
    return _mesh_out(model, procedural=False)


@router.get("/meshes", response_model=list[schemas.Mesh])
def list_meshes(ctx: Ctx, user: Viewer) -> list[schemas.Mesh]:
    """The samples a placement can use: the procedural ones and the uploaded meshes.
    Role: viewer."""
    _sim(ctx)
    out = []
    for name in ctx.meshes.names():
        try:
            model = ctx.meshes.get(name)
        except (KeyError, SampleMeshError):
            continue
        out.append(_mesh_out(model, procedural=name in ctx.meshes.procedural_names))
    return out


@router.get("/meshes/{name}", response_model=schemas.Mesh)
def get_mesh(
    name: Annotated[str, Path(pattern=MESH_NAME_PATTERN, description="a mesh's name")],
    ctx: Ctx,
    user: Viewer,
) -> schemas.Mesh:
    """One sample model. Role: viewer."""
    _sim(ctx)
    try:
        model = ctx.meshes.get(name)
    except (KeyError, SampleMeshError):
        raise not_found("sample mesh", repr(name)) from None
    return _mesh_out(model, procedural=name in ctx.meshes.procedural_names)
