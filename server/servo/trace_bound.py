"""The bound of a run's end from its trace (issue 23, point 2): the last scans on the
reference's grid, each moved to the end by the steps commanded after it, handed to
``bound.end_bound`` with what each method's scatter cannot show (``UNSEEN_BIAS``, a held
roll's ``held_bias``) and how its per-scan variance is calibrated (``SCATTER_PRIOR``,
``REFERENCE_SHARE``). ``settle`` judges the verdicts on it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from server.estimation.artefacts import TABLE_STILL_UM, table_excess_um
from server.estimation.free_reading import FreeReading
from server.geometry.transforms import FloatArray
from server.servo.bound import EndBound, end_bound
from server.servo.records import IterationRecord

__all__ = [
    "AXIS_COVERAGE",
    "HELD_ROLL_BIAS_DEG",
    "MAX_SCANS",
    "MAX_STEP_TOLERANCES",
    "PCA_BIAS_PITCH_UM",
    "REFERENCE_SHARE",
    "SCATTER_PRIOR",
    "SHARED_DRAW",
    "TABLE_FLOOR",
    "TABLE_STILL_UM",
    "UNSEEN_BIAS",
    "held_bias",
    "records_bound",
    "table_floor",
]

#: The last scans the bound is made from, at most (the stall test's recent window).
MAX_SCANS = 10
#: A scan whose correction since (the steps after it) is beyond this many tolerances is left
#: out, and those before it: what it tells of the end is mostly how well the robot followed
#: (a 1° calibration error turns a 0.5 mm correction 9 µm off), not the estimate's floor.
MAX_STEP_TOLERANCES = 5.0
#: Per method, the error (mm, deg) that repeats from scan to scan, so that no scatter shows
#: it, added to the bound: measured against the simulator's truth at ``rig`` realism, the
#: largest excess of the true error over the bound without it. ``pca``: the paper's trials
#: with the paper's strategy, half preset: 45 µm (the flies, tests 4 and 7: 49 and 64 µm
#: off within ±38 and ±44 µm; 22.5 µm in the two runs before) and 0.52° (the ant's roll,
#: test 9 at the full preset: 0.936° off within ±0.42° without it, the fifth session; the
#: branch's roll about its long axis 0.41° before). The translation's is the rim one
#: session sees and the other not, about a lateral pitch: the fly and the branch exactly at
#: their reference pose read 33-41 µm off along their long axis at the half preset's 40 µm
#: pitch, 7-18 µm at the full's 20 (the paper's own PCA accuracy, 52 ± 30 µm and 0.41 ±
#: 0.16° per component, has the same size). ``pca+icp``: the paper's trials, fast strategy,
#: full preset: 2.0 µm (the branch: 3.6 µm off where its scans said 0.3 µm) and none in
#: rotation; 0.2 µm on the six built-in sets' others.
UNSEEN_BIAS: dict[str, tuple[float, float]] = {"pca": (0.045, 0.52), "pca+icp": (0.003, 0.01)}
#: ``pca``'s grows with the lateral pitch beyond the half preset's, where it was measured
#: (its rim error is about a pitch): the quarter grid's 80 µm, twice (the branch of TABLE II
#: test 3 there, 1.55° off within a bound of ±1.05° at the half's figure).
PCA_BIAS_PITCH_UM = 40.0
#: The roll axis fit's rms (``FreeDof.axis_rms_deg``) times this is its 95 % bound against
#: the truth (``held_bias``): on the domain run's 16 core references (seed 1, half grid) the
#: refined axis lay 0.02-0.32° off the mesh's, 0.2-3.1x its rms (one lying core 1.09°, 11x).
AXIS_COVERAGE = 3.0
#: An untold roll held at the reference's (a core's about its axis): the error of the rest
#: that repeats from scan to scan, no scatter shows and the whole covariance carried through
#: the hold (``_held_std``) does not hold, (deg) along the beam and, added by how far the
#: axis lies across it, across: measured on the domain run's cores (seed 1, half, fast, with
#: the whole covariance): the lying cores' true error beyond that bound by up to 0.042°
#: (about z: the half-seen side turns with the roll), the standing ones' by 0.005° (turned
#: 26-30°: holding about an axis 0.045° off the mesh's tilts the rest by ~0.02°).
HELD_ROLL_BIAS_DEG = (0.01, 0.04)


#: Per method, one scan's variance as k² times its estimator's own σ² and the degrees of
#: freedom that calibration is worth (``bound._pooled``: pooled with the series' own scatter;
#: none: the scatter alone, on its n − 1, which at the fast strategy's 2-5 scans on the
#: reference's grid gave a bound 4x the true error in median). ``pca+icp``: the scatter of
#: each run's estimates of its end over its σ² (``pose_std``, the residuals'): ~1 at
#: ``ideal`` (the branch at the quarter grid: 0.02° against 0.021°), 1.3-27 per sample and
#: axis at ``rig`` (two artefact soaks, 296 runs with a bound; vibration and the fly's pitch
#: show as a floor of 0.01-0.04° no σ counts, the branch's and the fly's ratio 4-6): k² = 6,
#: worth 4 degrees, the series' own scatter the rest. On the soaks' traces 288 of 296 held
#: (k² = 3 on 4 with a reference share of 0.4 held 292 but put the quiet branch of
#: tests/bench at ±0.06°, 3x its 0.02°; k² = 2 on 2 held 287 and left the soak's one FALSE
#: converged, an ant 0.157° off, at ±0.143°: now ±0.168°).
SCATTER_PRIOR: dict[str, tuple[float, float]] = {"pca+icp": (6.0, 4.0)}
#: Per method, the share of one scan's variance that the reference's own error adds to the
#: mean's, which no averaging removes. ``pca``: a PCA frame against the reference's (1: one
#: scan's whole). ``pca+icp``: 1/k², the reference's own σ² in the calibrated k²σ²: it is one
#: scan of the same kind, registered once, and every estimate of the job is taken against
#: that one draw, so that no scatter shows it and no number of scans averages it away. At 0,
#: the six built-in sets (half, fast) missed where the scans agreed: the branch's roll about
#: its long axis, the DoF with the largest σ, truly 0.093° (turned 3: bound 0.080°) and
#: 0.104° (offset 3: 0.106°) off where its scans said 0.003° and 0.023°; with it, 51 of 51
#: held on those traces (tests/servo/test_bound_reference.py).
REFERENCE_SHARE: dict[str, float] = {"pca": 1.0, "pca+icp": 1.0 / SCATTER_PRIOR["pca+icp"][0]}
#: Methods whose reference share is one draw every scan of the job shares (ICP registers every
#: scan on the one reference cloud): it widens the bound reported, but no verdict weighs it
#: (``EndBound.judged``): it is the same in every scan, so more scans at rest do not narrow
#: it, it cannot make a drift significant, and it says nothing of whether the series
#: settled. Weighed, it widened the paper strategy's 2 µm / 0.02° job, truly 0.2 µm / 0.008°
#: off, to ±0.07° beyond its 3x and a 0.4 µm drift then ended it failed
#: (tests/devices/test_pi_hexapod.py's closed loop). ``pca`` is not one: its frames move with
#: the pose, so its reference's frame error is no constant draw, and its verdicts (and
#: ``UNSEEN_BIAS``) were measured with that share weighed.
SHARED_DRAW: frozenset[str] = frozenset({"pca+icp"})
#: The table's motion a scan's plate showed (``IterationRecord.table_um``) beyond what a
#: still table reads (``TABLE_STILL_UM``) leaves each estimate off by this much per axis and
#: per µm (mm, deg), beyond its residuals' σ: the plate takes the axial motion off every
#: B-scan but not its part over the scan that no volume tells from a tilt, nor the lateral
#: motion it cannot see. Measured at ``rig`` realism, the fly on the half preset's windows
#: (fast, 10 Hz table vibration of 1, 3 and 5 µm rms): the plate read 0.33-1.0, 1.0-2.0 and
#: 1.35-1.85 µm, and each estimate lay 0.02-0.11°, 0.04-0.29° and 0.1-0.48° (0.5-1.8, 2.5-6.2
#: and 3-9.4 µm) off the truth where its σ said 0.005-0.05° (~0.3 µm): the prior's k²σ² on
#: its 4 degrees made a bound of 2-3 scans ±0.08° of a converged truly 0.21-0.26° off (an
#: outside tester's fly under 3 µm and 60 µm/min of creep, 4 FALSE of 30 at load 3-5).
#: Added to the prior's per-scan variance (``_with_table``), so that a scan that shows the
#: table moving needs as many scans to show the series settled; only a reading's excess over
#: a still table's (``artefacts.TABLE_STILL_UM``, in quadrature) counts. Since the plate
#: reads a swing beyond its levels whole (``plate_swing``: 3 and 5 µm now read 2.98 and
#: 4.97) the same scans lie 0.014-0.031° and 0.022-0.055° rms per axis off (static, full
#: half-grid scans), so the floor is kept, now well on the safe side at 10 Hz.
TABLE_FLOOR: tuple[float, float] = (0.0025, 0.12)


def _used(record: IterationRecord) -> bool:
    """An estimate the loop servoed by (accepted, matched, not bringing the sample in)."""
    return not (record.rejected or record.failed_scan or record.bringing_in)


def _on_grid(pattern: str | None, own: str) -> bool:
    """A scan on the reference's grid: its pattern or a window of it (``full@i0,j0``)."""
    return pattern is None or pattern.split("@")[0] == own


