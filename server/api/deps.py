"""What the routes depend on: the app's context, a database session, pagination, and
loaders that turn an id into its row or a 404 problem."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import Depends, Path, Query, Request
from sqlalchemy.orm import Session

from server.api.devices import MeshLibrary, Rig
from server.api.events import Broadcaster
from server.api.jobs import JobRunner
from server.api.metrics import Metrics
from server.api.problems import ProblemError, not_found
from server.api.scene import LiveScene
from server.api.settings import Settings
from server.servo.segmentation import SegmentationParams
from server.store import repository as repo
from server.store.db import Database
from server.store.models import Biopsy, Patient, Sample, ServoJob


@dataclasses.dataclass
class AppContext:
    """Everything one server process holds, built by the app's lifespan."""

    settings: Settings
    db: Database
    rig: Rig
    events: Broadcaster
    metrics: Metrics
    runner: JobRunner
    meshes: MeshLibrary
    scene: LiveScene | None = None

    @property
    def data_dir(self) -> Any:
        return self.settings.data_dir


def get_ctx(request: Request) -> AppContext:
    return request.app.state.ctx  # type: ignore[no-any-return]


Ctx = Annotated[AppContext, Depends(get_ctx)]


def get_session(ctx: Ctx) -> Iterator[Session]:
    with ctx.db.session() as session:
        yield session


DbSession = Annotated[Session, Depends(get_session)]


@dataclasses.dataclass(frozen=True)
class PageParams:
    offset: int
    limit: int


def page_params(
    offset: Annotated[int, Query(ge=0, le=10**9, description="items to skip")] = 0,
    limit: Annotated[int, Query(ge=1, le=1000, description="items per page")] = 100,
) -> PageParams:
    return PageParams(offset=offset, limit=limit)


Paging = Annotated[PageParams, Depends(page_params)]


def page_of(items: Any, *, total: int, paging: Any) -> dict[str, Any]:
    """A list route's answer (``schemas.Page``): this page's items, the total, the window."""
    return {"items": items, "total": total, "offset": paging.offset, "limit": paging.limit}


def count(session: Session, model: type[Any], *where: Any) -> int:
    """Rows of ``model`` matching ``where`` (the ``total`` of a page)."""
    q = sa.select(sa.func.count()).select_from(model)
    for clause in where:
        q = q.where(clause)
    return int(session.scalar(q) or 0)


Id = Annotated[int, Path(ge=1, le=2**62, description="a positive id")]


def load_patient(session: Session, patient_id: int) -> Patient:
    patient = repo.get_patient(session, patient_id)
    if patient is None:
        raise not_found("patient", patient_id)
    return patient


def load_sample(session: Session, sample_id: int) -> Sample:
    sample = repo.get_sample(session, sample_id)
    if sample is None:
        raise not_found("sample", sample_id)
    return sample


def load_biopsy(session: Session, biopsy_id: int) -> Biopsy:
    biopsy = repo.get_biopsy(session, biopsy_id)
    if biopsy is None:
        raise not_found("biopsy", biopsy_id)
    return biopsy


def sample_segmentation(sample: Sample, *, reference: Biopsy | None = None) -> SegmentationParams:
    """The segmentation parameters to use: those a reference biopsy was segmented with, else
    the sample's (409 when they no longer fit the pipeline, e.g. a parameter was renamed)."""
    stored = sample.segmentation_params
    if reference is not None and "segmentation_params" in reference.device_settings:
        stored = reference.device_settings["segmentation_params"]
    try:
        return SegmentationParams.from_dict(stored)
    except (TypeError, ValueError) as exc:
        raise ProblemError(
            409,
            f"sample {sample.id}'s stored segmentation parameters are not valid: {exc}",
            kind="stale-segmentation",
        ) from None


def load_job(session: Session, job_id: int) -> ServoJob:
    job = repo.get_job(session, job_id)
    if job is None:
        raise not_found("servo job", job_id)
    return job
