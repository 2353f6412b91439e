"""What the browser console needs beyond the REST API: its session (who am I, a cookie
login for what the browser opens itself), a biopsy's grid (for the slice slider, with the
counts' dB scale), a follow-up laid on its reference by the residual pose (overlay,
difference) and its distance map, and the follow-up cloud in the 3D scene, coloured by its
distance to the reference."""

from __future__ import annotations

import weakref
from typing import Annotated, Any, cast

import numpy as np
import zarr
from fastapi import APIRouter, Depends, Query, Request, Response, status
from fastapi.security import HTTPAuthorizationCredentials
from pydantic import Field
from starlette.concurrency import run_in_threadpool

from server.api import schemas
from server.api.auth import COOKIE_NAME, Lims, Viewer, _bearer, set_session_cookie
from server.api.deps import Ctx, DbSession, Id, WholeText
from server.api.openapi_doc import binary_content, negotiated_media_type
from server.api.problems import FieldError, ProblemError, openapi_problem_responses
from server.api.routers.biopsies import SLICES, _volume_key
from server.devices.files.omezarr import DATASET_PATH
from server.services.aligned import CompareView, T_fu_ref, compare_png, distance_map_png
from server.services.biopsies import compare_followup, compare_rows, followup_rows
from server.services.comparison import colour_scale_mm, distance_colors
from server.services.lookups import load_biopsy
from server.services.scene import LiveScene, downsample
from server.services.slices import SliceAxis
from server.store import repository as repo

router = APIRouter(
    prefix="/api/v1", tags=["console"], responses=openapi_problem_responses(401, 403, 422)
)
#: The viser node of the follow-up cloud (the scene's own nodes are /reference, /live, …).
FOLLOWUP_NODE = "/followup/cloud"
FOLLOWUP_POINT_SIZE_MM = 0.045
"""A little larger than the live cloud's points, so that it covers them where they overlap."""
_followup_handles: weakref.WeakKeyDictionary[LiveScene, Any] = weakref.WeakKeyDictionary()
#: The follow-up each scene shows: the scene outlives a page, so a reloaded console asks.
_followup_shown: weakref.WeakKeyDictionary[LiveScene, int] = weakref.WeakKeyDictionary()


class Session(schemas.Response):
    """The token a request speaks with (never its secret)."""

    token_id: int
    name: str
    role: str = Field(description="viewer, lims, operator or admin")


class IntensityScale(schemas.Response):
    """What a voxel's count means: log-compressed intensity, linear in dB over a window."""

    db_window: tuple[float, float] = Field(
        description="dB at count 0 and at the largest count (dB = lo + count · db_per_count)"
    )
    db_per_count: float
    max_count: int = Field(description="the largest count (255 for uint8, 65535 for uint16)")
    zero_db: str = Field(description="what 0 dB is relative to")
    noise_floor_db: float | None = Field(
        description="the noise floor's mean on this scale, where the scanner recorded it"
    )


class Grid(schemas.Response):
    """A biopsy's C-scan grid: valid slice indices are 0 … shape[axis] - 1."""

    shape: tuple[int, int, int] = Field(description="(nx, ny, nz) voxels")
    voxel_size_um: tuple[float, float, float]
    fov_mm: tuple[float, float, float]
    intensity: IntensityScale | None = Field(
        description="the counts' dB scale as the scanner recorded it; null: it recorded none "
        "(the counts are log-scaled, but their dB are unknown)"
    )


class FollowupShown(schemas.Request):
    biopsy_id: Annotated[schemas.Whole, Field(ge=1, le=schemas.MAX_ID)] | None = Field(
        description="a follow-up biopsy to show coloured by distance; null hides it"
    )


@router.get("/session", response_model=Session)
def get_session(user: Viewer) -> Session:
    """The name and role of the token (from the bearer header or the console's cookie), so
    the console can offer only what the role may do. Role: viewer."""
    return Session(token_id=user.token_id, name=user.name, role=user.role.value)


