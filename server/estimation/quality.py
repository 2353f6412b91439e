"""How far a pose estimate can be trusted (``PoseQuality``) and what a verdict on a changed
sample must say (``change_words``), in a module of their own: the estimator fills them in,
the match check (``verify``) and the loop read them."""

from __future__ import annotations

import dataclasses

from server.geometry.transforms import FloatArray

#: Below this share of the reference surface matched, the sample counts as changed.
CHANGED_MIN_MATCHED = 0.9
#: Beyond this |size change| (%), the sample counts as changed.
CHANGED_MAX_SCALE_PCT = 1.0
#: Beyond this |surface offset| (µm: a layer lost or gained), the sample counts as changed
#: (an unchanged one reads within ±0.5 µm across sessions at ``rig`` realism).
CHANGED_MAX_OFFSET_UM = 5.0
#: ... and beyond this many of its standard errors (``offset_changed``): a standing core's
#: offset is told mostly by its steep walls and read 5.8 µm ± 3.0 on an unchanged put-back
#: (issue 24; the domain's cores, seed 1), where the fly eroded 10 µm (``--trials changed``,
#: test 11, half) reads 17.7 µm ± 1.5.
CHANGED_OFFSET_SIGMAS = 3.0
#: How far (deg per % of anisotropy: the spread of the per-axis size changes) the rigid fit
#: of ALL a sample's material (the truth) may turn away from what the view reads, where its
#: size changed unevenly (issue 24, point 3). An uneven change turns the best rigid fit of a
#: body whose material is not symmetric about the change's axes, by an amount set by the
#: whole body, underside included, which no view from above shows. Measured on the
#: simulator's samples (the whole mesh's rigid fit, ``changes.apply_changes``' T_fit): whole,
#: the fly 3 % shorter turns 0.063°, the ant 3 % narrower 0.065° (0.021-0.023°/%), the
#: square slab 3 % shorter 0.001°; cut, the fly cut 20 %, shrunk 3 % and flattened 5 %
#: turns 0.26° for 4.5 % (0.059°/%; the rigid fit of its visible material alone turns
#: 0.05°, so no view-based fit finds it), the slabs cut and flattened 0.001-0.007°. With a
#: margin: (a whole sample, a cut one).
ANISOTROPY_TURN_DEG_PER_PCT: tuple[float, float] = (0.03, 0.07)
#: Under this share of the reference surface matched, an uneven change is taken as on a cut
#: sample (``ANISOTROPY_TURN_DEG_PER_PCT``): the fly cut 20 % off +x matches 0.91-0.95 of its
#: reference (changed 7: 0.945; combined 2: 0.909), a whole sample 1.0 unless eroded too
#: (combined 3, the fly 3 % shorter and eroded: 0.895, taken as cut: the safe side).
CUT_MAX_MATCHED = 0.95
#: Beyond this smooth residual (µm rms, ``deformation.correlated_residual_um``), the sample
#: counts as deformed (issue 23): its surface moved against itself, which no rigid fit, size
#: or layer takes out. Measured at ``rig`` realism, half preset, each changed trial's sample
#: put at its reference pose: deformed 10 µm rms over 1 mm, the branch 4.4, the fly 2.3;
#: cut 0.0-0.3, shrunk or scaled 0.2, eroded 10 µm 1.0; unchanged (paper's) 0.0-0.2.
DEFORMED_MIN_UM = 1.5
#: How far (deg, mm) the rigid fit of ALL a deformed sample's material (the truth) may lie
#: from the rigid fit of what the view sees: no rigid pose puts its material back, and how
#: its unseen part moved no view from above tells. Measured (the changed set, half, fast:
#: the pipeline's end against the truth) on the fly deformed 10 µm rms: 0.72° and 6 µm;
#: the branch: 0.26-0.34° and up to 38 µm. With a margin.
DEFORMED_UNDEFINED: tuple[float, float] = (0.05, 0.9)


