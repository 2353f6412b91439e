"""Biopsies: acquiring a reference, metadata, downloads, slices, comparison, deletion."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import AsyncIterator, Generator
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Body, Query, Request, Response, status
from fastapi.responses import StreamingResponse
from starlette.concurrency import iterate_in_threadpool

from server.api import schemas
from server.api.auth import Admin, Operator, Viewer
from server.api.deps import (
    Bulk,
    BulkSlot,
    Ctx,
    DbSession,
    Id,
    Paging,
    WholeText,
    newest_page,
)
from server.api.openapi_doc import BINARY, binary_content, negotiated_media_type
from server.api.problems import FieldError, ProblemError, openapi_problem_responses
from server.api.segmentation_schema import SegmentationParamsIn
from server.geometry.transforms import T_to_pose
from server.services import biopsies, downloads
from server.services.biopsies import (
    REFERENCE_CHECK_KEY,
    compare_rows,
    followup_rows,
    stored_reference_check,
)
from server.services.comparison import colour_scale_mm, distance_colors
from server.services.file_names import attachment, biopsy_file_name, biopsy_stem
from server.services.lookups import load_biopsy, load_sample, sample_segmentation
from server.services.slices import SliceAxis, SliceCache
from server.store import repository as repo
from server.store.clouds import encode_ply
from server.store.models import Biopsy, BiopsyRole

router = APIRouter(
    prefix="/api/v1", tags=["biopsies"], responses=openapi_problem_responses(401, 403, 404, 422)
)
#: Rendered slices (biopsies are immutable, so entries never go stale).
SLICES = SliceCache()


def _volume_key(data_dir: object, biopsy: Biopsy) -> tuple[str, int, str | None]:
    return (str(data_dir), biopsy.id, biopsy.volume_sha256)


def quality_out(stored: dict[str, Any]) -> schemas.BiopsyQuality:
    """A biopsy's stored quality figures; their ``n_points`` (the PCA's) is named for what it
    counts, so that the biopsy's ``n_points`` is its only point count."""
    figures = dict(stored)
    figures.pop(REFERENCE_CHECK_KEY, None)  # the biopsy's reference_quality
    return schemas.BiopsyQuality(n_pca_points=figures.pop("n_points", None), **figures)


#: Device settings kept out of a biopsy's answer (GET …/segmentation gives them): pipeline
#: tuning an integrator neither sets nor needs to read.
ADVANCED_SETTINGS = frozenset({"segmentation_params"})


def _reference_quality(b: Biopsy) -> schemas.ReferenceQuality | None:
    check = stored_reference_check(b)
    return None if check is None else schemas.ReferenceQuality(**dataclasses.asdict(check))


def biopsy_out(b: Biopsy) -> schemas.Biopsy:
    return schemas.Biopsy(
        id=b.id,
        sample_id=b.sample_id,
        role=b.role,
        reference_biopsy_id=b.reference_biopsy_id,
        acquired_at=b.acquired_at,
        acquired_by=b.acquired_by,
        T_oct_sample=b.T_oct_sample,
        pose=T_to_pose(np.asarray(b.T_oct_sample)).tolist(),
        robot_q=b.robot_q,
        pose_method=(b.device_settings or {}).get("method"),
        n_points=b.n_points,
        quality=quality_out(b.quality or {}),
        reference_quality=_reference_quality(b),
        device_settings={
            k: v for k, v in (b.device_settings or {}).items() if k not in ADVANCED_SETTINGS
        },
        volume_sha256=b.volume_sha256,
        cloud_sha256=b.cloud_sha256,
        rig_id=b.rig_id,
    )