@router.post(
    "/session", status_code=status.HTTP_204_NO_CONTENT, response_class=Response, responses={}
)
def log_in(
    user: Viewer,
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Response:
    """Log the browser in: the bearer token goes into an HttpOnly, SameSite=Strict session
    cookie (gone when the browser closes), which the page, its event streams and the
    embedded viewer (``/viewer/``, an iframe that cannot send headers) then carry; Secure
    when served over HTTPS. Role: viewer."""
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    if credentials is not None:  # a cookie-only request already has its cookie
        set_session_cookie(response, request, credentials.credentials)
    response.headers["Cache-Control"] = "no-store"
    return response


@router.delete("/session", status_code=status.HTTP_204_NO_CONTENT, response_class=Response)
def log_out() -> Response:
    """Log the browser out: forget the cookie. Needs no token (it only clears one)."""
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    response.delete_cookie(COOKIE_NAME, httponly=True, samesite="strict")
    return response


@router.get(
    "/biopsies/{biopsy_id}/grid", response_model=Grid, responses=openapi_problem_responses(404)
)
def get_biopsy_grid(biopsy_id: Id, ctx: Ctx, session: DbSession, user: Viewer) -> Grid:
    """The biopsy's C-scan grid (from the volume's metadata, without reading its voxels):
    the ranges of ``…/slices?axis=…&index=…``. Role: viewer."""
    biopsy = load_biopsy(session, biopsy_id)
    path = repo.biopsy_file(biopsy, ctx.data_dir, "volume", check=False)
    group = zarr.open_group(path, mode="r", zarr_format=2)
    # Our own block, as ``write_volume`` wrote it (zarr types an attribute as any JSON).
    attrs = cast(dict[str, Any], dict(group.attrs)["octservo"])
    nx, ny, nz = (int(v) for v in attrs["shape_xyz"])
    vx, vy, vz = (float(v) for v in attrs["voxel_size_um"])
    data = group[DATASET_PATH]
    assert isinstance(data, zarr.Array)  # the array write_volume wrote there, not a group
    max_count = int(np.iinfo(data.dtype).max)  # the array's header only
    return Grid(
        shape=(nx, ny, nz),
        voxel_size_um=(vx, vy, vz),
        fov_mm=(nx * vx / 1000.0, ny * vy / 1000.0, nz * vz / 1000.0),
        intensity=intensity_scale(attrs.get("metadata") or {}, max_count=max_count),
    )


def intensity_scale(metadata: dict[str, Any], *, max_count: int) -> IntensityScale | None:
    """The dB scale a scanner recorded with a volume (``db_window``, and what its 0 dB is:
    the simulator names its noise floor; a Thorlabs device or file its SDK's dB scale); None
    where it recorded none (no number is made up)."""
    window = metadata.get("db_window")
    if window is None:
        return None
    try:
        lo, hi = (float(v) for v in window)
    except (TypeError, ValueError):
        return None
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        return None
    floor, zero = metadata.get("noise_floor_db"), metadata.get("db_reference")
    if metadata.get("source_format"):
        # Read from a file: the window is the file's dB scale, whose 0 dB need not be the
        # recording device's (a simulated volume written at 0-70 dB keeps its counts).
        floor = zero = None
        zero_default = "the file's own dB scale (as it stored intensity; not a calibrated level)"
    else:
        zero_default = "the scanner's own dB scale (as its SDK reports it; not a calibrated level)"
    zero = zero or zero_default
    return IntensityScale(
        db_window=(lo, hi),
        db_per_count=(hi - lo) / max_count,
        max_count=max_count,
        zero_db=str(zero),
        noise_floor_db=float(floor) if isinstance(floor, int | float) else None,
    )


@router.post(
    "/scene/followup",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    responses=openapi_problem_responses(404, 409),
)
async def show_followup(body: FollowupShown, ctx: Ctx, user: Lims) -> Response:
    """Show a follow-up cloud in the 3D view coloured by its distance to the reference
    (viridis, 0 to the 95th percentile, as ``…/comparison?format=ply``), or hide it
    (``biopsy_id: null``). 409 when the biopsy is a reference or the server runs without a
    3D view (a setting, not a failure). Role: lims."""
    scene = ctx.scene
    if scene is None:
        raise ProblemError(409, "the 3D view is off on this server", kind="no-scene")
    handle = _followup_handles.get(scene)
    if body.biopsy_id is None:
        if handle is not None:
            handle.visible = False
        _followup_shown.pop(scene, None)
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    points, colors = await run_in_threadpool(_coloured_followup, ctx, body.biopsy_id)
    if handle is None:
        handle = scene.server.scene.add_point_cloud(
            FOLLOWUP_NODE, points, colors, point_size=FOLLOWUP_POINT_SIZE_MM
        )
        _followup_handles[scene] = handle
    else:
        handle.points = points
        handle.colors = colors
    handle.visible = True
    _followup_shown[scene] = body.biopsy_id
    return Response(status_code=status.HTTP_204_NO_CONTENT)


class SceneFollowup(schemas.Response):
    """What the 3D view shows of the follow-ups."""

    biopsy_id: int | None = Field(
        description="the follow-up biopsy shown coloured by distance; null: none shown"
    )


@router.get("/scene/followup", response_model=SceneFollowup)
def get_scene_followup(ctx: Ctx, user: Viewer) -> SceneFollowup:
    """The follow-up the 3D view shows now (``biopsy_id``), or null: none, or no 3D view on
    this server. A console opened after the job that showed it reads its legend from here.
    Role: viewer."""
    shown = _followup_shown.get(ctx.scene) if ctx.scene is not None else None
    return SceneFollowup(biopsy_id=shown)


def _coloured_followup(ctx: Ctx, biopsy_id: int) -> tuple[np.ndarray, np.ndarray]:
    with ctx.db.session() as session:
        _, _, fu, result = compare_followup(session, ctx.data_dir, biopsy_id)
    d = result.distances_mm
    scale = colour_scale_mm(d)
    colors = distance_colors(d, scale_mm=scale)
    n = ctx.scene.max_points if ctx.scene is not None else len(d)
    # Same length, so the same stride: point i keeps its colour i.
    return downsample(fu.points_mm, n), downsample(colors, n).astype(np.uint8)


_PNG = {200: binary_content("image/png", "a PNG image"), **openapi_problem_responses(404, 409)}


@router.get("/biopsies/{biopsy_id}/comparison/slices", response_class=Response, responses=_PNG)
def get_comparison_slice(
    biopsy_id: Id,
    request: Request,
    ctx: Ctx,
    user: Viewer,
    axis: SliceAxis = "y",
    index: Annotated[int | None, Query(ge=0, le=100_000), WholeText] = None,
    view: CompareView = "overlay",
) -> Response:
    """A follow-up on its reference's slice (``axis``, ``index`` as ``…/slices`` of the
    reference), the follow-up resampled through the residual pose (the final estimate's
    error, as ``…/comparison`` states it) so that each pixel shows the same tissue in both:
    ``view=overlay`` (reference magenta, follow-up green, grey where they agree),
    ``difference`` (follow-up − reference, ±20 dB: green brighter now, magenta dimmer; both
    smoothed over ~3 voxels, the follow-up first laid on the reference's session levels, its
    noise floor and surface brightness, so that another day's scanner is no change) or
    ``followup`` (the aligned follow-up alone). PNG at physical aspect with a scale bar. 409
    for a reference biopsy. Role: viewer."""
    with ctx.db.session() as session:
        biopsy, reference = followup_rows(session, biopsy_id)
    T = T_fu_ref(biopsy.T_oct_sample, reference.T_oct_sample)
    fu_key, ref_key = _volume_key(ctx.data_dir, biopsy), _volume_key(ctx.data_dir, reference)
    try:
        png = SLICES.image(
            (fu_key, "aligned", ref_key, axis, None if axis == "surface" else index, view),
            volumes={
                ref_key: lambda: repo.open_biopsy_volume(reference, ctx.data_dir),
                fu_key: lambda: repo.open_biopsy_volume(biopsy, ctx.data_dir),
            },
            render=lambda v: compare_png(
                v[fu_key],
                v[ref_key],
                T_fu_ref=T,
                axis=axis,
                index=index,
                view=view,
                db_per_count=_db_per_count(v[ref_key]),
            ),
        )
    except ValueError as exc:
        # The volume's own range (GET …/grid): not a bound the document can state.
        raise ProblemError(
            422,
            f"query.index: {exc}",
            kind="slice-index",
            errors=[FieldError(field="query.index", message=str(exc), type="slice_index")],
        ) from None
    return Response(
        png,
        media_type=negotiated_media_type(request, "image/png"),
        headers={"Cache-Control": "private, max-age=86400"},  # both biopsies are immutable
    )


def _db_per_count(volume: Any) -> float | None:
    scale = intensity_scale(volume.metadata, max_count=int(np.iinfo(volume.data.dtype).max))
    return None if scale is None else scale.db_per_count


@router.get("/biopsies/{biopsy_id}/comparison/map", response_class=Response, responses=_PNG)
def get_distance_map(biopsy_id: Id, request: Request, ctx: Ctx, user: Viewer) -> Response:
    """A follow-up seen from above, each surface point's A-scan in the colour of its
    distance to the reference (viridis: dark blue 0, yellow ``colour_scale_mm`` of
    ``…/comparison`` and beyond), over its surface view dimmed; PNG with a scale bar. 409
    for a reference biopsy. Role: viewer."""
    with ctx.db.session() as session:
        rows = followup_rows(session, biopsy_id)
    biopsy, _, cloud, result = compare_rows(ctx.data_dir, *rows)
    key = _volume_key(ctx.data_dir, biopsy)
    d = result.distances_mm
    settings = biopsy.device_settings or {}
    png = SLICES.image(
        (key, "distance-map"),
        volumes={key: lambda: repo.open_biopsy_volume(biopsy, ctx.data_dir)},
        render=lambda v: distance_map_png(
            cloud.points_mm,
            d,
            followup=v[key],
            shape_xyz=tuple(settings["shape_xyz"]),
            voxel_size_um=tuple(settings["voxel_size_um"]),
            colors=distance_colors(d, scale_mm=colour_scale_mm(d)),
        ),
    )
    return Response(
        png,
        media_type=negotiated_media_type(request, "image/png"),
        headers={"Cache-Control": "private, max-age=86400"},
    )
