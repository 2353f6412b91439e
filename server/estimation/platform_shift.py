"""Where the platform lies against where the robot says it is, scan to scan (issue 21): an
optical layer the beam passes that no face shows.

A cover over the sample whose faces do not show (a coverslip tilted beyond ~3° sends its
reflection past the fibre; a liquid's surface likewise) still delays everything beneath it:
(n − 1)·t = 78 µm under a 0.15 mm coverslip, a third of the depth under a liquid. The sample
then reads that much deeper, and the loop puts it back that far off, with nothing in the
volume to say so but one thing: the platform, beneath the same layer, reads as much deeper
than the hexapod's pose predicts.

The prediction (the hand-eye estimate and the robot's reported pose) is itself off by up to a
few tenths of a mm, but by nearly the same amount scan to scan: the platform's **offset**
(measured minus predicted, along the normal, at the field's centre) at the reference is
taken off the current one. What remains, the **shift**, is the layer: with no cover within
±3 µm (the API bench's job over 25 scans, and the fly 3.6 mm and 15° off its reference, at
``CalibrationError(1.0, 0.2)``; −30 to +77 µm when the plate was a RANSAC pick read under
the cloud, ``_deepest``), +76 µm under an unseen coverslip (``UNSEEN_LAYER_UM`` between).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from server.estimation.artefacts import ArtefactReport, Interface
from server.estimation.fast import depth_plane as depth_plane_fast
from server.estimation.glass_floor import glass_above
from server.estimation.interfaces import TOLERANCE_MM, dominant_plane, parallel
from server.estimation.platform_plane import Plane
from server.estimation.surface import SurfaceMap
from server.geometry.transforms import FloatArray

__all__ = [
    "OFFSET_METHOD",
    "OFFSET_METHOD_KEY",
    "UNSEEN_LAYER_UM",
    "platform_offset_um",
    "platform_shift_um",
]

#: The returns about the platform's fit searched for its plate (the tape 60 µm, dust), mm,
_BAND_MM = 0.1
#: a plane beneath the one most lie on, with this share of its returns, is the plate,
_BENEATH_SHARE = 0.2
#: out of a regular subsample of the grid's A-scans of this many,
_SAMPLE = 8192
#: of which at least this many there; its RANSAC's hypotheses.
_MIN_POINTS = 30
_HYPOTHESES = 48
#: The plate beneath the tape for the offset: this quantile of the band's depths about their
#: plane (the plate holds two thirds to nine tenths of the field; the deepest of its returns).
_DEEP_QUANTILE = 0.9
#: A platform this much deeper than at the reference (against the robot's prediction both
#: times) lies under an optical layer the reference did not have (module docstring).
UNSEEN_LAYER_UM = 50.0
#: How ``platform_offset_um`` reads the offset, stored beside a reference's (an offset read
#: another way, under the cloud's centroid from a RANSAC plate before, differs from today's
#: by up to tens of µm: it cannot be compared).
OFFSET_METHOD = "plate-quantile-at-field-centre"
#: Its key in a biopsy's stored quality figures.
OFFSET_METHOD_KEY = "platform_offset_method"


def platform_offset_um(
    surface: SurfaceMap,
    platform: Plane | None,
    hint: tuple[npt.ArrayLike, npt.ArrayLike] | None,
    points_mm: npt.ArrayLike,
    report: ArtefactReport | None,
    *,
    data: npt.NDArray[np.uint8] | npt.NDArray[np.uint16] | None = None,
    db_count: float | None = None,
) -> tuple[float | None, Interface | None]:
    """How much deeper the platform's plate lies in ``surface`` than the predicted one
    (``hint``) at the field's centre, µm (> 0: deeper, farther from the scanner). The
    plate is found again among the returns about the segmented ``platform``: that fit mixes
    in the tape, 60 µm proud, and tilts to it (a reference's fit read 33 µm above the plate
    where its tape showed in a third of the returns, the next session's in a tenth on it).
    None where it says nothing: no hint or no cloud, the platform not found (the refinement
    kept the hint itself) or a glass floor taken for it (a dish's top, not the plate the
    robot moves), or a glass floor over the plate too weak for the threshold (``data``, the
    volume's samples: ``glass_floor.glass_above``, returned second)."""
    P = np.asarray(points_mm, dtype=np.float64)
    if platform is None or hint is None or len(P) == 0:
        return None, None
    if report is not None and any(i.kind == "dish" for i in report.interfaces):
        return None, None
    predicted = Plane.oriented(*hint)
    if _within(platform.point_mm, predicted.point_mm, 1e-9) and _within(
        platform.normal, predicted.normal, 1e-12
    ):
        return None, None  # the hint itself (a region's, moved back into the oct frame)
    band = _band(surface, platform)  # the plate's and the deepest plane's returns alike
    plate = _plate(band)
    if plate is None:
        return None, None
    if data is not None:
        lines = () if report is None else tuple(d for d, _ in report.lines)
        glass = glass_above(data, surface, plate, db_count=db_count, line_depths_mm=lines)
        if glass is not None:
            return None, glass  # seen through a glass floor: deeper by its refraction
    # The plate's depth from all the returns about it, not ``plate``'s RANSAC pick: that
    # flips scan to scan between the tape, the plate and a plane tilted across both, 20-56 µm
    # apart; and at a point fixed in the oct frame, not under the cloud, which moves with the
    # sample while the measured and predicted plates lie at an angle (the hand-eye error,
    # ~1.3° on the simulated rig: 22 µm per mm). Both read as an unseen cover on the API
    # bench's job, which has none (the platform "56 µm deeper" after 14 scans).
    deepest = _deepest(band)
    if deepest is None:
        return None, None
    c = _field_centre(surface, P)
    return float(deepest.height(c)[0] - predicted.height(c)[0]) * 1000.0, None


def _within(a: FloatArray, b: FloatArray, atol: float) -> bool:
    """``np.allclose(a, b, rtol=0.0, atol=atol)`` (equal infinities close, NaN never) without
    its ~25 µs of checks for two 3-vectors (Python's floats: no warning for inf - inf)."""
    return all(abs(x - y) <= atol or x == y for x, y in zip(a.tolist(), b.tolist(), strict=True))


def _band(surface: SurfaceMap, platform: Plane) -> FloatArray:
    """(n, 3) a regular subsample of the returns within ``_BAND_MM`` of ``platform``."""
    nx, ny = surface.shape
    step = max(1, (nx * ny) // _SAMPLE)
    flat = np.arange(0, nx * ny, step)
    depth = surface.depth_mm.reshape(-1)[flat]
    ok = np.isfinite(depth)
    x, y = surface.xy_mm()
    i, j = np.divmod(flat[ok], ny)
    P = np.column_stack([x[i], y[j], depth[ok]])
    return np.compress(np.abs(platform.height(P)) <= _BAND_MM, P, axis=0)  # = P[mask], faster


def _deepest(P: FloatArray, *, plain: bool = False) -> Plane | None:
    """The plate beneath the tape (None: too few returns in the ``_band`` ``P``): oriented by the
    least squares of the deeper half of the band's returns (the tape, proud, mostly in the
    other half), through the ``_DEEP_QUANTILE`` of their depths about it. Measured on the API
    bench's job (no cover, 16 scans, the sample moved 1.8 mm): the plate's depth at the
    field's centre within 1.2 µm, where ``_plate``'s spanned 12 µm and flipped by 25-56.
    ``plain``: ``np.linalg.lstsq`` (the oracle) instead of the sums (``fast.depth_plane``:
    the same planes to float rounding)."""
    if len(P) < _MIN_POINTS:
        return None
    fast = not plain and depth_plane_fast.available
    coef = depth_plane_fast.depth_plane(P) if fast else _depth_plane(P)
    r = P[:, 2] - _depth_at(coef, P)
    if fast:  # the deeper half's sums where they lie, no masked copy
        coef = depth_plane_fast.depth_plane(P, r, float(np.median(r)))
    else:
        coef = _depth_plane(np.compress(r >= np.median(r), P, axis=0))
    r = P[:, 2] - _depth_at(coef, P)
    dz = float(np.quantile(r, _DEEP_QUANTILE))
    normal = np.array([coef[0], coef[1], -1.0])
    point = np.array([0.0, 0.0, coef[2] + dz])
    return Plane.oriented(point, normal / np.linalg.norm(normal))


def _depth_plane(P: FloatArray) -> FloatArray:
    """(3,) a, b, c of the least-squares depth z = a·x + b·y + c of ``P``."""
    A = np.column_stack([P[:, 0], P[:, 1], np.ones(len(P))])
    return np.asarray(np.linalg.lstsq(A, P[:, 2], rcond=None)[0], dtype=np.float64)


def _depth_at(coef: FloatArray, P: FloatArray) -> FloatArray:
    return np.asarray(coef[0] * P[:, 0] + coef[1] * P[:, 1] + coef[2], dtype=np.float64)


def _field_centre(surface: SurfaceMap, points_mm: FloatArray) -> FloatArray:
    """(1, 3) the centre of the scan's field, at the cloud's mean depth."""
    x, y = surface.xy_mm()
    depth = float(points_mm[:, 2].mean())
    return np.array([[0.5 * (x[0] + x[-1]), 0.5 * (y[0] + y[-1]), depth]])


def _plate(P: FloatArray) -> Plane | None:
    """The plate about the segmented platform (None: too few returns there) from its
    ``_band`` ``P``: the plane most of them lie on, or a parallel one beneath it holding at
    least ``_BENEATH_SHARE`` as many (the plate where the tape holds more of the field)."""
    if len(P) < _MIN_POINTS:
        return None
    rng = np.random.default_rng(0)
    best = dominant_plane(P, rng, hypotheses=_HYPOTHESES)
    if best is None:
        return None
    h = best.height(P)
    n_on = np.count_nonzero(np.abs(h) <= TOLERANCE_MM)
    below = np.compress(h < -2 * TOLERANCE_MM, P, axis=0)
    if len(below) >= max(_MIN_POINTS, _BENEATH_SHARE * n_on):
        deeper = dominant_plane(below, rng, hypotheses=_HYPOTHESES)
        if deeper is not None and parallel(deeper, best):
            on = np.count_nonzero(np.abs(deeper.height(below)) <= TOLERANCE_MM)
            if on >= _BENEATH_SHARE * n_on:
                return deeper
    return best


def platform_shift_um(offset_um: float | None, reference_offset_um: float | None) -> float | None:
    """The platform's offset against the reference's (None where either is unknown)."""
    if offset_um is None or reference_offset_um is None:
        return None
    return offset_um - reference_offset_um
