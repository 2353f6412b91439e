"""A trial's marked site (issue 23) in ``octservo demo``: its material at the reference and,
once the loop has ended, the true TRE there with the estimate's own figure beside it."""

from __future__ import annotations

from typing import Any

import numpy.typing as npt

from server.bench.trials import Trial
from server.devices.sim.rig import SimulatedRig
from server.devices.sim.samples import SampleModel
from server.devices.sim.site_truth import SiteMaterial, site_material, site_tre_now
from server.estimation.estimator import PoseEstimate
from server.estimation.site import SiteRegion


def trial_site(trial: Trial, *, weighted: bool) -> SiteRegion | None:
    """The estimator's site of ``trial`` (None without one)."""
    return None if trial.site is None else trial.site.region(weighted=weighted)


def reference_site(
    trial: Trial, reference: SampleModel, T_oct_sample_ref: npt.ArrayLike
) -> SiteMaterial | None:
    """The site's material where the reference was taken (None without a site)."""
    if trial.site is None:
        return None
    return site_material(
        reference,
        T_oct_sample_ref,
        center_mm=trial.site.center_mm,
        radius_mm=trial.site.radius_mm,
    )


def site_fields(
    site: SiteMaterial | None,
    region: SiteRegion | None,
    rig: SimulatedRig,
    estimate: PoseEstimate | None,
) -> dict[str, Any]:
    """The trial JSON's site fields: the true TRE of the site's material where the sample is
    now (``site_truth``), the last estimate's predicted TRE and whether the registration was
    weighted to the site (nothing without a site)."""
    if site is None or region is None:
        return {}
    tre = site_tre_now(site, rig.sample, rig.true_T_oct_sample())
    return tre.to_json() | {
        "site_weighted": region.weighted,
        "site_tre_estimate_um": (
            None if estimate is None else estimate.quality.site_tre_estimate_um
        ),
    }