@dataclasses.dataclass(frozen=True)
class PoseQuality:
    """How far a pose estimate can be trusted."""

    n_points: int
    """Points in the segmented cloud."""
    eigenvalues_mm2: FloatArray
    """(3,) covariance eigenvalues, decreasing (NaN when there are too few points)."""
    eigen_ratios: FloatArray
    """(λ1/λ2, λ2/λ3)."""
    degenerate: bool
    """A near tie of eigenvalues: two PCA axes are unobservable (or too few points)."""
    touches_fov_border: bool
    """The cloud is cut off by the field of view (lateral border or top of the depth range):
    the centroid is biased, the loop must not trust it."""
    icp_fitness: float | None
    """Share of the current cloud matched in the reference (None for ``method="pca"``)."""
    icp_rmse_mm: float | None
    """RMS distance of the ICP matches."""
    overlap_fraction: float | None = None
    """Share of the current cloud kept by the scale fit's trimming (None for ``pca``)."""
    scale_change_pct: float | None = None
    """The sample's size against the reference's, % (negative: shrunk; None for ``pca``)."""
    scale_change_axes_pct: tuple[float, float, float] | None = None
    """Its size change per axis of the reference's sample frame (e1, e2, e3), % (None: not
    measured per axis)."""
    scale_held: str | None = None
    """Which axes' change the view cannot tell, in words (None: all told, or none measured)."""
    surface_offset_um: float | None = None
    """How far its surface lies beneath the reference's along the normals, µm (> 0: a layer
    lost, say eroded or dried; None for ``pca`` or where the view cannot tell it)."""
    surface_offset_std_um: float | None = None
    """Its standard error, µm (None: not estimated)."""
    matched_reference_fraction: float | None = None
    """Share of the reference surface found again after the fit (None for ``pca``)."""
    changed: bool = False
    """The sample looks changed since its reference: less than ``CHANGED_MIN_MATCHED`` of the
    reference surface matched, a size change beyond ``CHANGED_MAX_SCALE_PCT`` or a surface
    offset beyond ``CHANGED_MAX_OFFSET_UM`` and its noise (``offset_changed``; always
    False for ``pca``, which cannot tell). Meaningful once the sample is back in place: early
    in a trial the view itself still differs from the reference's. What the verdict, its
    words and its vouching weigh."""
    fits_change: bool = False
    """The fit moves the pose by change terms read beyond their sizes (as ``changed``, but an
    offset beyond ``CHANGED_MAX_OFFSET_UM`` whatever its noise): their scatter rides on the
    estimate, so the fast plan damps its steps (``FastParams.changed_step_fraction``). Apart
    from ``changed`` since an offset within its noise is no change claimed: the words and the
    steps had shared one flag, and clearing it changed other jobs' trajectories."""
    match_share: float | None = None
    """Share of the cloud on the reference's surface once mapped by this estimate into the
    reference's frame (``verify``: the same check for both methods; None without a reference
    model to check against)."""
    reference_coverage: float | None = None
    """Share of the reference's surface that the cloud so mapped sees again."""
    matched: bool = True
    """False: the cloud matched nothing of the reference (``match_share`` or ICP's fitness
    under ``VerifyParams.min_share``); ``T_oct_sample`` is then NaN: no pose, a failed scan
    (never the pose an ICP that matched nothing started from, say the reference's)."""
    pose_std: FloatArray | None = None
    """(6,) the estimate's std per axis: translation (mm x3) and rotation (θu, deg x3) in the
    ``oct`` frame, from the registration's information matrix and residuals
    (``uncertainty``; ``pca+icp`` only, None for ``pca`` and without a reference)."""
    pose_cov: FloatArray | None = None
    """(6, 6) its whole covariance in the same units and frame (``pose_std``² its diagonal)."""
    deformation_um: float | None = None
    """The smooth part of the fit's residual map, µm rms: beyond ``DEFORMED_MIN_UM`` the
    sample deformed (``pca+icp`` only; None: not read)."""
    site_tre_estimate_um: float | None = None
    """With a marked site (``site``): the estimate's predicted rms error at the site's
    reference points, µm, its pose covariance carried to them (``pca+icp`` only)."""
    platform_offset_um: float | None = None
    """How much deeper the platform lay than the robot's pose predicts, at the field's
    centre, µm (``platform_shift``; None: the platform not found, or a glass floor)."""
    platform_shift_um: float | None = None
    """That offset against the reference's, µm: > ``UNSEEN_LAYER_UM``, an optical layer
    over the platform (and the sample) that the reference did not have (None: unknown)."""
    unseen_layer_um: float | None = None
    """The delay of an unseen coverslip taken off the pose and the cloud along the beam, µm:
    the glass seen earlier at its angle now, which the platform's shift agrees with
    (``unseen_layer``; None: none)."""


def offset_changed(offset_um: float | None, std_um: float | None) -> bool:
    """Whether a surface offset reads as a layer lost or gained: beyond
    ``CHANGED_MAX_OFFSET_UM`` and, where its standard error is known, beyond
    ``CHANGED_OFFSET_SIGMAS`` of it (an offset within its own noise is not claimed)."""
    if offset_um is None or abs(offset_um) <= CHANGED_MAX_OFFSET_UM:
        return False
    return std_um is None or abs(offset_um) > CHANGED_OFFSET_SIGMAS * std_um


def anisotropy_pct(quality: PoseQuality) -> float:
    """The spread of the per-axis size changes the fit read, % (0: none read per axis)."""
    axes = quality.scale_change_axes_pct
    return 0.0 if axes is None else float(max(axes) - min(axes))


