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
from server.bench.trials import Trial, load_trials
from server.devices.sim.artefacts import Artefacts

__all__ = ["random_artefact_trials", "random_artefacts"]

#: The paper's trials whose samples are put back (the degraded fly's change is another set's).
_SAMPLES = ("fly", "ant", "branch")


def random_artefacts(rng: np.random.Generator) -> dict[str, Any]:
    """One session's artefacts: each family in with its own chance, its parameters within
    the schema's bounds and the range a lab meets (fixed lines up to +15 dB, covers over the
    sample or a dish under it, up to 1 µm of vibration, 8 µm of ringing, 3 µm/min of creep)."""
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
        z_mm = {"coverslip": rng.uniform(1.8, 2.8), "dish": 0.17, "liquid": rng.uniform(1.2, 2.8)}[
            kind
        ]
        out["cover"] = {"kind": kind, "z_mm": round(float(z_mm), 3)}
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
                artefacts=Artefacts.model_validate(random_artefacts(rng)),
            )
        )
    return trials
