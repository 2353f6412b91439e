"""Marked sites of a reference biopsy (issue 23): a disc on its en-face view that a
repositioning can be asked to bring back best."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from pydantic import Field

from server.api.schemas.base import Finite, Request, Response
from server.api.schemas.text import Label
from server.services.sites import MAX_SITE_RADIUS_MM, MIN_SITE_RADIUS_MM
from server.store.models import SITE_LABEL_MAX_CHARS


class SiteCreate(Request):
    """A site to mark: a disc in the scanner frame at the reference (x, y), every depth
    beneath it. It must lie inside the biopsy's scanned field and hold some of its surface."""

    label: Annotated[str, Label(SITE_LABEL_MAX_CHARS)] = Field(
        description="what the pathologist calls it, e.g. 'lesion margin'"
    )
    center_mm: tuple[Finite, Finite] = Field(
        description="the disc's centre (x: fast axis, y: slow axis) in the scanner (oct) "
        "frame at the reference, mm: as the en-face view's axes read"
    )
    radius_mm: Annotated[Finite, Field(ge=MIN_SITE_RADIUS_MM, le=MAX_SITE_RADIUS_MM)] = Field(
        description=f"the disc's radius, {MIN_SITE_RADIUS_MM:g}-{MAX_SITE_RADIUS_MM:g} mm"
    )


class Site(Response):
    id: int
    biopsy_id: int
    label: str
    center_mm: tuple[float, float] = Field(description="x, y in the oct frame at the reference")
    radius_mm: float
    n_points: int | None = Field(
        default=None,
        description="the reference cloud's points within the disc (only in the answer to a mark)",
    )
    created_at: dt.datetime
    created_by: str