def deformed(quality: PoseQuality) -> bool:
    """Whether the fit's residual map says the sample deformed (``DEFORMED_MIN_UM``)."""
    d = quality.deformation_um
    return d is not None and d > DEFORMED_MIN_UM


def rotation_defined_deg(quality: PoseQuality) -> float:
    """To how many degrees the estimate's rotation defines the rigid fit of all the sample's
    material: where its size reads uneven (``ANISOTROPY_TURN_DEG_PER_PCT``) or it deformed
    (``DEFORMED_UNDEFINED``); 0: an even or no size change, whose rigid fit no unseen part
    turns."""
    turn = DEFORMED_UNDEFINED[1] if deformed(quality) else 0.0
    spread = anisotropy_pct(quality)
    if not quality.changed or spread <= CHANGED_MAX_SCALE_PCT:
        return turn
    m = quality.matched_reference_fraction
    cut = m is not None and m < CUT_MAX_MATCHED
    return max(turn, ANISOTROPY_TURN_DEG_PER_PCT[1 if cut else 0] * spread)


def translation_defined_mm(quality: PoseQuality) -> float:
    """To how many mm the estimate's translation defines the rigid fit of all the sample's
    material (``DEFORMED_UNDEFINED``: a deformed sample's; 0 otherwise)."""
    return DEFORMED_UNDEFINED[0] if deformed(quality) else 0.0


def deformed_words(quality: PoseQuality) -> str | None:
    """What a deformed sample's verdict must say (None: not deformed)."""
    if not deformed(quality) or quality.deformation_um is None:
        return None
    t_um, r_deg = 1000.0 * DEFORMED_UNDEFINED[0], DEFORMED_UNDEFINED[1]
    return (
        f"its surface deformed ({quality.deformation_um:.1f} µm rms that no rigid fit takes "
        f"out): no rigid pose puts all its material back, so it is defined only to "
        f"±{t_um:.0f} µm and ±{r_deg:.1f}°; mark a site to be judged where it matters"
    )


def turn_words(quality: PoseQuality) -> str | None:
    """Which part of an uneven size change the view cannot tell, in words (None: none)."""
    turn = rotation_defined_deg(quality)
    if turn <= 0.0:
        return None
    return (
        f"its size changed unevenly ({anisotropy_pct(quality):.1f} % between its axes): how "
        f"all its material turned with it is defined only to ±{turn:.2f}°, since the rigid fit "
        "of the whole sample turns with its unseen underside, which no view from above tells"
    )


def change_words(quality: PoseQuality) -> str | None:
    """What a verdict on a sample flagged ``changed`` must say beside it (None when not
    flagged): a changed sample's rigid pose is defined less well than an unchanged one's.
    Measured at ``rig`` realism (``octservo demo --trials changed``, fast, pca+icp, half and
    full presets): a cut, shrunk, scaled or eroded sample ended up to 15 µm and 0.2° from the
    best rigid fit of its material, a sample deformed by 10 µm rms up to 0.7° (the best rigid
    fits of all its material and of what the OCT sees of it already differ by 0.26°), so a
    verdict within a tighter tolerance does not place its material as well as it says."""
    if not quality.changed:
        return None
    what = []
    scale, axes = quality.scale_change_pct, quality.scale_change_axes_pct
    if axes is not None and max(axes) - min(axes) > CHANGED_MAX_SCALE_PCT:
        what.append(
            "its size reads {:+.1f} % along its length, {:+.1f} % across, {:+.1f} % in "
            "thickness".format(*axes)
        )
    elif scale is not None and abs(scale) > CHANGED_MAX_SCALE_PCT:
        what.append(f"its size reads {scale:+.1f} %")
    if quality.scale_held is not None:  # what the view cannot tell, said even where the
        what.append(quality.scale_held)  # size it tells reads unchanged (a cut slab's)
    offset = quality.surface_offset_um
    if offset is not None and offset_changed(offset, quality.surface_offset_std_um):
        where = "beneath" if offset > 0 else "above"
        what.append(f"its surface lies {abs(offset):.0f} µm {where} the reference's")
    m = quality.matched_reference_fraction
    if m is not None and m < CHANGED_MIN_MATCHED:
        what.append(f"{100.0 * (1.0 - m):.0f} % of the reference's surface is not found again")
    if (turn := turn_words(quality)) is not None and not deformed(quality):
        what.append(turn)
    if (bent := deformed_words(quality)) is not None:
        what.append(bent)
    return (
        f"the sample changed since its reference ({' and '.join(what) or 'it differs'}): its "
        "rigid pose is defined to no better than ~20 µm and ~0.2° (a deformed sample's to "
        "~0.7°: no rigid pose puts all its material back), whatever the tolerance; compare "
        "the volumes with that in mind"
    )
