"""What the 3D view shows before this process has acquired anything: the newest reference
biopsy of the rig, from the store (the controller's own estimate and cloud, as every other
thing the scene shows), framed by the camera. Without one the view stays on the field of
view until the first acquisition."""

from __future__ import annotations

import logging
from pathlib import Path

import sqlalchemy as sa

from server.services.scene import LiveScene
from server.store import repository as repo
from server.store.db import Database
from server.store.models import Biopsy, BiopsyRole

log = logging.getLogger("octservo.api")


def show_newest_reference(
    scene: LiveScene, *, db: Database, data_dir: Path, rig_id: str
) -> int | None:
    """Show the rig's newest reference (id returned), or nothing (None) when it has none or
    its cloud cannot be read (logged: the view is a help, not a reason to refuse to start)."""
    with db.session() as session:
        biopsy = session.scalars(
            sa.select(Biopsy)
            .where(Biopsy.role == BiopsyRole.REFERENCE, Biopsy.rig_id == rig_id)
            .order_by(Biopsy.acquired_at.desc(), Biopsy.id.desc())
            .limit(1)
        ).first()
        if biopsy is None:
            return None
        session.expunge(biopsy)
    try:
        cloud = repo.open_biopsy_cloud(biopsy, data_dir)
    except Exception:  # a missing or damaged file: the store's checks report it elsewhere
        log.warning("the 3D view could not read reference %d's cloud", biopsy.id, exc_info=True)
        return None
    if len(cloud.points_mm) == 0:
        return None
    scene.show_reference(cloud.points_mm, biopsy.T_oct_sample)
    return biopsy.id
