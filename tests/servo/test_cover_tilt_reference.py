"""The remedy for a coverslip lost as the robot turns the sample (issue 21): the tilt against
the platform that leaves it 2-3° off the beam at the reference pose, checked against the
simulator's own geometry of a cover riding on the platform (``cover_faces``)."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.devices.sim.artefact_covers import cover_faces, default_T_oct_platform
from server.devices.sim.artefacts import parse_artefacts
from server.estimation.artefacts import Interface
from server.geometry.transforms import rotation_from_theta_u
from server.servo.cover_tilt import tilt_for_reference

#: The coverslip as the operator first tilted it (against the platform, about its y).
FIRST_TILT_DEG = -2.0


def _pose(theta_u_deg: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_from_theta_u(np.radians(theta_u_deg))
    return T


def _beam_deg(tilt_deg: float, T_oct_platform: np.ndarray) -> float:
    cover = parse_artefacts({"cover": {"kind": "coverslip", "z_mm": 2.2, "tilt_deg": tilt_deg}})
    assert cover.cover is not None
    faces = cover_faces(
        cover.cover, T_oct_platform=T_oct_platform, x_mm=np.zeros(1), y_mm=np.zeros(1)
    )
    return float(faces.tilt_deg[0, 0])


def test_the_tilt_leaves_the_coverslip_2_to_3_degrees_off_the_beam_at_the_reference() -> None:
    """The artefacts set's test 5 (the ant put back turned 14° from its reference): level on
    the platform the coverslip ends 13.5° off the beam (unseen, 78 µm uncorrected); set as
    the remedy says, ±0.5° by hand, it ends within the 1.3-3.5° where its faces show."""
    T_now, T_ref = _pose([6.95, 11.8, -12.55]), _pose([5.714, -1.931, -16.595])
    T_platform = default_T_oct_platform()
    T_end = T_platform.copy()
    T_end[:3, :3] = T_ref[:3, :3] @ T_now[:3, :3].T @ T_platform[:3, :3]
    assert _beam_deg(0.0, T_end) > 10.0
    n_seen = T_platform[:3, :3] @ np.array(
        [np.sin(np.radians(FIRST_TILT_DEG)), 0.0, np.cos(np.radians(FIRST_TILT_DEG))]
    )
    seen = Interface(
        kind="coverslip",
        depth_mm=0.8,
        tilt_deg=2.0,
        share=1.0,
        refractive_index=1.52,
        corrected=True,
        normal=(float(n_seen[0]), float(n_seen[1]), float(n_seen[2])),
    )
    assert _beam_deg(FIRST_TILT_DEG, T_end) > 10.0  # as first tilted: lost at the end
    remedy = tilt_for_reference(
        seen,
        R_seen=T_now[:3, :3],
        T_oct_platform=T_platform,
        T_oct_sample=T_now,
        T_reference=T_ref,
    )
    assert remedy is not None and remedy.further_tilt_deg is not None
    assert abs(remedy.further_tilt_deg) > 5.0  # far from where it was
    for hand_deg in (-0.5, 0.0, 0.5):
        at_deg = _beam_deg(FIRST_TILT_DEG + remedy.further_tilt_deg + hand_deg, T_end)
        assert 1.5 < at_deg < 3.5
    assert remedy.reference_beam_deg is not None
    assert (
        abs(remedy.reference_beam_deg - _beam_deg(FIRST_TILT_DEG + remedy.further_tilt_deg, T_end))
        < 0.05
    )
    assert "against the platform" in remedy.words() and "start again" in remedy.words()
    # set so already (the run lost it elsewhere): no further tilt is asked
    t_set = np.radians(FIRST_TILT_DEG + remedy.further_tilt_deg)
    n_set = T_platform[:3, :3] @ np.array([np.sin(t_set), 0.0, np.cos(t_set)])
    set_so = dataclasses.replace(seen, normal=(float(n_set[0]), float(n_set[1]), float(n_set[2])))
    # a liquid's surface stays level whatever the platform: no such remedy
    liquid = dataclasses.replace(seen, kind="liquid")
    kw = {"R_seen": T_now[:3, :3], "T_oct_platform": T_platform, "T_oct_sample": T_now}
    assert tilt_for_reference(set_so, T_reference=T_ref, **kw) is None
    assert tilt_for_reference(liquid, T_reference=T_ref, **kw) is None
    # a cover whose normal the scan did not say: none either
    assert (
        tilt_for_reference(dataclasses.replace(seen, normal=None), T_reference=T_ref, **kw) is None
    )