def records_bound(
    records: Sequence[IterationRecord],
    *,
    dt_s: float,
    own_pattern: str,
    tol: tuple[float, float] | None = None,
    free: FreeReading | None = None,
    method: str = "pca+icp",
    defined_deg: float = 0.0,
    defined_mm: float = 0.0,
    pitch_um: float | None = None,
    frame_deg2: FloatArray | None = None,
    rim_mm: float | None = None,
) -> EndBound | None:
    """The bound of a run's end from its trace: the last ``MAX_SCANS`` used scans on the
    reference's grid (back to the last coarse one), each moved to the end by the steps
    commanded after it (−twist·Δt·scale: the error's change). ``free``: the last estimate's
    DoF its reference's shape leaves undetermined: left out (``Observability.split``), as
    the tolerances leave them out. ``tol``: the tolerances (mm, deg), for
    ``MAX_STEP_TOLERANCES``. ``method``: the estimator's, for its ``UNSEEN_BIAS``.
    ``defined_deg``: how far the last estimate's own change reading says its rotation may
    sit from the rigid fit of all the material (``quality.rotation_defined_deg``), added
    to the rotation's bias; ``defined_mm``: the same for its translation (a deformed
    sample's, ``quality.translation_defined_mm``); ``pitch_um``: the reference grid's lateral
    pitch (``PCA_BIAS_PITCH_UM``); ``frame_deg2``: ``pca``'s frame error that repeats at one
    pose (``pca_frame.frame_repeat_deg2``); ``rim_mm``: ``pca``'s centroid error from the rim
    its sessions see differently, as a registration measured it at the end
    (``pca_rim.rim_error_mm``): the translation's bias where it exceeds the prior for it."""
    finals, moveds, stds, tables = _last_scans(
        records,
        dt_s=dt_s,
        own_pattern=own_pattern,
        tol=tol,
        free=free,
        prior=SCATTER_PRIOR.get(method),
    )
    if not finals:
        return None
    bias = _method_bias(method, pitch_um=pitch_um, rim_mm=rim_mm)
    held = (0.0, 0.0) if free is None else held_bias(free)
    all_std = len(stds) == len(finals)
    bound = end_bound(
        finals,
        moved=moveds,
        stds=stds if all_std else None,
        bias=(bias[0] + held[0], bias[1] + held[1]),
        defined=(defined_mm, defined_deg),
        reference_share=REFERENCE_SHARE.get(method, 1.0),
        shared_draw=method in SHARED_DRAW,
        prior=SCATTER_PRIOR.get(method) if all_std else None,
        repeat_deg2=frame_deg2,
        tol=tol,
    )
    if bound is None or not tables:
        return bound
    return dataclasses.replace(bound, table_um=max(tables))


