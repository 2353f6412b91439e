"""A cover rides on the platform within a C-scan too (issue 21; ``artefact_covers``): a dish
of liquid on a table shaken by 1 µm at 10 Hz moves with it as one body, so its surface shows
the vibration as the sample under it does, and what lies beneath is seen moved by the
vibration itself. Before, the faces stood at the C-scan's mean offset while the sample moved
beneath them: the surface showed nothing (rms 0.0 µm) and the plate beneath a liquid moved
n = 1.33 times the vibration (its path through the water changed with it)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from test_scan_motion import GRID, STILL, Scene, scanner

from server.devices.sim.artefacts import Artefacts, Cover
from server.devices.sim.motion import ScanMotion

#: The liquid's surface 0.1 mm down (2.9 mm over the platform's home, 3 mm down), 2° off
#: level (not facing the beam: no saturation); the plate 0.2 mm down beneath it.
LIQUID = Artefacts(cover=Cover(kind="liquid", z_mm=2.9, tilt_deg=2.0))
SHAKEN = ScanMotion(vibration_um=1.0, vibration_lateral=0.0, settle_um=0.0, creep_um_per_min=0.0)
#: The face's window (voxels) and the plate's beneath it.
FACE_BELOW_K = 50


def _peaks_um(linear: npt.NDArray[np.float64]) -> tuple[npt.NDArray, npt.NDArray]:
    """(nx, ny) the face's and the plate's depths (µm): each window's brightest voxel refined
    by a parabola through its log and its neighbours'."""
    out = []
    for lo, hi in ((1, FACE_BELOW_K), (FACE_BELOW_K, linear.shape[2] - 1)):
        w = linear[..., lo:hi]
        k = np.clip(np.argmax(w, axis=2), 1, w.shape[2] - 2)
        a, b, c = (np.log(np.take_along_axis(w, (k + d)[..., None], 2)[..., 0]) for d in (-1, 0, 1))
        out.append((lo + k + 0.5 + 0.5 * (a - c) / (a - 2.0 * b + c)) * GRID.voxel_size_um[2])
    return out[0], out[1]


def _per_bscan(dz: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Each B-scan's median offset, less the series' linear part."""
    m = np.median(dz, axis=0)
    b = np.arange(len(m))
    return m - np.polyval(np.polyfit(b, m, 1), b)


def test_a_liquid_surface_and_what_lies_beneath_it_move_with_the_table() -> None:
    scene = Scene()
    oct_ = scanner(STILL, scene=scene)
    oct_.set_artefacts(LIQUID)
    oct_.set_motion(STILL)  # the artefacts bring the rig's default motion back
    face0, plate0 = _peaks_um(oct_.acquire_linear().astype(np.float64))
    # The face where it was put: 0.1 mm down at the dish's axis, tilted 2° across the field.
    assert np.median(face0) == pytest.approx(100.0, abs=40.0)
    oct_.set_motion(SHAKEN)
    face1, plate1 = _peaks_um(oct_.acquire_linear().astype(np.float64))
    face, plate = _per_bscan(face1 - face0), _per_bscan(plate1 - plate0)
    # 1 µm rms at 10 Hz over B-scans 8 ms apart, less its linear part: ~0.9-1 µm.
    assert float(np.std(face)) == pytest.approx(1.0, rel=0.2), np.std(face)
    assert float(np.std(plate)) == pytest.approx(1.0, rel=0.2), np.std(plate)
    # The two agree B-scan by B-scan (before: the face still, the plate 1.33 µm rms).
    assert float(np.std(face - plate)) < 0.3, np.std(face - plate)