@router.post(
    "/samples/{sample_id}/biopsies",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.Biopsy,
    responses=openapi_problem_responses(409, 503),
)
def acquire_biopsy(
    sample_id: Id,
    ctx: Ctx,
    session: DbSession,
    user: Operator,
    response: Response,
    # Optional, and never null in the document (generators send nothing for "no body").
    body: Annotated[schemas.BiopsyAcquire, Body(default_factory=schemas.BiopsyAcquire)],
) -> schemas.Biopsy:
    """Acquire a biopsy of the sample now, where it lies (the robot does not move): a C-scan,
    its segmented cloud and its estimated pose. No body, or ``role: "reference"``: a
    reference (PCA pose) to reposition to later. ``role: "follow-up"`` with
    ``reference_biopsy_id``: a follow-up of that reference, its pose estimated against it
    (``method``), to compare with it (``GET /biopsies/{id}/comparison``); a converged
    repositioning takes one itself unless its ``acquire_followup`` is false. 201 with the
    biopsy's ``Location``; 409 while the rig is busy (``Retry-After``) or when the sample is
    not fully in view. Role: operator."""
    acquired = biopsies.acquire_biopsy(
        ctx,
        session,
        sample_id=sample_id,
        role=body.role,
        reference_biopsy_id=body.reference_biopsy_id,
        method=body.method,
        actor=user.actor,
    )
    response.headers["Location"] = f"/api/v1/biopsies/{acquired.biopsy.id}"
    out = biopsy_out(acquired.biopsy)
    return out.model_copy(update={"workspace_warning": acquired.workspace_warning})


@router.get("/samples/{sample_id}/biopsies", response_model=schemas.Page[schemas.Biopsy])
def list_biopsies(
    sample_id: Id,
    session: DbSession,
    user: Viewer,
    paging: Paging,
    role: BiopsyRole | None = None,
) -> dict[str, object]:
    """A sample's biopsies, newest first (the latest acquired first), optionally of one
    role. Role: viewer."""
    sample = load_sample(session, sample_id)
    where = [Biopsy.sample_id == sample.id] + ([Biopsy.role == role] if role else [])
    page = newest_page(session, Biopsy, *where, paging=paging)
    return page | {"items": [biopsy_out(b) for b in page["items"]]}


@router.get("/biopsies/{biopsy_id}", response_model=schemas.Biopsy)
def get_biopsy(biopsy_id: Id, session: DbSession, user: Viewer) -> schemas.Biopsy:
    """A biopsy's metadata. Role: viewer."""
    return biopsy_out(load_biopsy(session, biopsy_id))


async def _sent(chunks: Generator[bytes, None, None], slot: BulkSlot) -> AsyncIterator[bytes]:
    try:
        async for chunk in iterate_in_threadpool(chunks):
            if chunk:
                yield chunk
    finally:
        slot.release()
        with contextlib.suppress(ValueError):  # a worker still inside it: it ends by itself
            chunks.close()


class _BulkResponse(StreamingResponse):
    """A streamed download that gives its slot back however it ends (even unsent)."""

    def __init__(self, chunks: Generator[bytes, None, None], slot: BulkSlot, **kw: Any) -> None:
        super().__init__(_sent(chunks, slot), **kw)
        self.slot = slot
        slot.keep()

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self.slot.release()


@router.get(
    "/biopsies/{biopsy_id}/segmentation",
    response_model=SegmentationParamsIn,
    responses=openapi_problem_responses(404, 409),
)
def get_biopsy_segmentation(biopsy_id: Id, session: DbSession, user: Viewer) -> dict[str, object]:
    """Advanced: the surface segmentation parameters of a biopsy: those a reference was
    segmented with (kept in its device settings), for a follow-up its reference's (the loop
    segments every scan with them), else its sample's in force. 409 when the stored set no
    longer fits the pipeline. Role: viewer."""
    biopsy = load_biopsy(session, biopsy_id)
    reference = biopsy
    if biopsy.reference_biopsy_id is not None:
        reference = repo.get_biopsy(session, biopsy.reference_biopsy_id) or biopsy
    return sample_segmentation(biopsy.sample, reference=reference).to_dict()


