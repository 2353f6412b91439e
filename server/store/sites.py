"""Marked sites of a reference biopsy (issue 23): each write one audited unit of work, as in
``server.store.repository`` (which re-exports these)."""

from __future__ import annotations

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.store.audit import add_audit, commit, insert_audited
from server.store.models import Biopsy, BiopsyRole, Site, utcnow


def create_site(
    session: Session,
    *,
    biopsy: Biopsy,
    label: str,
    center_mm: tuple[float, float],
    radius_mm: float,
    actor: str,
) -> Site:
    """Mark a site on the reference biopsy ``biopsy`` (the caller has checked the geometry
    against its field of view). ValueError for a follow-up or an empty label."""
    if biopsy.role is not BiopsyRole.REFERENCE:
        raise ValueError(f"biopsy {biopsy.id} is a follow-up: mark sites on its reference")
    label = label.strip()
    if not label:
        raise ValueError("a site's label is empty")
    site = Site(
        biopsy_id=biopsy.id,
        label=label,
        center_x_mm=float(center_mm[0]),
        center_y_mm=float(center_mm[1]),
        radius_mm=float(radius_mm),
        created_at=utcnow(),
        created_by=actor,
    )
    insert_audited(
        session,
        site,
        actor=actor,
        action="site.create",
        kind="site",
        detail={
            "biopsy_id": biopsy.id,
            "center_mm": [site.center_x_mm, site.center_y_mm],
            "radius_mm": site.radius_mm,
        },
        rig_id=biopsy.rig_id,
    )
    return site


def list_sites(session: Session, biopsy_id: int) -> list[Site]:
    """A biopsy's sites in the order they were marked."""
    return list(
        session.scalars(sa.select(Site).where(Site.biopsy_id == biopsy_id).order_by(Site.id))
    )


def get_site(session: Session, biopsy_id: int, site_id: int) -> Site | None:
    """Site ``site_id`` if it belongs to biopsy ``biopsy_id``."""
    site = session.get(Site, site_id)
    return site if site is not None and site.biopsy_id == biopsy_id else None


def delete_site(session: Session, site: Site, *, actor: str) -> None:
    """Remove a site (audited with what it was). Commits."""
    add_audit(
        session,
        actor=actor,
        action="site.delete",
        target=f"site/{site.id}",
        detail={
            "biopsy_id": site.biopsy_id,
            "label": site.label,
            "center_mm": [site.center_x_mm, site.center_y_mm],
            "radius_mm": site.radius_mm,
        },
    )
    session.delete(site)
    commit(session)
