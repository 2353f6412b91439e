"""Pictures for docs/: a simulated B-scan and the extracted surface of each sample.

    .venv/bin/pip install -e '.[docs]' && .venv/bin/python scripts/make_figures.py [--preset full]

Each figure: left, the B-scan (x–z) through the sample's centroid at the volume's physical
aspect ratio; right, the segmented surface cloud seen from above, coloured by depth, over the
platform clutter that the segmentation removed (grey)."""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from server.devices.sim.rig import SimulatedRig
from server.estimation.estimator import PoseEstimator
from server.estimation.segmentation import SegmentationParams
from server.servo.loop import platform_plane_hint

# A pose like the paper's trials: centred, tilted a little.
POSE = [4.0, 4.5, 1.0, 6.0, -4.0, 10.0]


def figure(sample: str, *, preset: str, out_dir: Path) -> Path:
    rig = SimulatedRig(preset=preset, sample=sample, seed=1)
    rig.place_sample_at_pose(POSE)
    volume = rig.scanner.acquire()
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    estimate = PoseEstimator(method="pca", params=SegmentationParams()).estimate(
        volume, platform_plane_hint=hint
    )
    dx, dy, dz = (s / 1000.0 for s in volume.voxel_size_um)
    nx, ny, nz = volume.shape
    centroid = estimate.T_oct_sample[:3, 3]
    j = int(np.clip(centroid[1] / dy, 0, ny - 1))

    fig, (ax_b, ax_s) = plt.subplots(1, 2, figsize=(13, 4.8), width_ratios=[1.35, 1])
    ax_b.imshow(
        volume.data[:, j, :].T,
        cmap="gray",
        vmin=0,
        vmax=255,
        extent=(0, nx * dx, nz * dz, 0),
        aspect="equal",
        interpolation="nearest",
    )
    ax_b.set(
        title=f"{sample}: simulated B-scan at y = {(j + 0.5) * dy:.2f} mm ({preset} preset)",
        xlabel="x (mm, fast scan)",
        ylabel="z (mm, depth)",
    )
    truth = rig.scanner.last_hits
    if truth is not None:
        clutter = np.isfinite(truth.depth_mm)
        ii, jj = np.nonzero(clutter)
        ax_s.scatter((ii + 0.5) * dx, (jj + 0.5) * dy, s=0.2, c="0.85", rasterized=True)
    p = estimate.points_mm
    sc = ax_s.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=0.6, cmap="viridis_r", rasterized=True)
    fig.colorbar(sc, ax=ax_s, label="surface depth z (mm)")
    ax_s.set(
        title=f"segmented surface: {estimate.quality.n_points} points",
        xlabel="x (mm)",
        ylabel="y (mm)",
        xlim=(0, nx * dx),
        ylim=(ny * dy, 0),
        aspect="equal",
    )
    fig.tight_layout()
    path = out_dir / f"sim_{sample}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="full", choices=["full", "half", "quarter"])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs"))
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for sample in ("branch", "fly", "ant", "degraded-fly"):
        print(figure(sample, preset=args.preset, out_dir=out))


if __name__ == "__main__":
    main()
