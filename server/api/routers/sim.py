"""Simulator controls: put the sample back at a pose, start a new scanner session, upload
sample meshes (404 on real devices)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, File, Form, Path, Response, UploadFile, status

from server.api import schemas
from server.api.auth import Operator, Viewer
from server.api.deps import Ctx
from server.api.problems import ProblemError, not_found, openapi_problem_responses
from server.devices.sim.samples import SampleMeshError, SampleModel
from server.services import placement
from server.services.meshes import MESH_KINDS, MeshKind

MESH_NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,63}$"
MeshName = Annotated[str, schemas.Label(64, pattern=MESH_NAME_PATTERN)]
"""An uploaded mesh's name (as ``devices.MESH_NAME``, which the library checks again)."""
# A mesh's kind: ``MeshKind`` (``MESH_KINDS``, which the library checks again), an enum here.

router = APIRouter(
    prefix="/api/v1/sim",
    tags=["simulator"],
    responses=openapi_problem_responses(401, 403, 404, 422),
)


def _mesh_out(model: SampleModel, *, procedural: bool) -> schemas.Mesh:
    return schemas.Mesh(
        name=model.name,
        kind=model.kind,
        procedural=procedural,
        n_vertices=len(model.mesh.vertices),
        n_triangles=len(model.mesh.triangles),
        extent_mm=placement.mesh_extent_mm(model),
    )


@router.post(
    "/placement", response_model=schemas.Placement, responses=openapi_problem_responses(409)
)
def place_sample(body: schemas.PlacementRequest, ctx: Ctx, user: Operator) -> schemas.Placement:
    """A person puts the sample back: its frame at ``translation_mm``/``rotation_deg`` in the
    oct frame (table2.json's pose), or at a random pose (``random``, ``seed``). Answers with
    the true pose set. It is another day by default (``new_session``): the simulated scanner
    starts a new session. 422 when the sample would leave the field of view, 409 while the
    rig is busy. Role: operator."""
    pose = None if body.random else [*(body.translation_mm or ()), *(body.rotation_deg or ())]
    placed = placement.place_sample(
        ctx,
        actor=user.actor,
        pose=pose,
        seed=body.seed,
        sample=body.sample,
        change=body.change,
        new_session=body.new_session,
        artefacts=body.artefacts,
    )
    pose6 = placed.pose
    return schemas.Placement(
        sample=placed.sample,
        translation_mm=pose6[:3].tolist(),
        rotation_deg=pose6[3:].tolist(),
        T_oct_sample=placed.T_oct_sample.tolist(),
        visible_margin_mm=placed.visible_margin_mm,
        true_scale_change_pct=placed.true_scale_change_pct,
        session_brightness_db=placed.session_brightness_db,
        session_noise_floor_db=placed.session_noise_floor_db,
        artefacts=placed.artefacts,
    )


@router.post(
    "/new-session", response_model=schemas.SimSession, responses=openapi_problem_responses(409)
)
def new_session(
    ctx: Ctx,
    user: Operator,
    # Optional, and never null in the document (generators send nothing for "no body").
    body: Annotated[schemas.NewSessionRequest, Body(default_factory=schemas.NewSessionRequest)],
) -> schemas.SimSession:
    """The simulated scanner switched off and on again, the sample left where it lies (a
    placement does this too unless its ``new_session`` is false): another day, as between a
    reference and its follow-up. At rig realism the session's brightness and noise floor are
    drawn again (each within ±6 dB), with its noise, drift and vibration; the optics, the
    sample's speckle, the robot and the calibration stay. Answers with the new session's
    levels. 409 while the rig is busy. Role: operator."""
    started = placement.new_session(ctx, actor=user.actor, seed=body.seed)
    return schemas.SimSession(
        session_brightness_db=started.brightness_db,
        session_noise_floor_db=started.noise_floor_db,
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
    placement.simulator(ctx.rig)
    try:
        schemas.refuse_invisible(file.filename or "")
    except ValueError as exc:
        raise ProblemError(422, f"the file name {exc}", kind="bad-mesh") from None
    model = placement.add_mesh(
        ctx,
        actor=user.actor,
        name=name,
        filename=file.filename,
        data=file.file.read(),
        kind=kind,
    )
    response.headers["Location"] = f"/api/v1/sim/meshes/{model.name}"
    return _mesh_out(model, procedural=False)


@router.get("/meshes", response_model=list[schemas.Mesh])
def list_meshes(ctx: Ctx, user: Viewer) -> list[schemas.Mesh]:
    """The samples a placement can use: the procedural ones and the uploaded meshes.
    Role: viewer."""
    placement.simulator(ctx.rig)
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
    placement.simulator(ctx.rig)
    try:
        model = ctx.meshes.get(name)
    except (KeyError, SampleMeshError):
        raise not_found("sample mesh", repr(name)) from None
    return _mesh_out(model, procedural=name in ctx.meshes.procedural_names)