@router.get(
    "/biopsies/{biopsy_id}/volume",
    response_class=StreamingResponse,
    responses={
        200: binary_content("application/zip", "OME-Zarr (NGFF 0.4), zipped"),
        **openapi_problem_responses(429),
    },
)
def download_biopsy_volume(
    biopsy_id: Id, request: Request, ctx: Ctx, user: Viewer, slot: Bulk
) -> StreamingResponse:
    """The C-scan as a zipped OME-Zarr (NGFF 0.4; open it with
    ``zarr.open_group(zarr.storage.ZipStore(path, mode="r"))``, napari or Fiji: its voxel
    size is in the multiscales metadata). Streamed as it is zipped; at most 2 downloads per
    token and 8 in all at a time (429 with ``Retry-After`` beyond). Role: viewer."""
    try:
        stem, root = downloads.biopsy_file(ctx.db, ctx.data_dir, biopsy_id, "volume")
        return _BulkResponse(
            downloads.zip_chunks(root),
            slot,
            media_type=negotiated_media_type(request, "application/zip"),
            headers=attachment(f"{stem}-volume.ome.zarr.zip"),
        )
    except BaseException:
        slot.release()
        raise


@router.get(
    "/biopsies/{biopsy_id}/cloud.ply",
    response_class=StreamingResponse,
    responses={
        200: binary_content(BINARY, "binary PLY, mm, oct frame"),
        **openapi_problem_responses(429),
    },
)
def download_biopsy_cloud(biopsy_id: Id, ctx: Ctx, user: Viewer, slot: Bulk) -> StreamingResponse:
    """The segmented surface cloud as binary PLY (mm, oct frame); bounded like the volume's
    download. Role: viewer."""
    try:
        stem, path = downloads.biopsy_file(ctx.db, ctx.data_dir, biopsy_id, "cloud")
        size = {"Content-Length": str(path.stat().st_size)}
        headers = attachment(f"{stem}-cloud.ply") | size
        return _BulkResponse(downloads.file_chunks(path), slot, media_type=BINARY, headers=headers)
    except BaseException:
        slot.release()
        raise


@router.get(
    "/biopsies/{biopsy_id}/slices",
    response_class=Response,
    responses={200: binary_content("image/png", "a PNG image")},
)
def get_biopsy_slice(
    biopsy_id: Id,
    request: Request,
    ctx: Ctx,
    user: Viewer,
    axis: SliceAxis = "y",
    index: Annotated[int | None, Query(ge=0, le=100_000), WholeText] = None,
) -> Response:
    """A B-scan (``axis=y``: along the fast axis at slow index ``index``; ``axis=x``: along the
    slow axis), the en-face plane at depth ``index`` (``axis=enface``) or the en-face view of
    the surface (``axis=surface``: the brightest sample of each A-scan; no ``index``), as a PNG
    at physical aspect with a scale bar; ``index`` defaults to the middle. Role: viewer."""
    with ctx.db.session() as session:  # closed before the volume is read
        biopsy = load_biopsy(session, biopsy_id)
        stem = biopsy_stem(biopsy)
    where = "surface" if axis == "surface" else f"{axis}-{'middle' if index is None else index}"
    try:
        png = SLICES.png(
            _volume_key(ctx.data_dir, biopsy),
            axis=axis,
            index=None if axis == "surface" else index,  # one image: one cache entry
            load=lambda: repo.open_biopsy_volume(biopsy, ctx.data_dir),
        )
    except ValueError as exc:
        # The volume's own range (GET …/grid): not a bound the document can state.
        raise ProblemError(
            422,
            f"query.index: {exc}",
            kind="slice-index",
            errors=[FieldError(field="query.index", message=str(exc), type="slice_index")],
        ) from None
    # A biopsy never changes: the browser may keep the image. Shown inline, named if saved.
    return Response(
        png,
        media_type=negotiated_media_type(request, "image/png"),
        headers={
            "Cache-Control": "private, max-age=86400",
            "Content-Disposition": f'inline; filename="{stem}-slice-{where}.png"',
        },
    )


#: The old ``?format=`` switch (one 200 with two content types: a generated client parsed
#: the PLY as JSON); kept working for existing clients, documented as deprecated.
_FORMAT_PLY_DEPRECATED = (
    "deprecated: 'ply' answers the PLY that GET /biopsies/{biopsy_id}/comparison.ply gives "
    "(use that route: one content type per route)"
)


