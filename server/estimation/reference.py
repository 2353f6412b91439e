"""The reference model a repositioning registers on, from the reference biopsy's volume or
its stored cloud (SPEC §2.5): the points ICP fits, the core cloud PCA frames are taken of,
and s*, the reference pose."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import Volume
from server.estimation.icp import IcpParams, ReferenceModel
from server.estimation.pipeline import PlaneHint, segment_volume
from server.estimation.segmentation import SegmentationParams
from server.geometry.pca import pca_frame

__all__ = ["make_reference"]


def make_reference(
    volume_or_points: Volume | npt.ArrayLike,
    *,
    params: SegmentationParams,
    platform_plane_hint: PlaneHint | None = None,
    T_oct_sample: npt.ArrayLike | None = None,
    icp_params: IcpParams | None = None,
    platform_offset_um: float | None = None,
) -> ReferenceModel:
    """The reference model from the reference biopsy: its volume (segmented with ``params``)
    or its already segmented (n, 3) cloud. ``T_oct_sample``: the stored reference pose, if
    any (default: the cloud's PCA frame); the loop's s* must be this same frame.
    ``platform_offset_um``: a stored cloud's platform offset (``platform_shift``; a volume's
    is measured here)."""
    core = None
    if isinstance(volume_or_points, Volume):
        seg, _, _, platform_offset_um = segment_volume(
            volume_or_points, params, platform_plane_hint
        )
        points = seg.points_mm if seg.detail_points_mm is None else seg.detail_points_mm
        core = seg.points_mm
        if T_oct_sample is None and len(seg.points_mm) >= 4:  # s*: PCA of the opened cloud
            T_oct_sample = pca_frame(seg.points_mm).T_oct_sample
    else:
        points = np.asarray(volume_or_points, dtype=np.float64)
    return ReferenceModel(
        points,
        T_oct_sample=T_oct_sample,
        params=icp_params,
        core_points_mm=core,
        platform_offset_um=platform_offset_um,
    )
