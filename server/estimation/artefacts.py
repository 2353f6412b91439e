"""What a C-scan showed besides the sample (issue 21, points 2 and 4): the report the
pipeline's defences (``defences``) attach to each estimate, and its words for a person.

A report says what was found and what was done about it: fixed lines subtracted, the
zero-delay region masked, a flat interface spanning the field (a coverslip, a liquid surface
over the sample, a glass dish under it) looked beneath and its refraction corrected, the
mirror image of a sample above zero delay rejected, the sample's motion during the scan
measured and corrected per B-scan, or a rescan asked for.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

__all__ = [
    "TABLE_MOVING_UM",
    "TABLE_STILL_UM",
    "UNBLANK_TILT_DEG",
    "ArtefactReport",
    "Interface",
    "InterfaceKind",
    "ScanMotion",
    "table_excess_um",
    "table_moving",
    "unblank_words",
]

InterfaceKind = Literal["coverslip", "liquid", "dish"]

#: A still table's plate reads up to this (µm rms: 0.1-0.37 at the rig's default 0.3 µm of
#: vibration; the reading's own noise ~0.05-0.1).
TABLE_STILL_UM = 0.5
#: A plate reading from this up is said (µm rms): twice a still table's, where what the
#: motion leaves (``trace_bound.TABLE_FLOOR``) reaches the fast strategy's 0.05°.
TABLE_MOVING_UM = 1.0


def table_excess_um(table_um: float | None) -> float:
    """The table's motion a plate read (rms µm; None: none read) beyond a still table's, in
    quadrature: what a scan carries of it (0 on a still table)."""
    if table_um is None or not math.isfinite(table_um):
        return 0.0
    return math.sqrt(max(table_um**2 - TABLE_STILL_UM**2, 0.0))


def table_moving(table_um: float | None) -> bool:
    """A plate reading that says the table moved (``TABLE_MOVING_UM``)."""
    return table_um is not None and table_um >= TABLE_MOVING_UM


@dataclasses.dataclass(frozen=True)
class Interface:
    """A flat interface spanning the field."""

    kind: InterfaceKind
    """``coverslip``: two parallel faces over the sample (a glass plate); ``liquid``: one face
    over it (the sample immersed); ``dish``: a glass floor under it."""
    depth_mm: float
    """Its (first) face's depth at the field's centre, as seen (mm from the top of the range)."""
    tilt_deg: float
    """Its tilt from the scanner's lateral plane."""
    share: float
    """The share of the grid's A-scans whose first return lay on it."""
    refractive_index: float | None = None
    """The group index assumed beneath it (1.52 glass, 1.33 water; None: a floor)."""
    thickness_mm: float | None = None
    """A coverslip's glass (geometric: its faces' optical distance over the index)."""
    corrected: bool = False
    """The depths beneath it were corrected for its refraction."""
    normal: tuple[float, float, float] | None = None
    """Its face's unit normal in the oct frame as seen (None: not said), to the scanner's side."""
    saturated: float = 0.0
    """The share of its A-scans whose face clipped the camera (its reflection facing the beam)."""
    blanked: float = 0.0
    """The share of its A-scans with nothing found beneath it: a saturated face's streak
    covers what lies beneath (the ant under a level coverslip: its surface 0.3 dB over the
    streak's median, 10 dB under its 99th percentile; 26 dB over the floor without it)."""

    @property
    def blanks(self) -> bool:
        """Its reflection saturates the camera and blanks most of the A-scans beneath it."""
        return self.saturated >= 0.5 and self.blanked >= 0.5


@dataclasses.dataclass(frozen=True)
class ScanMotion:
    """The sample's axial motion during the C-scan, from B-scan to B-scan."""

    rms_um: float
    """The per-B-scan offsets' rms, beyond what the surface's shape explains."""
    max_jump_um: float
    """The largest offset change between two consecutive B-scans."""
    corrected: bool
    """Each B-scan's points were moved back by its offset."""
    rescan: bool
    """Too much to correct: the volume should be taken again."""


