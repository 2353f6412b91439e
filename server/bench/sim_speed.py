"""``bench_sim``: how fast the OCT simulator renders a realistic scene (the platform with its
holes, dust and tape, and a tissue blob on it)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from server.devices.interfaces import Volume
from server.devices.presets import get_preset
from server.devices.sim.oct import MATERIALS, SimBody, SimulatedOct, make_platform_body
from server.devices.sim.realism import Realism
from server.geometry.transforms import FloatArray, make_T


def bench_sim(
    *,
    preset: str = "full",
    runs: int = 5,
    seed: int = 0,
    hold: bool = False,
    realism: Realism = "ideal",
) -> dict[str, Any]:
    """Time the OCT simulator on a realistic scene: the platform (holes, dust, tape) 1.5 mm
    deep under the middle of the field of view, slightly tilted, with a 3.2 x 2.2 x 1.2 mm
    tissue ellipsoid on it. One warm-up acquisition, then ``runs`` timed ones.

    ``hold``: keep every volume (as a recorder would), so that each acquisition must write
    fresh memory instead of reusing a released buffer; first-touch page faults then dominate
    (and vary with the machine). ``realism``: the scanner's level (``rig`` casts one grid of
    rays per sub-ray of the lateral PSF)."""
    scan = get_preset(preset)
    fov = scan.fov_mm
    # Platform top +z up, seen from above: a 180° turn about x, tilted by 2°, turned by 17°.
    flip = np.diag([1.0, -1.0, -1.0])
    tilt = Rotation.from_euler("xyz", [2.0, -1.0, 17.0], degrees=True).as_matrix()
    T_oct_platform = make_T(flip @ tilt, [fov[0] / 2, fov[1] / 2, 1.5])
    blob = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=40)
    blob.vertices = o3d.utility.Vector3dVector(np.asarray(blob.vertices) * [1.6, 1.1, 0.6])
    tissue = SimBody("tissue", blob, MATERIALS["tissue"])
    bodies = [
        (make_platform_body(seed=seed), T_oct_platform),
        (tissue, T_oct_platform @ make_T(t=[0.3, -0.2, 0.55])),
    ]
    scanner = SimulatedOct(_Scene(bodies), preset=scan, seed=seed, realism=realism)
    scanner.acquire()
    times: list[float] = []
    held: list[Volume] = []
    for _ in range(runs):
        t0 = time.perf_counter()
        volume = scanner.acquire()
        times.append(time.perf_counter() - t0)
        if hold:
            held.append(volume)
        del volume  # else, as a servo loop does, the scanner may reuse its buffer
    hits = scanner.last_hits
    return {
        "preset": scan.name,
        "realism": realism,
        "shape": list(scan.shape),
        "runs": runs,
        "hold": hold,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "hit_fraction": float(np.isfinite(hits.depth_mm).mean()) if hits else 0.0,
        "real_device_s": round(scan.shape[0] * scan.shape[1] / 76_000.0, 3),  # 76 kHz A-scans
    }


class _Scene:
    def __init__(self, bodies: Sequence[tuple[SimBody, FloatArray]]) -> None:
        self._bodies = bodies

    def bodies_in_oct(self) -> Sequence[tuple[SimBody, FloatArray]]:
        return self._bodies