def _last_scans(
    records: Sequence[IterationRecord],
    *,
    dt_s: float,
    own_pattern: str,
    tol: tuple[float, float] | None,
    free: FreeReading | None,
    prior: tuple[float, float] | None = None,
) -> tuple[list[FloatArray], list[FloatArray], list[FloatArray], list[float]]:
    """``records_bound``'s scans, oldest first: each used one's error moved to the end
    (without its free parts), the move, and its own std (where it has one, with the table's
    motion its plate showed: ``_with_table``), back to the last coarse scan, the approach's
    steps or ``MAX_SCANS``; and the table's motion their plates read (µm rms, those read)."""
    moved = np.zeros(6)
    finals: list[FloatArray] = []
    moveds: list[FloatArray] = []
    stds: list[FloatArray] = []
    tables: list[float] = []
    for r in reversed(records):
        if not _on_grid(r.pattern, own_pattern):
            break  # a coarse scan: before the verification began
        moved = moved - np.asarray(r.sample_twist, dtype=np.float64) * dt_s * r.step_scale
        if tol is not None and (
            float(np.linalg.norm(moved[:3])) > MAX_STEP_TOLERANCES * tol[0]
            or float(np.linalg.norm(moved[3:])) > MAX_STEP_TOLERANCES * tol[1]
        ):
            break  # the approach: the robot's following, not the floor
        if not _used(r):
            continue
        y = np.asarray(r.error, dtype=np.float64) + moved
        finals.append(y if free is None else free.observability.split(y)[0])
        moveds.append(moved.copy())
        if r.table_um is not None and math.isfinite(r.table_um):
            tables.append(float(r.table_um))
        if r.pose_std is not None:
            std = np.asarray(r.pose_std, dtype=np.float64)
            cov = None if r.pose_cov is None else np.asarray(r.pose_cov, dtype=np.float64)
            std = std if free is None else _held_std(free, y, std, cov)
            stds.append(_with_table(std, r.table_um, prior=prior))
        if len(finals) >= MAX_SCANS:
            break
    return finals[::-1], moveds[::-1], stds[::-1], tables


