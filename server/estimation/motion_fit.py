"""The sample's axial motion during the C-scan read against the registered reference (issue
21, point 2): each B-scan's points' axial residual to the reference surface.

The surface's own B-scan-to-B-scan consistency (``motion``) cannot tell motion from shape
where the sample fills the B-scans: a window on the branch, its platform tilted 16° by the
hexapod, read 1.6 µm rms of "motion" on a still scan, and its correction put the estimate
0.1-0.24° off (full scans and windows on opposite sides: the fast verdict never earned).
Once the cloud is registered, the reference explains the shape: what is left along the beam,
per B-scan (5 ms of a 2.4 s C-scan), is the motion. Taken off and registered again (three
rounds: each one's registration absorbs part of the next one's offsets), 3 µm of vibration
at 10 Hz on the fly left 0.024-0.038° against 0.10° uncorrected (0.026-0.048° with the
surface's own reading); on the ant at 1 µm the surface's reading made it worse (0.033-0.062°
against 0.037-0.041°), this one not (0.016-0.036°).

Slow motion (creep, a vibration line below ~1 Hz) moves the B-scans as a tilt does: no
single volume tells the two apart, so the registration keeps it (the polynomial of degree
``DEGREE`` over the B-scans is taken off the offsets)."""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from server.estimation.artefacts import ArtefactReport, ScanMotion
from server.estimation.fast import groups
from server.estimation.fast.groups import bin_medians
from server.estimation.icp import IcpResult, ReferenceModel
from server.estimation.icp_pose import refine_pose
from server.geometry.transforms import FloatArray, apply_T, invert_T

__all__ = [
    "DEGREE",
    "MIN_EXPLAINED",
    "MIN_RMS_UM",
    "ROUNDS",
    "Corrected",
    "MotionReading",
    "corrected",
    "read_motion",
    "repeated",
    "reported",
]

#: The offsets' smooth part over the B-scans a registration cannot tell from a tilt.
DEGREE = 1
#: Corrected from this rms up (µm): a still sample reads 0.3-0.8 µm (the speckle off the
#: reference's A-scans, the default 0.3 µm of vibration in the scan and in the reference),
#: and a correction from there took out some of the ant's roll with it (0.063-0.088° rms
#: over 12 placements against 0.061° uncorrected).
MIN_RMS_UM = 1.0
#: … and up to this (µm): beyond it (and short of a rescan) what the residuals show per
#: B-scan is not a rigid motion of the view the correction could undo (the ant under a
#: liquid, 1 µm of vibration: 3.7-5.3 µm rms, 13-23 µm jumps read on its windows, and
#: taking them off left it 1.6° off where the registration alone was 0.18° off).
MAX_RMS_UM = 3.0
#: … and where the offsets take at least this share of the residuals' spread away: 3 µm and
#: 1.5 µm of vibration on the fly 0.93 and 0.74; a deformed fly's or branch's B-scans (a
#: shape the reference does not have, read as 1.2-3.2 µm) 0.01-0.31, whose "correction"
#: moved a marked site's TRE by ~0.5 µm.
MIN_EXPLAINED = 0.5
#: Offset readings and registrations at most.
ROUNDS = 3
#: A B-scan's offset needs this many matched points.
MIN_POINTS = 6
#: A point's residual counts where its normal is within 60° of the beam (a steep face's
#: residual is mostly lateral).
_MIN_AXIAL = 0.5
#: Residuals beyond this are not the surface's (mm): the match check's neighbourhood.
_NEAR_MM = 0.05
#: The query's bound: the extent's and the match check's (``extent.BEYOND_MM``,
#: ``VerifyParams.neighbour_mm``), whose queries of the same cloud at the same pose the
#: reference's index then answers from this one (``CellIndex``'s ``remember``): the same
#: nearest points, ~0.5 ms each on the full preset's fly (issue 27).
_ASKED_MM = 0.15
#: Rescan beyond this rms or this jump between B-scans (µm): ``motion``'s figures.
RESCAN_RMS_UM = 15.0
RESCAN_JUMP_UM = 25.0
#: The surface's reading of a knock is taken where this one reads at least this rms (µm).
CONFIRM_RMS_UM = 2.5
#: A rescan whose offsets correlate with the last rescan's this much is the view's shape, not
#: a knock (``repeated``): the domain run's ant put back 2.3 mm off read (its surface's own
#: reading: the reference's read too few B-scans) 54.63, 54.71 and 54.63 µm jumps and
#: 6.12-6.13 µm rms on three scans in a row, and its job failed with the sample unmoved.
REPEAT_CORRELATION = 0.9
#: … or, read without offsets, whose rms and largest jump lie within this share of the last's
#: (those three: 0.3 % and 0.15 %; a vibration's largest jump changes by ~10 % scan to scan).
REPEAT_SHARE = 0.01


