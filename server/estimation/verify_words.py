"""What a scan that cannot be used shows, in words with a remedy (``verify``'s check says
whether it can): a flat surface spanning the field (``field_plane``), a scan that matched
nothing of its reference, a sample at the field of view's border."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from server.devices.presets import ScanPreset
from server.estimation.artefacts import ArtefactReport


def field_plane(
    points_mm: npt.ArrayLike, *, ascans: int, dz_mm: float
) -> tuple[float, float] | None:
    """(depth mm, tilt deg) of a flat surface spanning the field in the cloud, or None: a level
    one holding at least half of the grid's ``ascans`` and of the cloud within two depth
    samples of one depth (a line at a fixed depth in every A-scan, a coverslip lying flat: it
    may leave a sample beneath it some A-scans), or the whole cloud a plane over at least 80 %
    of them within 20 µm rms (a tilted coverslip). A sample is a few mm across in an 8 x 9 mm
    field, and curved: neither."""
    P = np.asarray(points_mm, dtype=np.float64)
    if ascans <= 0 or len(P) < max(4, ascans // 2):
        return None
    z = P[:, 2]
    width = max(2.0 * dz_mm, 0.005)
    edges = np.arange(z.min(), z.max() + 2.0 * width, width)
    counts, edges = np.histogram(z, bins=edges)
    k = int(np.argmax(counts))
    level = (z >= edges[k] - width) & (z <= edges[k + 1] + width)
    if np.count_nonzero(level) >= max(ascans, len(P)) / 2:
        return float(np.median(z[level])), 0.0
    if len(P) < 0.8 * ascans:
        return None
    sub = P[:: max(1, len(P) // 20000)]
    centred = sub - sub.mean(axis=0)
    w, V = np.linalg.eigh(centred.T @ centred / max(len(sub) - 1, 1))
    if math.sqrt(max(float(w[0]), 0.0)) > 0.02:
        return None
    return float(np.median(z)), math.degrees(math.acos(min(1.0, abs(float(V[2, 0])))))


def field_plane_words(depth_mm: float, tilt_deg: float) -> str:
    """What a flat surface spanning the field most likely is, and what to do about it."""
    if tilt_deg < 0.2:
        what = (
            f"a bright plane spanning the field at {depth_mm:.2f} mm depth, level: a line at "
            "a fixed depth in every A-scan (the scanner's DC or autocorrelation line, "
            "fixed-pattern noise), or a coverslip, dish bottom or liquid surface lying flat?"
        )
    else:
        what = (
            f"a bright plane spanning the field at {depth_mm:.2f} mm depth, tilted by "
            f"{tilt_deg:.1f}°: a coverslip, a dish bottom or a liquid surface?"
        )
    return (
        f"{what} It hides the sample where it lies above it. Remedy: take the scanner's "
        "background (reference) spectrum again so that fixed lines are subtracted, or set "
        "the depth range to begin below the line; remove a coverslip or lid, or lift the "
        "sample off the dish's bottom; then start again"
    )


def seen_words(share: float | None, coverage: float | None, fitness: float | None) -> str:
    """The figures a scan was judged by, in words."""
    parts = []
    if share is not None:
        parts.append(f"{100 * share:.0f} % of its points on the reference's surface")
    if coverage is not None:
        parts.append(f"{100 * coverage:.0f} % of the reference seen again")
    if fitness is not None:
        parts.append(f"ICP fitness {fitness:.2f}")
    return ", ".join(parts)


def unmatched_words(
    *,
    share: float | None,
    coverage: float | None,
    fitness: float | None,
    plane: tuple[float, float] | None,
    artefacts: ArtefactReport | None = None,
    registration_failed: bool = False,
) -> str:
    """Why a scan that matched nothing of the reference gives no pose, with a remedy; what
    the pipeline's defences found in it (``artefacts``) is its own sentence after the
    causes (an outside tester's case: fixed lines' "so that the system removes it" ran on
    into "another sample, a mirror image …"). ``registration_failed``: the cloud lies on
    the reference's surface and covers it, only ICP's fitness failed (an outside tester's
    box near its reference: 100 % on the surface, 100 % seen again, fitness 0.00): a fit
    that failed, not another sample."""
    seen = f"the scan matched nothing of the reference ({seen_words(share, coverage, fitness)})"
    found = None if artefacts is None else artefacts.words()
    also = "" if found is None else f" The scan also showed {found.rstrip('.')}."
    if plane is not None:
        found_first = seen if found is None else f"{seen}; the scan showed {found}"
        return f"{found_first}: {field_plane_words(*plane)}"
    if registration_failed:
        return (
            f"{seen}: its points lie on the reference's surface and cover it again, so the "
            "sample is this reference's and near its pose, but ICP's registration found no "
            "fit: the fit failed, not the sample (a shape of few flat faces gives it little "
            "to hold on). Start again with method PCA (no registration to fail), and report "
            f"the scan.{also}"
        )
    return (
        f"{seen}: another sample, a mirror image (a scan direction reversed), something else "
        "hiding the sample, or the sample too far from its reference pose to register? Check "
        "that the sample on the platform is this reference's, the scanner's scan directions "
        "and what else is in view, put the sample back closer to its reference pose, and "
        f"start again.{also}"
    )


def border_words(
    points_mm: npt.ArrayLike, grid: ScanPreset, artefacts: ArtefactReport | None = None
) -> str:
    """The sample touches the field of view's border: and what a plane spanning it may be,
    or what the defences found (a mirror image: the sample above the top of the range)."""
    words = "the sample touches the field of view's border"
    found = None if artefacts is None else artefacts.words()
    if found is not None:
        words = f"{words}; the scan showed {found}"
    plane = field_plane(points_mm, ascans=ascans_of(grid), dz_mm=grid.voxel_size_um[2] / 1000.0)
    if plane is not None:
        return f"{words}: {field_plane_words(*plane)}"
    if found is None:  # nothing else to blame: say what a person does
        words += ": put it back nearer the middle of the field, near its reference pose"
    return words


def ascans_of(grid: ScanPreset) -> int:
    """The grid's A-scans (lateral nodes)."""
    return grid.shape[0] * grid.shape[1]
