"""Marked sites (issue 23): a pathologist marks a disc on a reference biopsy's en-face view;
a repositioning naming it is weighted to it (``server.estimation.site``) and reports its
estimated target registration error (TRE) there.

A site is refused, in words, on a follow-up, outside the biopsy's scanned field, with a
radius out of bounds or where the reference cloud has too little surface within it.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy.orm import Session

from server.estimation.site import MAX_SITE_RADIUS_MM, MIN_SITE_RADIUS_MM, SiteRegion
from server.services.context import Context
from server.services.errors import Conflict, NotFound, Unprocessable
from server.services.lookups import load_biopsy
from server.store import repository as repo
from server.store.models import Biopsy, BiopsyRole, Site

__all__ = [
    "MAX_SITE_RADIUS_MM",
    "MIN_SITE_POINTS",
    "MIN_SITE_RADIUS_MM",
    "delete_site",
    "load_site",
    "mark_site",
    "site_region",
    "sites_of",
]

#: Fewest reference surface points a site must hold: a registration weighted to it needs
#: surface there to weigh (20 A-scans: a disc of ~0.05 mm radius at the paper's pitch).
MIN_SITE_POINTS = 20


def _field_mm(biopsy: Biopsy) -> tuple[float, float] | None:
    fov = (biopsy.device_settings or {}).get("fov_mm")
    if isinstance(fov, list | tuple) and len(fov) >= 2:
        return float(fov[0]), float(fov[1])
    return None


def _check_geometry(biopsy: Biopsy, center_mm: tuple[float, float], radius_mm: float) -> None:
    """Unprocessable unless the disc lies inside the biopsy's scanned field."""
    if not MIN_SITE_RADIUS_MM <= radius_mm <= MAX_SITE_RADIUS_MM:
        raise Unprocessable(
            f"a site's radius must be {MIN_SITE_RADIUS_MM:g}-{MAX_SITE_RADIUS_MM:g} mm, not "
            f"{radius_mm:g}",
            kind="site-radius",
        )
    field = _field_mm(biopsy)
    if field is None:
        return
    x, y = center_mm
    fx, fy = field
    if not (radius_mm <= x <= fx - radius_mm and radius_mm <= y <= fy - radius_mm):
        raise Unprocessable(
            f"the site at ({x:g}, {y:g}) mm with radius {radius_mm:g} mm is not inside biopsy "
            f"{biopsy.id}'s scanned field (0-{fx:g} x 0-{fy:g} mm): its centre must lie "
            f"{radius_mm:g} mm or more inside every edge; move it or make it smaller",
            kind="site-outside-field",
        )


def mark_site(
    ctx: Context,
    session: Session,
    *,
    biopsy_id: int,
    label: str,
    center_mm: tuple[float, float],
    radius_mm: float,
    actor: str,
) -> tuple[Site, int]:
    """Mark a site on reference biopsy ``biopsy_id`` in ``actor``'s name: (the site, the
    reference cloud's points within it). NotFound, Conflict or Unprocessable, in words."""
    biopsy = load_biopsy(session, biopsy_id)
    if biopsy.role is not BiopsyRole.REFERENCE:
        raise Conflict(
            f"biopsy {biopsy.id} is a follow-up; mark sites on its reference "
            f"{biopsy.reference_biopsy_id}",
            kind="not-a-reference",
        )
    _check_geometry(biopsy, center_mm, radius_mm)
    region = SiteRegion(center_mm=center_mm, radius_mm=radius_mm)
    cloud = repo.open_biopsy_cloud(biopsy, ctx.data_dir)
    n_points = int(np.count_nonzero(region.inside(cloud.points_mm)))
    if n_points < MIN_SITE_POINTS:
        raise Unprocessable(
            f"the site holds {n_points} of the reference's surface points (at least "
            f"{MIN_SITE_POINTS} are needed): put it on the sample in the en-face view, or "
            "make it larger",
            kind="site-off-sample",
        )
    site = repo.create_site(
        session,
        biopsy=biopsy,
        label=label,
        center_mm=center_mm,
        radius_mm=radius_mm,
        actor=actor,
    )
    return site, n_points


def sites_of(session: Session, biopsy_id: int) -> list[Site]:
    """The sites of biopsy ``biopsy_id`` (NotFound for no such biopsy)."""
    return repo.list_sites(session, load_biopsy(session, biopsy_id).id)


def load_site(session: Session, biopsy_id: int, site_id: int) -> Site:
    """Site ``site_id`` of biopsy ``biopsy_id``, or NotFound in words."""
    load_biopsy(session, biopsy_id)
    site = repo.get_site(session, biopsy_id, site_id)
    if site is None:
        raise NotFound(
            f"biopsy {biopsy_id} has no site {site_id} (GET /api/v1/biopsies/{biopsy_id}/sites "
            "lists its sites)",
            kind="not-found",
        )
    return site


def delete_site(session: Session, *, biopsy_id: int, site_id: int, actor: str) -> None:
    """Remove a site, audited in ``actor``'s name."""
    repo.delete_site(session, load_site(session, biopsy_id, site_id), actor=actor)


def site_region(site: Site, *, weighted: bool = True) -> SiteRegion:
    """The estimation's view of a stored site."""
    return SiteRegion(
        center_mm=(site.center_x_mm, site.center_y_mm), radius_mm=site.radius_mm, weighted=weighted
    )