@router.get(
    "/biopsies/{biopsy_id}/comparison",
    response_model=schemas.Comparison,
    responses=openapi_problem_responses(409),
)
def get_biopsy_comparison(
    biopsy_id: Id,
    ctx: Ctx,
    user: Viewer,
    format: Annotated[
        Literal["json", "ply"], Query(deprecated=True, description=_FORMAT_PLY_DEPRECATED)
    ] = "json",
) -> object:
    """A follow-up against its reference: the residual pose (reference − follow-up, the
    paper's sign) and the distance of each follow-up point to the reference cloud (summary
    statistics); the cloud coloured by distance is ``cloud_url``
    (``…/comparison.ply``). 409 for a reference biopsy. Role: viewer."""
    if format == "ply":
        return _comparison_ply(biopsy_id, ctx)
    with ctx.db.session() as session:  # closed before the clouds are read and compared
        rows = followup_rows(session, biopsy_id)
    biopsy, reference, _, result = compare_rows(ctx.data_dir, *rows)
    stats = result.stats()
    e = result.residual_error
    return schemas.Comparison(
        biopsy_id=biopsy.id,
        reference_biopsy_id=reference.id,
        residual_error=e.tolist(),
        residual_translation_mm=float(np.linalg.norm(e[:3])),
        residual_rotation_deg=float(np.linalg.norm(e[3:])),
        distances=schemas.DistanceStats(**stats),
        colour_scale_mm=colour_scale_mm(result.distances_mm),
        cloud_url=f"/api/v1/biopsies/{biopsy.id}/comparison.ply",
    )


@router.get(
    "/biopsies/{biopsy_id}/comparison.ply",
    response_class=Response,
    responses={
        200: binary_content(BINARY, "binary PLY, mm, oct frame, coloured by distance"),
        **openapi_problem_responses(409),
    },
)
def download_biopsy_comparison_ply(biopsy_id: Id, ctx: Ctx, user: Viewer) -> Response:
    """The follow-up's cloud coloured by its distance to the reference cloud (binary PLY, mm,
    oct frame; viridis from 0 to the 95th percentile, the distance in mm as each vertex's
    ``intensity``). 409 for a reference biopsy. Role: viewer."""
    return _comparison_ply(biopsy_id, ctx)


def _comparison_ply(biopsy_id: int, ctx: Ctx) -> Response:
    with ctx.db.session() as session:  # closed before the clouds are read and compared
        rows = followup_rows(session, biopsy_id)
        filename = biopsy_file_name(rows[0], "comparison", ".ply", reference=rows[1])
    biopsy, reference, fu_cloud, result = compare_rows(ctx.data_dir, *rows)
    scale = colour_scale_mm(result.distances_mm)
    colors = distance_colors(result.distances_mm, scale_mm=scale)
    ply = encode_ply(
        fu_cloud.points_mm,
        intensity=result.distances_mm.astype(np.float32),
        colors=colors,
        comments=(
            f"octservo comparison of follow-up {biopsy.id} with reference {reference.id}",
            f"units mm, frame oct; intensity = distance (mm); colour scale 0-{scale:.4f} mm",
        ),
    )
    return Response(ply, media_type=BINARY, headers=attachment(filename))


@router.delete(
    "/biopsies/{biopsy_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    responses=openapi_problem_responses(409),
)
def delete_biopsy(biopsy_id: Id, ctx: Ctx, session: DbSession, user: Admin) -> Response:
    """Delete a biopsy, its files and the finished jobs that repositioned to it (409 while a
    follow-up refers to it or a job on it has not ended). Works on a full disk (a reserve
    holds room for it); on a read-only store it changes nothing and answers 503. Role:
    admin."""
    biopsy = load_biopsy(session, biopsy_id)
    SLICES.forget(_volume_key(ctx.data_dir, biopsy))
    repo.delete_biopsy(
        session,
        biopsy=biopsy,
        data_dir=ctx.data_dir,
        admin=True,
        actor=user.actor,
        reserve=ctx.reserve,
    )
    return Response(status_code=status.HTTP_204_NO_CONTENT)