@dataclasses.dataclass(frozen=True)
class ArtefactReport:
    """What a C-scan showed besides the sample, and what the pipeline did about it."""

    lines: tuple[tuple[float, float], ...] = ()
    """Fixed lines subtracted: (depth mm, dB over the floor)."""
    masked_um: float = 0.0
    """The zero-delay region masked off at the top of the range (µm)."""
    interfaces: tuple[Interface, ...] = ()
    """Flat interfaces spanning the field, top first."""
    mirror_share: float = 0.0
    """The share of the grid's A-scans rejected as the mirror image of structure above zero
    delay (the sample too high: it reaches above the top of the range)."""
    motion: ScanMotion | None = None
    """The motion during the scan (None: not measured, too few B-scans with a surface)."""
    table_um: float | None = None
    """The table's axial motion over the scan read off the plate, per B-scan beyond the
    plate's plane (rms, µm; ``plate_motion``), taken off already: what it leaves is its
    part no volume tells from a tilt, and the lateral motion the plate cannot see, each as
    large as it (``trace_bound.TABLE_FLOOR``). None: no plate read."""

    @property
    def rescan(self) -> bool:
        """The volume should be taken again (motion beyond correction)."""
        return self.motion is not None and self.motion.rescan

    @property
    def found(self) -> bool:
        """Anything beyond the always-on mask."""
        return bool(
            self.lines
            or self.interfaces
            or self.mirror_share > 0
            or self.motion_seen
            or self.table_moving
        )

    @property
    def table_moving(self) -> bool:
        """The plate read the table moving well beyond a still one (``TABLE_MOVING_UM``)."""
        return table_moving(self.table_um)

    @property
    def motion_seen(self) -> bool:
        return self.motion is not None and (self.motion.corrected or self.motion.rescan)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (the trace's, the demo's)."""
        return dataclasses.asdict(self)

    def words(self) -> str | None:
        """What was seen, each with a remedy (None: nothing but the mask)."""
        parts = [_interface_words(i) + _near_top_words(i) for i in self.interfaces]
        if self.lines:
            where = ", ".join(f"{d:.2f} mm (+{db:.0f} dB)" for d, db in self.lines)
            parts.append(
                f"a fixed line in every A-scan at {where} (the scanner's DC or autocorrelation "
                "line, fixed-pattern noise), subtracted. Remedy: take the scanner's background "
                "(reference) spectrum again so that the system removes it"
            )
        if self.mirror_share > 0:
            parts.append(
                f"the mirror image of structure above zero delay in {100 * self.mirror_share:.0f}"
                " % of the field (the sample reaches above the top of the depth range and folds "
                "back), rejected. Remedy: lower the sample, or move the reference arm, so that "
                "the whole sample lies within the range"
            )
        m = self.motion
        if m is not None and (m.corrected or m.rescan):
            what = "too much to correct: scan again" if m.rescan else "corrected per B-scan"
            parts.append(
                f"the sample moved during the scan (surface jumps of up to {m.max_jump_um:.1f} "
                f"µm between B-scans, {m.rms_um:.1f} µm rms), {what}. Remedy: check the table's "
                "isolation from vibration, let the hexapod settle longer after a move, and "
                "secure the sample on its mount"
            )
        if self.table_moving:
            parts.append(_table_words(self.table_um, remedy=not (m and (m.corrected or m.rescan))))
        return "; ".join(parts) if parts else None


def _table_words(table_um: float | None, *, remedy: bool) -> str:
    """The table's motion the plate read, for a person (``remedy``: with its own; else the
    scan's motion words say it)."""
    said = (
        f"the table moving along the beam during the scan (the platform read {table_um:.1f} "
        f"µm rms between B-scans, a still table under {TABLE_STILL_UM:g} µm), taken off each "
        "B-scan; what the platform cannot show (the motion sideways, and its part over the "
        "whole scan, which looks like a tilt) is left in each estimate"
    )
    if not remedy:
        return said
    return (
        f"{said}. Remedy: check the table's isolation from vibration (its air supply or "
        "damping, nothing resting against it, no pump, fan or centrifuge on it), then start "
        "again"
    )


#: A face facing the beam saturates the camera and blanks the A-scans beneath it.
_TILT = (
    "where its reflection blanks the A-scans beneath it (a face within ~2° of facing the "
    "beam saturates the camera), tilt it by 3° or more"
)


#: The tilt against the beam that takes a face's reflection off the fibre and still shows
#: it: coupled back as exp(-(2θ/2.2°)²) (``RigRealism``), a glass face clips the camera
#: within ~1.3° and fades into its diffuse return beyond ~3.5° (then its refraction goes
#: uncorrected); 2.5° takes 23 dB off it.
UNBLANK_TILT_DEG = 2.5


