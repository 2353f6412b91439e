"""A hand remedy on the DoF the reference's shape tells only (an outside tester's case: a
sphere put back 7° off read a correction beyond the hexapod's reach; the job asked a person
to "turn it 24° and re-seat it, tilted 28°", then again, and ended 89° off: its turn is
nothing the scan can measure).

An estimate's untold DoF (``free_reading.FreeReading``: rolls and slides whose fit has no
valley) are held at the reference's, one after the other, which leaves large readings mixed
into the rest (the sphere's two rolls, held, still left 28° of tilt). A person's turn and
shift are coarse (5°, 0.5 mm), so here the correction is taken, to first order, out of
the span of the untold DoF's motions (``told_error``): in the scaled space of the
information matrix, ``(δt mm, δω rad x length_mm)``, a roll about the axis ``a`` through
``p`` moving the sample's origin by ``p × a``: the rolls' turn is taken out whole, with the
shift it makes of the origin, then the slides' directions from what shift is left. Two
untold rolls whose axis lines meet make every turn about that point untold (the group two
rotations about a point generate is all of them: a sphere's), so the third is added. What
is left is what a hand can be asked for; where it asks nothing, or fits the robot's reach,
the untold part alone was what crossed the limits, and no hand remedy is given
(``untold_reach_words``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from server.estimation.free_reading import FreeReading
from server.geometry.transforms import FloatArray

__all__ = ["MEET_SHARE", "told_error", "told_feature", "untold_directions", "untold_reach_words"]

#: Two roll axis lines meet where they pass within this share of the cloud's RMS radius.
MEET_SHARE = 0.25


def _roll_direction(axis: FloatArray, point: FloatArray, length_mm: float) -> FloatArray:
    """A roll about ``axis`` through ``point`` (oct frame, from the sample's origin), scaled."""
    return np.concatenate([np.cross(point, axis), length_mm * axis])


def untold_directions(free: FreeReading) -> FloatArray:
    """(k, 6) the untold DoF's motions in the scaled space, oct frame (see the module)."""
    obs = free.observability
    R = obs.T_reference[:3, :3]
    told = free.resolved or (False,) * len(obs.free)
    rows: list[FloatArray] = []
    rolls: list[tuple[FloatArray, FloatArray]] = []
    for dof, fit in zip(obs.free, told, strict=True):
        if fit:  # its fit tells it: a hand may be asked for it
            continue
        axis = R @ np.asarray(dof.axis, dtype=np.float64)
        if dof.rotation:
            point = R @ np.asarray(dof.point_mm, dtype=np.float64)
            rows.append(_roll_direction(axis, point, obs.length_mm))
            rolls.append((axis, point))
        else:
            rows.append(np.concatenate([axis, np.zeros(3)]))
    if len(rolls) >= 2:
        third = _third_roll(rolls[0], rolls[1], length_mm=obs.length_mm)
        if third is not None:
            rows.append(third)
    return np.array(rows).reshape(-1, 6)


def _third_roll(
    first: tuple[FloatArray, FloatArray],
    second: tuple[FloatArray, FloatArray],
    *,
    length_mm: float,
) -> FloatArray | None:
    """The roll about ``a1 × a2`` through where the two axis lines meet; None where they are
    parallel or pass by each other (``MEET_SHARE``)."""
    (a1, p1), (a2, p2) = first, second
    n = np.cross(a1, a2)
    sin = float(np.linalg.norm(n))
    if sin < 0.2:
        return None
    n = n / sin
    if abs(float(n @ (p2 - p1))) > MEET_SHARE * length_mm:
        return None
    # The closest point of line 1 to line 2: p1 + s a1 with (p1 + s a1 - p2) ⟂ a2 × n.
    m2 = np.cross(a2, n)
    s = float((p2 - p1) @ m2) / float(a1 @ m2)
    return _roll_direction(n, p1 + s * a1, length_mm)


def _project(x: FloatArray, free: FreeReading | None) -> FloatArray:
    """Rolls first: the turn about their axes removed whole (least squares on the rotation
    block), with the shift those rolls make of the origin; then the slides' directions out
    of what shift is left. A hand is never asked to turn about an untold axis."""
    if free is None:
        return x.copy()
    D = untold_directions(free)
    rolls = D[np.linalg.norm(D[:, 3:], axis=1) > 0.0]
    slides = D[np.linalg.norm(D[:, 3:], axis=1) == 0.0]
    out = x.copy()
    if len(rolls):
        c, *_ = np.linalg.lstsq(rolls[:, 3:].T, out[3:], rcond=None)
        out = out - rolls.T @ c
    if len(slides):
        Q, _ = np.linalg.qr(slides[:, :3].T)
        out[:3] = out[:3] - Q @ (Q.T @ out[:3])
    return out


def told_error(error: npt.ArrayLike, free: FreeReading | None) -> FloatArray:
    """A correction (reference − current, mm x3, θu deg x3, oct frame) without its untold
    part (see the module)."""
    e = np.asarray(error, dtype=np.float64)
    L = 1.0 if free is None else free.observability.length_mm
    x = _project(np.concatenate([e[:3], np.deg2rad(e[3:]) * L]), free)
    return np.concatenate([x[:3], np.rad2deg(x[3:] / L)])


def told_feature(e: npt.ArrayLike, free: FreeReading | None) -> FloatArray:
    """The law's feature error (mm x3, rad x3) without its untold part."""
    f = np.asarray(e, dtype=np.float64)
    L = 1.0 if free is None else free.observability.length_mm
    x = _project(np.concatenate([f[:3], f[3:] * L]), free)
    return np.concatenate([x[:3], x[3:] / L])


def untold_reach_words(free: FreeReading, *, turn_deg: float, shift_mm: float) -> str:
    """Why a correction beyond the robot's reach gets no hand remedy: what crosses the limits
    is the part its shape does not tell. No limit's own words (a console reads those as
    "home the robot")."""
    return (
        f"the first scan reads the sample {turn_deg:.0f}° and {shift_mm:.1f} mm off its "
        "reference, beyond the robot's reach, but only through what its shape does not tell "
        f"({free.words()}); what it does tell is within reach. No turn or shift a person "
        "could make by this reading would help, and the robot cannot steer by it: give the "
        "sample a mark that tells its turn and take a new reference"
    )
