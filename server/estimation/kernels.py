"""The pose pipeline's numba kernels, compiled (or loaded from numba's cache) ahead of the
first acquisition, so that the first reference and the first repositioning after a fresh
install do not wait for them (a new user's first Reposition waited ~20 s at "Starting…"
on the 2-core machine while the ICP kernels compiled; loaded from the cache they take
well under a second).

``octservo serve`` starts ``warm_up_in_background`` once its rig is connected; a request that
needs a kernel meanwhile waits for the same compilation (numba compiles one at a time).
"""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger("octservo.servo")


def warm_up() -> float:
    """Compile or load every kernel of the surface, segmentation and ICP stages; seconds."""
    from server.estimation import icp_normals
    from server.estimation.fast import (
        depth_plane,
        edt,
        groups,
        histogram,
        icp_fine,
        levels,
        moments,
        morphology,
        near_plane,
        nearest,
        neighbourhood,
        plate,
        profile,
        scale_loops,
        steps,
        support,
    )
    from server.estimation.fast import icp_aniso as icp_aniso_fast
    from server.estimation.fast import icp_scale as icp_scale_fast
    from server.estimation.fast import segmentation as segmentation_fast
    from server.estimation.fast import surface as surface_fast

    t0 = time.perf_counter()
    kernels = (surface_fast, segmentation_fast, histogram, icp_normals, icp_fine, nearest)
    icp_kernels = (icp_scale_fast, icp_aniso_fast, scale_loops, neighbourhood, groups)
    plane_kernels = (depth_plane, levels, near_plane, plate, profile, moments, steps)
    for module in (*kernels, *icp_kernels, *plane_kernels, support, edt, morphology):
        module.warm_up()
    return time.perf_counter() - t0


def warm_up_in_background() -> threading.Thread:
    """``warm_up`` on a daemon thread (it logs how long it took, or why it failed: a kernel
    that cannot compile then fails where it is used, as before); the thread."""

    def run() -> None:
        try:
            log.info("the pose pipeline's kernels ready in %.1f s", warm_up())
        except Exception:  # reported here; a kernel that cannot compile fails again where used
            log.exception("warming up the pose pipeline's kernels failed")

    thread = threading.Thread(target=run, name="kernel-warm-up", daemon=True)
    thread.start()
    return thread
