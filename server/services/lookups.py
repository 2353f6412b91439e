"""Rows by id, or ``NotFound`` in words; and the segmentation parameters a sample's
acquisitions use."""

from __future__ import annotations

from sqlalchemy.orm import Session

from server.estimation.segmentation import SegmentationParams
from server.services.errors import Conflict, NotFound
from server.store import repository as repo
from server.store.models import Biopsy, Patient, Sample, ServoJob


def load_patient(session: Session, patient_id: int) -> Patient:
    patient = repo.get_patient(session, patient_id)
    if patient is None:
        raise NotFound.of("patient", patient_id)
    return patient


def load_sample(session: Session, sample_id: int) -> Sample:
    sample = repo.get_sample(session, sample_id)
    if sample is None:
        raise NotFound.of("sample", sample_id)
    return sample


def load_biopsy(session: Session, biopsy_id: int) -> Biopsy:
    biopsy = repo.get_biopsy(session, biopsy_id)
    if biopsy is None:
        raise NotFound.of("biopsy", biopsy_id)
    return biopsy


def load_job(session: Session, job_id: int) -> ServoJob:
    job = repo.get_job(session, job_id)
    if job is None:
        raise NotFound.of("servo job", job_id)
    return job


def sample_segmentation(sample: Sample, *, reference: Biopsy | None = None) -> SegmentationParams:
    """The segmentation parameters to use: those a reference biopsy was segmented with, else
    the sample's (Conflict when they no longer fit the pipeline, e.g. a parameter was
    renamed)."""
    stored = sample.segmentation_params
    if reference is not None and "segmentation_params" in reference.device_settings:
        stored = reference.device_settings["segmentation_params"]
    try:
        return SegmentationParams.from_dict(stored)
    except (TypeError, ValueError) as exc:
        raise Conflict(
            f"sample {sample.id}'s stored segmentation parameters are not valid: {exc}",
            kind="stale-segmentation",
        ) from None
