"""A reference's stored platform offset is compared only where it was read as a follow-up's
is (``platform_shift.OFFSET_METHOD``): one stored by the older reading (a RANSAC plate under
the cloud's centroid) differs from today's by up to tens of µm with no cover (163 against
190 µm on the API bench's reference), and would pass for an unseen cover or hide one."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from server.estimation.platform_shift import OFFSET_METHOD, OFFSET_METHOD_KEY
from server.services.repositioning import _platform_offset_um


def _biopsy(quality: dict[str, Any] | None) -> Any:
    return SimpleNamespace(quality=quality)


def test_an_offset_read_today_is_compared() -> None:
    quality = {"platform_offset_um": 190.4, OFFSET_METHOD_KEY: OFFSET_METHOD}
    assert _platform_offset_um(_biopsy(quality)) == 190.4


def test_an_offset_read_another_way_is_not() -> None:
    assert _platform_offset_um(_biopsy({"platform_offset_um": 163.0})) is None
    old = {"platform_offset_um": 163.0, OFFSET_METHOD_KEY: "ransac-under-centroid"}
    assert _platform_offset_um(_biopsy(old)) is None
    assert _platform_offset_um(_biopsy(None)) is None
