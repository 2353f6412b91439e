"""Marked sites of a reference biopsy (issue 23): mark, list, remove."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from server.api.auth import Operator, Viewer
from server.api.deps import Ctx, DbSession, Id
from server.api.problems import openapi_problem_responses
from server.api.schemas.sites import Site as SiteOut
from server.api.schemas.sites import SiteCreate
from server.services import sites
from server.store.models import Site

router = APIRouter(
    prefix="/api/v1", tags=["biopsies"], responses=openapi_problem_responses(401, 403, 404, 422)
)


def site_out(site: Site, *, n_points: int | None = None) -> SiteOut:
    return SiteOut(
        id=site.id,
        biopsy_id=site.biopsy_id,
        label=site.label,
        center_mm=(site.center_x_mm, site.center_y_mm),
        radius_mm=site.radius_mm,
        n_points=n_points,
        created_at=site.created_at,
        created_by=site.created_by,
    )


@router.post(
    "/biopsies/{biopsy_id}/sites",
    status_code=status.HTTP_201_CREATED,
    response_model=SiteOut,
    responses=openapi_problem_responses(409),
)
def mark_site(
    biopsy_id: Id,
    body: SiteCreate,
    ctx: Ctx,
    session: DbSession,
    user: Operator,
    response: Response,
) -> SiteOut:
    """Mark a site on a reference biopsy: a disc (``center_mm`` x, y in the scanner frame at
    the reference, ``radius_mm``) inside its scanned field, holding some of its surface. A
    repositioning naming it (``site_id``) is weighted to it and reports its estimated TRE.
    201 with the site's ``Location``; 409 on a follow-up; 422 outside the field, off the
    sample or with a radius out of bounds. Role: operator."""
    site, n_points = sites.mark_site(
        ctx,
        session,
        biopsy_id=biopsy_id,
        label=body.label,
        center_mm=(float(body.center_mm[0]), float(body.center_mm[1])),
        radius_mm=float(body.radius_mm),
        actor=user.actor,
    )
    response.headers["Location"] = f"/api/v1/biopsies/{biopsy_id}/sites/{site.id}"
    return site_out(site, n_points=n_points)


@router.get("/biopsies/{biopsy_id}/sites", response_model=list[SiteOut])
def list_sites(biopsy_id: Id, session: DbSession, user: Viewer) -> list[SiteOut]:
    """A biopsy's marked sites, in the order they were marked. Role: viewer."""
    return [site_out(s) for s in sites.sites_of(session, biopsy_id)]


@router.get("/biopsies/{biopsy_id}/sites/{site_id}", response_model=SiteOut)
def get_site(biopsy_id: Id, site_id: Id, session: DbSession, user: Viewer) -> SiteOut:
    """One marked site. Role: viewer."""
    return site_out(sites.load_site(session, biopsy_id, site_id))


@router.delete(
    "/biopsies/{biopsy_id}/sites/{site_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
)
def delete_site(biopsy_id: Id, site_id: Id, session: DbSession, user: Operator) -> Response:
    """Remove a marked site (jobs that named it keep what they reported). Role: operator."""
    sites.delete_site(session, biopsy_id=biopsy_id, site_id=site_id, actor=user.actor)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