@dataclasses.dataclass(frozen=True)
class MotionReading:
    """The per-B-scan offsets of one registration."""

    offsets_um: FloatArray
    """(nb,) each B-scan's axial offset beyond its smooth part (µm, deeper > 0; 0 where a
    B-scan had too few matched points)."""
    bscan: npt.NDArray[np.int64]
    """(n,) each point's index into ``offsets_um``."""
    explained: float = 1.0
    """The share of the points' axial residuals' spread (robust) the offsets take away: a
    motion moves every point of a B-scan alike; a deformation, a shape the reference does
    not have, moves them each its own way and its B-scans' medians take little of it."""

    @property
    def rms_um(self) -> float:
        return float(np.sqrt(np.mean(self.offsets_um**2))) if len(self.offsets_um) else 0.0

    @property
    def max_jump_um(self) -> float:
        o = self.offsets_um
        return float(np.max(np.abs(np.diff(o)))) if len(o) > 1 else 0.0

    def take_off(self, points_mm: FloatArray) -> FloatArray:
        """``points_mm`` with each B-scan's offset taken off along the beam."""
        out = np.array(points_mm, dtype=np.float64, copy=True)
        out[:, 2] -= self.offsets_um[self.bscan] / 1000.0
        return out


def read_motion(
    reference: ReferenceModel, points_mm: FloatArray, *, T_oct_sample: FloatArray, dy_mm: float
) -> MotionReading | None:
    """The B-scan offsets of ``points_mm`` (oct frame, on a grid of B-scan pitch ``dy_mm``)
    registered by ``T_oct_sample`` onto ``reference``; None with too few B-scans read."""
    P = np.asarray(points_mm, dtype=np.float64)
    if len(P) < MIN_POINTS or dy_mm <= 0.0:
        return None
    T_ref_oct = reference.T_oct_sample @ invert_T(T_oct_sample)
    X = apply_T(T_ref_oct, P)
    # Asked within the extent's and the match check's bound (``_ASKED_MM``), cut at its own.
    d, j = reference.coarse_index.query(X, k=1, distance_upper_bound=_ASKED_MM)
    near = np.flatnonzero(d < _NEAR_MM)
    normals = np.asarray(reference.cloud_coarse.normals)[j[near]]
    r = np.einsum("ij,ij->i", X[near] - reference.coarse_index.data[j[near]], normals)
    along = normals @ (T_ref_oct[:3, :3] @ np.array([0.0, 0.0, 1.0]))  # the beam, ref frame
    axial = np.abs(along) >= _MIN_AXIAL
    bscan_all = np.rint(P[:, 1] / dy_mm).astype(np.int64)
    bscan_all -= bscan_all.min()
    b, dz = bscan_all[near[axial]], r[axial] / along[axial] * 1000.0
    nb = int(bscan_all.max()) + 1
    offsets = (
        bin_medians(b, dz, nb, min_count=MIN_POINTS) if groups.available else _medians(b, dz, nb)
    )
    good = np.isfinite(offsets)
    if np.count_nonzero(good) < 3 * (DEGREE + 2):
        return None
    k = np.arange(nb, dtype=np.float64)
    coef = np.polynomial.polynomial.polyfit(k[good], offsets[good], DEGREE)
    offsets = np.where(good, offsets - np.polynomial.polynomial.polyval(k, coef), 0.0)
    before = _spread(dz)
    after = _spread(dz - offsets[b])
    explained = 1.0 - (after / before) ** 2 if before > 0.0 else 0.0
    return MotionReading(offsets_um=offsets, bscan=bscan_all, explained=explained)


def _spread(v: FloatArray) -> float:
    """A robust sigma (1.4826 median absolute deviation)."""
    return 1.4826 * float(np.median(np.abs(v - np.median(v)))) if len(v) else 0.0


