"""Random artefact combinations for ``octservo demo --random-artefacts N`` (issue 21's soak):
the paper's samples at references near its own, put back within the robot's reach, each
session with a random draw of the situational artefacts (fixed lines, a cover, the mirror,
motion within the scan). What it must show: no ``converged`` beyond 3x tolerance of the truth,
and every failure in words."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from server.bench.putbacks import put_back_trial
from server.bench.trials import Trial, load_trials, trial_sample
from server.devices.presets import PRESETS
from server.devices.sim.artefacts import COVERSLIP_MM, Artefacts
from server.devices.sim.rig import default_T_oct_base
from server.geometry.transforms import invert_T, pose_to_T

__all__ = [
    "COVERSLIP_CLEARANCE_MM",
    "coverslip_over",
    "random_artefact_trials",
    "random_artefacts",
]

#: The paper's trials whose samples are put back (the degraded fly's change is another set's).
_SAMPLES = ("fly", "ant", "branch")

#: A coverslip's bottom face over the sample's highest point in the field (mm): drawn as
#: this clearance, not as a height over the platform. The soak drew 1.8-2.8 mm over the
#: platform, beneath the top of the fly (2.4-2.6 mm put back) and the branch (2.1-2.8): no
#: glass lies through a sample, and the simulator rests such glass on it
#: (``artefact_covers.resting_cover``), so most draws lay glass on the sample itself; an
#: operator sets a coverslip over a sample on spacers, clear of it.
COVERSLIP_CLEARANCE_MM = (0.05, 0.5)


def random_artefacts(rng: np.random.Generator) -> dict[str, Any]:
    """One session's artefacts: each family in with its own chance, its parameters within
    the schema's bounds and the range a lab meets (fixed lines up to +15 dB, covers over the
    sample or a dish under it, up to 1 µm of vibration, 8 µm of ringing, 3 µm/min of creep).
    A coverslip comes with its ``clearance_mm`` over the sample, not yet a height
    (``coverslip_over``)."""
    out: dict[str, Any] = {}
    if rng.random() < 0.4:
        out["fixed_lines"] = [
            {
                "depth_mm": round(float(rng.uniform(0.05, 3.2)), 3),
                "db": round(float(rng.uniform(3, 15)), 1),
            }
            for _ in range(int(rng.integers(1, 3)))
        ]
    if rng.random() < 0.4:
        kind = str(rng.choice(["coverslip", "dish", "liquid"]))
        # A coverslip's draw is its clearance over the sample (``clearance_mm``), made a
        # height by ``random_artefact_trials``, which knows the sample and its pose.
        z_mm = {
            "coverslip": rng.uniform(*COVERSLIP_CLEARANCE_MM),
            "dish": 0.17,
            "liquid": rng.uniform(1.2, 2.8),
        }[kind]
        key = "clearance_mm" if kind == "coverslip" else "z_mm"
        out["cover"] = {"kind": kind, key: round(float(z_mm), 3)}
        if kind != "dish":
            out["cover"]["tilt_deg"] = round(float(rng.uniform(-3.0, 3.0)), 2)
    if rng.random() < 0.25:
        out["mirror"] = True
    if rng.random() < 0.4:
        out["motion"] = {
            "vibration_um": round(float(rng.uniform(0.0, 1.0)), 2),
            "vibration_hz": round(float(rng.uniform(5.0, 40.0)), 1),
            "settle_um": round(float(rng.uniform(0.0, 8.0)), 1),
            "creep_um_per_min": round(float(rng.uniform(0.0, 3.0)), 2),
        }
    return out


def random_artefact_trials(n: int, *, seed: int = 0) -> list[Trial]:
    """``n`` trials: a paper trial's sample, gains and reference pose, put back within reach
    (up to 2 mm across, 0.3 mm in depth, 5° of tilt, 15° about z) with random artefacts."""
    rng = np.random.default_rng(seed)
    paper = [t for t in load_trials() if t.sample in _SAMPLES]
    trials = []
    for i in range(n):
        base = paper[int(rng.integers(len(paper)))]
        ref = np.asarray(base.reference(), dtype=np.float64)
        tilt = rng.normal(size=2)
        turn = np.r_[tilt / np.linalg.norm(tilt) * rng.uniform(0, 5), rng.uniform(-15, 15)]
        shift_mm = np.r_[rng.uniform(-2, 2, size=2), rng.uniform(-0.3, 0.3)]
        trials.append(
            put_back_trial(
                base,
                test=i + 1,
                reference=ref,
                turn=Rotation.from_rotvec(np.deg2rad(turn)),
                shift_mm=shift_mm,
                artefacts=None,
            )
        )
        spec = random_artefacts(rng)
        cover = spec.get("cover")
        if cover is not None and "clearance_mm" in cover:
            spec["cover"], lower_mm = coverslip_over(trials[-1], **cover)
            trials[-1] = _lowered(trials[-1], lower_mm)
        trials[-1] = trials[-1].model_copy(update={"artefacts": Artefacts.model_validate(spec)})
    return trials


#: A coverslip's face no shallower than this anywhere in the field as put back (mm): its
#: faces are read wrong within ``artefacts.NEAR_TOP_MM`` (0.35) of the top of the range, and
#: a sample's tilt to its reference (up to 5° here) moves a field edge by up to ~0.35 mm more.
FACE_WITHIN_MM = 0.5


def coverslip_over(
    trial: Trial, *, kind: str, clearance_mm: float, tilt_deg: float = 0.0
) -> tuple[dict[str, Any], float]:
    """A coverslip's spec (``z_mm``: its top face over the platform) that clears ``trial``'s
    sample as put back (its initial pose, the hexapod at home) by ``clearance_mm`` (its bottom
    face, tilted ``tilt_deg`` about the platform's y, that far over the sample's highest
    vertex within the field: ``artefact_covers.resting_cover``'s measure), and how far to
    lower the sample (mm, >= 0) so that the face lies ``FACE_WITHIN_MM`` within the depth
    range, as an operator mounts a sample under glass (the paper's samples put back reach
    within 0.0-0.4 mm of the top of the range, where glass over them lies above it)."""
    model = trial_sample(trial.sample, None)
    T_oct_platform = default_T_oct_base()  # the platform at the hexapod's home
    T_oct_mesh = pose_to_T(trial.initial_pose) @ invert_T(model.T_mesh_sample)
    V = np.asarray(model.mesh.vertices, dtype=np.float64) @ T_oct_mesh[:3, :3].T
    V += T_oct_mesh[:3, 3]
    fov_x_mm, fov_y_mm, _ = PRESETS["full"].fov_mm
    inside = (V[:, 0] >= 0.0) & (V[:, 0] <= fov_x_mm) & (V[:, 1] >= 0.0) & (V[:, 1] <= fov_y_mm)
    T_platform_oct = invert_T(T_oct_platform)
    Vp = V[inside] @ T_platform_oct[:3, :3].T + T_platform_oct[:3, 3]
    t = np.deg2rad(tilt_deg)
    n = np.array([np.sin(t), 0.0, np.cos(t)])  # the glass's normal, the platform's frame
    top_mm = float(np.max(Vp @ n)) if len(Vp) else 0.0
    z_mm = max(top_mm, 0.0) + COVERSLIP_MM + clearance_mm
    # The face's depth at the field's corners: its plane through a point of it, n in oct.
    R, p0 = T_oct_platform[:3, :3], T_oct_platform[:3, 3]
    n_oct, on_face = R @ n, p0 + R @ (z_mm * n)
    xy = np.array([[x, y] for x in (0.0, fov_x_mm) for y in (0.0, fov_y_mm)]) - on_face[:2]
    depth_mm = on_face[2] - (xy @ n_oct[:2]) / n_oct[2]
    lower_mm = max(0.0, FACE_WITHIN_MM - float(np.min(depth_mm)))
    spec = {"kind": kind, "z_mm": round(z_mm - lower_mm, 3), "tilt_deg": tilt_deg}
    return spec, round(lower_mm, 3)


def _lowered(trial: Trial, lower_mm: float) -> Trial:
    """``trial`` with its reference and its put-back both ``lower_mm`` deeper."""
    if lower_mm <= 0.0 or trial.reference_pose is None:
        return trial
    ref, initial = list(trial.reference_pose), list(trial.initial_pose)
    ref[2], initial[2] = ref[2] + lower_mm, initial[2] + lower_mm
    return trial.model_copy(update={"reference_pose": tuple(ref), "initial_pose": tuple(initial)})
