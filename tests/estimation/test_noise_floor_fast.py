"""The noise floor's byte histogram without its copy (``fast.histogram``, issue 27) against
its oracle, ``np.bincount`` of the strided subsample: the same counts, and so the same floor
and threshold, on random arrays (every byte value, odd depths, steps, empty and one-row
cases) and on simulated rig volumes with the simulator's artefacts (fixed lines, a cover, a
mirror image, in-scan motion; ``rig`` realism's own glints, ghosts and fixed pattern in each)."""

from __future__ import annotations

import numpy as np
import pytest

from server.devices.sim.rig import SimulatedRig
from server.estimation import surface
from server.estimation.fast import histogram

pytestmark = pytest.mark.skipif(not histogram.available, reason="numba is not installed")


def oracle(flat: np.ndarray, step: int) -> np.ndarray:
    return np.bincount(flat[::step].ravel())


@pytest.mark.parametrize("seed", range(6))
def test_the_counts_are_bincounts_of_the_strided_rows(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, nz = int(rng.integers(1, 300)), int(rng.integers(1, 70))  # depths not a lane multiple
    top = int(rng.integers(1, 256))
    flat = rng.integers(0, top + 1, size=(n, nz), dtype=np.uint8)
    for step in (1, 2, 7, n, n + 3):
        np.testing.assert_array_equal(histogram.row_level_counts(flat, step), oracle(flat, step))


def test_edges_and_refusals() -> None:
    np.testing.assert_array_equal(histogram.row_level_counts(np.zeros((0, 8), np.uint8), 1), [])
    one = np.full((1, 9), 255, np.uint8)
    np.testing.assert_array_equal(histogram.row_level_counts(one, 1), oracle(one, 1))
    assert len(histogram.row_level_counts(one, 1)) == 256  # up to the highest level present
    for bad, step in ((np.zeros((4, 4), np.uint16), 1), (np.zeros((4, 4), np.uint8), 0)):
        with pytest.raises(ValueError, match="uint8"):
            histogram.row_level_counts(bad, step)
    with pytest.raises(ValueError, match="C-ordered"):
        histogram.row_level_counts(np.zeros((4, 6), np.uint8)[:, ::2], 1)


ARTEFACTS = (
    {},
    {"fixed_lines": [{"depth_mm": 0.2, "db": 12.0}]},
    {"cover": {"kind": "coverslip", "z_mm": 2.3, "tilt_deg": 1.0}},
    {"mirror": True},
    {"cover": {"kind": "liquid", "z_mm": 2.3, "tilt_deg": 1.0}, "mirror": True},
    {"motion": {"vibration_um": 3.0, "settle_um": 8.0}},
)


@pytest.fixture(scope="module")
def rig() -> SimulatedRig:
    rig = SimulatedRig(preset="quarter", sample="fly", seed=4, realism="rig")
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
    return rig


@pytest.mark.parametrize("spec", ARTEFACTS, ids=lambda s: ",".join(s) or "none")
def test_the_floor_of_a_rig_volume_with_artefacts_is_the_plain_one(
    rig: SimulatedRig, spec: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig.set_artefacts(spec)
    data = rig.scanner.acquire().data
    flat = data.reshape(-1, data.shape[-1])
    for step in (1, 351, 5):
        np.testing.assert_array_equal(histogram.row_level_counts(flat, step), oracle(flat, step))
    fast = surface.noise_threshold(data, k=4.0)
    monkeypatch.setattr(surface, "DEFAULT_IMPLEMENTATION", "plain")
    assert surface.noise_threshold(data, k=4.0) == fast