def _medians(b: npt.NDArray[np.int64], v: FloatArray, nb: int) -> FloatArray:
    """(nb,) the median of ``v`` per bin ``b`` (NaN with under ``MIN_POINTS``): the plain
    version of ``fast.groups.bin_medians`` (the same to the bit), its oracle."""
    out = np.full(nb, np.nan)
    if len(b) == 0:
        return out
    order = np.lexsort((v, b))
    b, v = b[order], v[order]
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    ends = np.r_[starts[1:], len(b)]
    for s, e in zip(starts, ends, strict=True):
        if e - s >= MIN_POINTS:
            out[b[s]] = 0.5 * (v[s + (e - s - 1) // 2] + v[s + (e - s) // 2])
    return out


@dataclasses.dataclass(frozen=True)
class Corrected:
    """A registration with the scan's motion taken off (or left, where there was none)."""

    points_mm: FloatArray
    """The cloud, each B-scan moved back by its offset."""
    T_oct_sample: FloatArray
    res: IcpResult
    motion: ScanMotion | None
    """What was seen (None: too few B-scans read)."""
    offsets_um: FloatArray | None = None
    """The first reading's per-B-scan offsets (µm; None: too few B-scans read): what
    ``repeated`` compares."""


def corrected(
    reference: ReferenceModel,
    points_mm: FloatArray,
    *,
    T_oct_sample: FloatArray,
    res: IcpResult,
    dy_mm: float,
) -> Corrected:
    """The registration ``T_oct_sample`` (``res``) of ``points_mm`` with the scan's motion
    read against ``reference`` and, from ``MIN_RMS_UM`` up, taken off and registered again
    (``ROUNDS`` at most); a scan moved beyond a correction is left as it was, for a rescan."""
    first = read_motion(reference, points_mm, T_oct_sample=T_oct_sample, dy_mm=dy_mm)
    if first is None:
        return Corrected(points_mm, T_oct_sample, res, None)
    rescan = first.rms_um > RESCAN_RMS_UM or first.max_jump_um > RESCAN_JUMP_UM
    fix = (
        MIN_RMS_UM <= first.rms_um <= MAX_RMS_UM and first.explained >= MIN_EXPLAINED and not rescan
    )
    seen = ScanMotion(first.rms_um, first.max_jump_um, corrected=fix, rescan=rescan)
    if not fix:
        return Corrected(points_mm, T_oct_sample, res, seen, first.offsets_um)
    T, total, P = T_oct_sample, first, points_mm
    for round_ in range(ROUNDS):
        P = total.take_off(points_mm)
        T, res = refine_pose(reference, P, T_pca=T, T_previous=T)
        if round_ == ROUNDS - 1:
            break
        step = read_motion(reference, P, T_oct_sample=T, dy_mm=dy_mm)
        if step is None or step.rms_um < 0.1 * MIN_RMS_UM:
            break
        total = dataclasses.replace(total, offsets_um=total.offsets_um + step.offsets_um)
    return Corrected(P, T, res, seen, first.offsets_um)


def repeated(
    motion: ScanMotion, offsets_um: FloatArray | None, last: tuple[ScanMotion, FloatArray | None]
) -> bool:
    """Whether a scan's motion repeats the last scan's (both asked for a rescan, the sample not
    moved since): its per-B-scan offsets correlated by at least ``REPEAT_CORRELATION`` where
    both have them, else its rms and largest jump within ``REPEAT_SHARE`` of the last's (the
    surface's own reading: the reference's reads too few B-scans far from the goal). Motion
    never repeats itself; a still view's own shape, read as motion, does."""
    last_motion, last_um = last
    if offsets_um is not None and last_um is not None and len(offsets_um) == len(last_um):
        a, b = offsets_um - offsets_um.mean(), last_um - last_um.mean()
        norm = float(np.linalg.norm(a) * np.linalg.norm(b))
        return norm > 0.0 and float(a @ b) / norm >= REPEAT_CORRELATION
    return all(
        abs(x - y) <= REPEAT_SHARE * max(abs(y), 1e-9)
        for x, y in (
            (motion.rms_um, last_motion.rms_um),
            (motion.max_jump_um, last_motion.max_jump_um),
        )
    )


def reported(report: ArtefactReport | None, motion: ScanMotion | None) -> ArtefactReport | None:
    """``report`` (the volume's defences') with the motion read against the reference in
    place of the surface's own reading, which shape confounds; a rescan where either reading
    is beyond a correction, the surface's confirmed by this one's (a knock of 40 µm halfway
    through the fly's scan read 5.7 µm rms here, the shape the surface's reading took for a
    knock 0.4-0.8 µm)."""
    if report is None or motion is None:
        return report
    surface = report.motion
    knock = surface is not None and surface.rescan and motion.rms_um >= CONFIRM_RMS_UM
    if knock:
        motion = dataclasses.replace(motion, corrected=False, rescan=True)
    return dataclasses.replace(report, motion=motion)