def unblank_words(kind: Literal["coverslip", "liquid"], *, tilt_deg: float) -> str:
    """What takes a blanking face's reflection off the fibre, for a person (a remedy)."""
    by = f"{tilt_deg - 0.5:.0f}-{tilt_deg + 0.5:.0f}°"  # 2.5: "2-3°"
    if kind == "coverslip":
        # 22 mm, a common coverslip's side: tan(2.5°) x 22 mm = 1.0 mm under one edge.
        shim_mm = 22.0 * math.tan(math.radians(tilt_deg))
        return (
            f"tilt the coverslip by {by} against the beam (a shim of about {shim_mm:.1f} mm "
            "under one edge of a 22 mm coverslip: its reflection then misses the fibre and its "
            "faces still show) or lift it off"
        )
    return (
        f"tilt the liquid's surface by {by} against the beam: a liquid stays level whatever "
        "holds it, so tilt the rig it stands on (the scan head and the hexapod together, a "
        "shim under one side: the hand-eye calibration holds), or lay a coverslip on the "
        "liquid tilted so"
    )


#: A cover's face this near the top of the depth range (mm) is misread: a coverslip resting
#: on a sample 2.6-2.8 mm tall over a platform 3 mm deep has its top face at 0.0-0.2 mm, its
#: faces folding about zero delay or merging with the sample's top (the soak's: taken for a
#: liquid's one face, the scan matching nothing).
NEAR_TOP_MM = 0.35


def _near_top_words(i: Interface) -> str:
    """What a cover's face near the top of the range adds to its words ("" where none)."""
    if i.kind not in ("coverslip", "liquid") or i.depth_mm >= NEAR_TOP_MM:
        return ""
    return (
        f". It lies within {NEAR_TOP_MM:.2f} mm of the top of the depth range, where a glass's "
        "faces fold about zero delay or merge with the sample it rests on, and what it is may "
        "be misread (a coverslip taken for a liquid's surface). Remedy first: lower the sample "
        "(or move the reference arm) so that the cover lies at least "
        f"{NEAR_TOP_MM:.2f} mm within the range, or lift a coverslip off a sample this tall"
    )


def _interface_words(i: Interface) -> str:
    tilt = f", tilted by {i.tilt_deg:.1f}°" if i.tilt_deg >= 0.1 else ""
    at = f"a bright plane spanning the field at {i.depth_mm:.2f} mm depth{tilt}"
    if i.blanks and i.kind in ("coverslip", "liquid"):
        what = "a coverslip or glass lid" if i.kind == "coverslip" else "a liquid surface"
        cover: Literal["coverslip", "liquid"] = "coverslip" if i.kind == "coverslip" else "liquid"
        return (
            f"{at}: {what} over the sample whose reflection saturates the camera (in "
            f"{100 * i.saturated:.0f} % of its A-scans) and blanks what lies beneath it "
            f"(nothing found beneath in {100 * i.blanked:.0f} %): a face within ~2° of facing "
            "the beam clips the spectrum, and its streak buries the sample's surface on any "
            f"SD-OCT. Remedy: {unblank_words(cover, tilt_deg=UNBLANK_TILT_DEG)}, and keep it "
            "so for the reference and every follow-up"
        )
    if i.kind == "coverslip":
        thick = "" if i.thickness_mm is None else f", {1000 * i.thickness_mm:.0f} µm of glass"
        fixed = "its refraction corrected" if i.corrected else "its refraction not corrected"
        return (
            f"{at} and a second one beneath it: a coverslip or glass lid over the sample"
            f"{thick} (n {i.refractive_index}), looked beneath, {fixed}. Remedy: remove it for "
            "the best accuracy, or keep it in place for the reference and every follow-up; "
            f"{_TILT}"
        )
    if i.kind == "liquid":
        fixed = "its refraction corrected" if i.corrected else "its refraction not corrected"
        return (
            f"{at} over the sample: a liquid surface (the sample immersed, n "
            f"{i.refractive_index} assumed), looked beneath, {fixed}. Remedy: keep the liquid's "
            "level the same for the reference and every follow-up, or take the sample out of "
            f"it; {_TILT}"
        )
    if i.share == 0.0:  # too weak for any A-scan's threshold: seen in their mean
        return (
            f"a faint plane at {i.depth_mm:.2f} mm depth over the platform, in the mean A-scan "
            "only: a glass dish's bottom (or a slide) under the sample, through which the "
            "platform reads deeper. Remedy: none needed; keep the dish for the reference and "
            "every follow-up"
        )
    return (
        f"{at} under the sample: a glass dish's bottom (or a slide), taken as the platform "
        "the sample rests on. Remedy: none needed; keep the dish for the reference and every "
        "follow-up"
    )