def table_floor(table_um: float | None) -> FloatArray:
    """(6,) the std per axis (mm x3, deg x3) the table's motion a scan's plate showed
    (``table_um``, rms µm; None: none read) leaves beyond its residuals' σ
    (``TABLE_FLOOR``): zero on a still table."""
    excess = table_excess_um(table_um)
    t, r = TABLE_FLOOR
    return np.array([t, t, t, r, r, r]) * excess


def _with_table(
    std: FloatArray, table_um: float | None, *, prior: tuple[float, float] | None
) -> FloatArray:
    """A scan's std with the table's motion its plate showed (``table_floor``) in quadrature:
    where the bound's prior scales σ² by k², the floor comes in as f²/k², so that the prior's
    per-scan variance is k²σ² + f² (the floor is measured against the truth, not a σ)."""
    f = table_floor(table_um)
    if not np.any(f > 0.0):
        return std
    k2 = 1.0 if prior is None else prior[0]
    return np.asarray(np.sqrt(std**2 + f**2 / k2), dtype=np.float64)


def _method_bias(
    method: str, *, pitch_um: float | None, rim_mm: float | None
) -> tuple[float, float]:
    """The method's error no scatter shows (mm, deg: ``UNSEEN_BIAS``), ``pca``'s grown with
    the grid's pitch and by the rim its sessions see differently."""
    bias = UNSEEN_BIAS.get(method, (0.0, 0.0))
    if method == "pca" and pitch_um is not None:
        k = max(1.0, pitch_um / PCA_BIAS_PITCH_UM)
        bias = (k * bias[0], k * bias[1])
    if method == "pca" and rim_mm is not None:  # plus the registration's own unseen error
        bias = (max(bias[0], rim_mm + UNSEEN_BIAS["pca+icp"][0]), bias[1])
    return bias


def held_bias(free: FreeReading) -> tuple[float, float]:
    """What holding or reading each free roll may tilt (deg) and shift (mm) the rest, beyond
    any scatter. A roll the fit tells (read, ±``FreeReading.widths``): about an axis δ off
    the truth's (its line d off), a reading ψ off turns the rest by 2 sin(ψ/2) δ and moves
    it by 2 sin(ψ/2) d; δ, d: the axis fit's own rms (``FreeDof.axis_rms_deg``,
    ``line_rms_mm``) times ``AXIS_COVERAGE``. An untold roll, held at the reference's:
    ``HELD_ROLL_BIAS_DEG``, by how far its axis lies across the beam (see there)."""
    mm = deg = 0.0
    told = free.resolved or (False,) * len(free.widths)
    R = free.observability.T_reference[:3, :3]
    for dof, width, fit in zip(free.observability.free, free.widths, told, strict=True):
        if not dof.rotation:
            continue
        if fit:
            chord = 2.0 * math.sin(math.radians(float(width)) / 2.0) * AXIS_COVERAGE
            deg += chord * dof.axis_rms_deg
            mm += chord * dof.line_rms_mm
            continue
        across = float(np.linalg.norm(np.cross(R @ dof.axis, [0.0, 0.0, 1.0])))
        along_deg, across_deg = HELD_ROLL_BIAS_DEG
        deg += along_deg + across_deg * min(across, 1.0)
    return mm, deg


def _held_std(
    free: FreeReading, y: FloatArray, std: FloatArray, cov: FloatArray | None = None
) -> FloatArray:
    """A scan's std (6,) without the DoF its reference leaves free, as the estimate is
    (``Observability.split``, linearised at ``y``): a core's roll, loosely held by its
    residuals, says nothing of the parts its shape tells. With the scan's whole covariance
    ``cov`` (6, 6), carried whole: the roll's variance lies along the free direction, which
    the split takes out (the axes' std alone spread it over the tilts beside it: a core's
    ±0.15-0.47° bound, truly 0.03-0.1° off)."""
    split = free.observability.split
    base = split(y)[0]
    columns = []
    for k in range(6):
        h = max(float(std[k]), 1e-6)
        step = np.zeros(6)
        step[k] = h
        columns.append((split(y + step)[0] - base) / h)
    jac = np.stack(columns, axis=1)
    if cov is not None and cov.shape == (6, 6) and np.all(np.isfinite(cov)):
        return np.asarray(np.sqrt(np.maximum(np.diag(jac @ cov @ jac.T), 0.0)), dtype=np.float64)
    return np.asarray(np.sqrt((jac**2) @ (std**2)), dtype=np.float64)
