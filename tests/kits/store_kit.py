"""A volume and a stored biopsy for the store's tests (``_volume``, ``_biopsy``)."""

from __future__ import annotations

import datetime as dt
from typing import Any

import numpy as np

from server.devices.interfaces import Volume
from server.store import Biopsy
from server.store import repository as repo
from server.store.db import Database

VOXEL_UM = (20.0, 25.0, 3.46)


def _volume(
    shape: tuple[int, int, int] = (12, 10, 20), dtype: Any = np.uint8, seed: int = 0
) -> Volume:
    rng = np.random.default_rng(seed)
    data = rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)
    return Volume(
        data=data,
        voxel_size_um=VOXEL_UM,
        acquired_at=dt.datetime(2024, 5, 6, 7, 8, 9, 123456, tzinfo=dt.UTC),
        metadata={"preset": "tiny", "seed": np.int64(seed), "driver": "simulated"},
    )


def _biopsy(db: Database, *, seed: int = 0, role: str = "reference", ref: Biopsy | None = None):
    with db.session() as s:
        if ref is None:
            patient = repo.create_patient(s, external_id=f"P-{seed}", actor="lims-1")
            sample = repo.create_sample(
                s, patient=patient, label="fly 1", kind="fly", actor="lims-1"
            )
        else:
            sample = repo.get_sample(s, ref.sample_id)
        T = np.eye(4)
        T[:3, 3] = [4.0, 4.5, 1.2]
        pts = np.random.default_rng(seed).normal(size=(50, 3))
        return repo.create_biopsy(
            s,
            sample=sample,
            role=role,
            volume=_volume(seed=seed),
            cloud_points=pts,
            T_oct_sample=T,
            robot_q=[0.0, 0.1, 0.2, 1.0, 2.0, 3.0],
            quality={"eigen_ratios": np.array([2.0, 3.0]), "touches_fov_border": False},
            device_settings={"preset": "tiny", "driver": "simulated"},
            acquired_by="operator-1",
            data_dir=db.data_dir,
            reference_biopsy=ref,
        ), pts
