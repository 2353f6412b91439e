"""Scan patterns of the Thorlabs adapter (issue 11, point 1): the grids it offers the loop (the
configured one and coarser ones over the same field of view), a region of interest or a wider
field (``RegionPattern``), where each one sits relative to the probe's optical axis, and how
long each takes.

A pattern becomes one SpectralRadar volume pattern: ``createVolumePattern(range_x, n_x,
range_y, n_y, …)`` centred on the optical axis (Python: ``probe.scan_pattern.
create_volume_pattern``), then ``shiftScanPattern(dx, dy)`` (``ScanPattern.shift``) by the
region's centre. The oct frame's origin is the configured field's first voxel corner, at
(-fov_x/2, -fov_y/2) from the axis; a region's centre is therefore at
``origin + size/2 - fov/2`` from it. Depth sampling is the spectrometer's: every pattern keeps
the configured depth pixels and pitch.

Acquisition time: ``ScanTiming`` (A-scans over the line rate plus a fly-back per B-scan), with
the device's line rate and the probe's fly-back time when the SDK reports them
(``Device_LineRate_Hz``, ``Probe_FlybackTime_Sec``), else the Telesto-II's 76 kHz and one line
period. The SDK's own ``expectedAcquisitionTime_s`` also counts the apodization spectra taken
per B-scan; the measured time is recorded beside this one.
"""

from __future__ import annotations

import math
from typing import Any

from server.devices.presets import RegionPattern, ScanPreset, lateral_pattern
from server.devices.sim.oct_model import TELESTO_II, ScanTiming

#: How much coarser per lateral axis the loop's extra grids are (as the simulator's).
COARSER_FACTORS = (2, 4)
#: Slack on the probe's reach (mm): a region exactly at the edge of the range is inside.
REACH_SLACK_MM = 1e-9


def loop_patterns(preset: ScanPreset) -> tuple[ScanPreset, ...]:
    """The configured grid first, then the coarser ones (one per distinct grid)."""
    out = [preset]
    for factor in COARSER_FACTORS:
        p = lateral_pattern(preset, factor)
        if all(p.shape != q.shape for q in out):
            out.append(p)
    return tuple(out)


def centre_offset_mm(pattern: ScanPreset, configured: ScanPreset) -> tuple[float, float]:
    """Where ``pattern``'s centre is from the optical axis (x, y mm): 0 for a grid over the
    configured field."""
    if not isinstance(pattern, RegionPattern):
        return (0.0, 0.0)
    (ox, oy), (px, py, _), (fx, fy, _) = pattern.origin_mm, pattern.fov_mm, configured.fov_mm
    return (ox + px / 2 - fx / 2, oy + py / 2 - fy / 2)


def why_not(
    pattern: ScanPreset, *, configured: ScanPreset, reach_mm: tuple[float, float]
) -> str | None:
    """Why the probe cannot scan ``pattern`` (None: it can): another depth sampling, or a
    region beyond the probe's scan range ``reach_mm`` (full extent along x, y)."""
    if pattern.shape[2] != configured.shape[2] or not math.isclose(
        pattern.voxel_size_um[2], configured.voxel_size_um[2]
    ):
        return (
            f"pattern {pattern.name!r} samples depth as {pattern.shape[2]} x "
            f"{pattern.voxel_size_um[2]:g} µm, the spectrometer as {configured.shape[2]} x "
            f"{configured.voxel_size_um[2]:g} µm: keep the configured depth sampling"
        )
    centre, size = centre_offset_mm(pattern, configured), pattern.fov_mm
    for axis, c, s, r in zip("xy", centre, size, reach_mm, strict=False):
        if abs(c) + s / 2 > r / 2 + REACH_SLACK_MM:
            return (
                f"pattern {pattern.name!r} spans {c - s / 2:+.3f} to {c + s / 2:+.3f} mm along "
                f"{axis} from the optical axis, beyond the probe's ±{r / 2:.3f} mm: choose a "
                "smaller or more central region"
            )
    return None


def timing_from_sdk(dev: Any, probe: Any) -> tuple[ScanTiming, str]:
    """The scanner's timing from the device's line rate and the probe's fly-back time, each
    where the SDK reports a positive value (else the Telesto-II's); and where it came from."""
    rate = _positive(dev, "get_line_rate_hz")
    flyback = _positive(probe, "get_flyback_time_sec")
    timing = ScanTiming(
        line_rate_hz=TELESTO_II.line_rate_hz if rate is None else rate,
        flyback_s=TELESTO_II.flyback_s if flyback is None else flyback,
    )
    said = [w for w, v in (("line rate", rate), ("fly-back", flyback)) if v is not None]
    return timing, ("device: " + ", ".join(said)) if said else "default (Telesto-II)"


def reach_from_sdk(probe: Any, configured: ScanPreset) -> tuple[float, float]:
    """The probe's scan range along x, y (mm; ``Probe_RangeMaxX/Y``), else the configured
    field (nothing beyond it is assumed reachable)."""
    fov = configured.fov_mm
    got = (_positive(probe, "get_range_max_x"), _positive(probe, "get_range_max_y"))
    return (got[0] or fov[0], got[1] or fov[1])


def _positive(obj: Any, getter: str) -> float | None:
    try:
        value = float(getattr(obj.properties, getter)())
    except Exception:  # an SDK without the property, or a device that cannot say
        return None
    return value if math.isfinite(value) and value > 0 else None
