"""The comparison's difference image across sessions (issue 26): an unchanged sample scanned
on another day (its noise floor and brightness moved by several dB) reads unchanged, once
each volume is laid on its own session's levels; a real change still shows."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from server.devices.interfaces import Volume
from server.devices.sim.rig import SimulatedRig
from server.geometry.transforms import pose_to_T
from server.services.aligned import DIFFERENCE_RANGE_DB, compare_png

#: Sessions of the simulator (rig realism): the issue's reference day (noise floor −3.5 dB,
#: brightness −2.8 dB) and another (floor +2.9 dB, brightness +2.6 dB).
REFERENCE_DAY, FOLLOW_UP_DAY = 0, 91
POSE = (4.0, 4.5, 1.0, 0.0, 0.0, 10.0)
#: A pixel reads changed beyond a quarter of the colour scale (5 dB).
CHANGED_LEVEL = round(255 * 5.0 / DIFFERENCE_RANGE_DB)


def _scans(seeds: tuple[int, ...]) -> list[Volume]:
    rig = SimulatedRig(preset="quarter", sample="fly", realism="rig", seed=0)
    rig.place_sample(T_oct_sample=pose_to_T(POSE))
    out = []
    for seed in seeds:
        rig.new_session(seed=seed)
        out.append(rig.scanner.acquire())
    return out


@pytest.fixture(scope="module")
def days() -> list[Volume]:
    return _scans((REFERENCE_DAY, FOLLOW_UP_DAY))


def _changed_share(followup: Volume, reference: Volume, axis: str) -> float:
    """Share of the difference image's pixels that read changed (green or magenta beyond
    ``CHANGED_LEVEL``; the white scale bar is neither)."""
    png = compare_png(
        followup, reference, T_fu_ref=np.eye(4), axis=axis, index=None, view="difference",
        db_per_count=70.0 / 255.0,
    )  # fmt: skip
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g = rgb[..., 0], rgb[..., 1]
    green = (g > CHANGED_LEVEL) & (r < 8)
    magenta = (r > CHANGED_LEVEL) & (g < 8)
    return float(np.mean(green | magenta))


def test_the_sessions_differ(days: list[Volume]) -> None:
    ref, fu = (v.metadata for v in days)
    assert fu["session_noise_floor_db"] - ref["session_noise_floor_db"] > 6
    assert fu["session_brightness_db"] - ref["session_brightness_db"] > 5


@pytest.mark.parametrize("axis", ["y", "x"])
def test_an_unchanged_sample_on_another_day_reads_unchanged(days: list[Volume], axis) -> None:
    reference, followup = days
    assert _changed_share(followup, reference, axis) < 0.02


def test_the_same_day_reads_unchanged_and_a_real_change_still_shows(days: list[Volume]) -> None:
    reference, followup = days
    assert _changed_share(reference, reference, "y") == 0.0
    # A quarter of the field 11 dB brighter (40 counts) than the rest of its day.
    data = np.array(followup.data).astype(np.int16)
    data[: data.shape[0] // 4] += 40
    cut = Volume(
        data=np.clip(data, 0, 255).astype(np.uint8), voxel_size_um=followup.voxel_size_um,
        acquired_at=followup.acquired_at, metadata=followup.metadata,
        origin_mm=followup.origin_mm,
    )  # fmt: skip
    changed, same = _changed_share(cut, reference, "y"), _changed_share(followup, reference, "y")
    assert changed > 0.15 and same < 0.02, (changed, same)  # the quarter: a change
