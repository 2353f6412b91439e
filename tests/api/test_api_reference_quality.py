"""A reference's quality at acquisition (issue 26): a reference taken in a session far dimmer
than the sample's previous one segments part of the sample only, and says so; a normal one
does not. The simulator's ``POST /sim/new-session`` sets the session (seeded: its levels are
the seed's)."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import REFERENCE_POSE, make_settings, place, register_and_acquire
from kits.api_testkit import running_app as running

#: Seeds of the simulator's sessions (rig realism, ±6 dB each level): brightness − noise floor
#: of +5.9 dB (a normal day), −11.9 dB (a dim one: the scanner's signal far under the
#: previous), +11.8 dB (a bright one).
NORMAL, DIM, BRIGHT = 4, 2198, 1160


def _reference_in_session(api, sample_id: int, seed: int) -> dict:
    r = api.post("/api/v1/sim/new-session", role="operator", json={"seed": seed})
    assert r.status_code == 200, r.text
    b = api.post(f"/api/v1/samples/{sample_id}/biopsies", role="operator")
    assert b.status_code == 201, b.text
    return b.json()


def test_a_dim_sessions_reference_is_warned_of_a_normal_one_is_not(tmp_path: Path) -> None:
    settings = make_settings(tmp_path / "d", realism="rig", preset="half", sample="ant")
    with running(settings) as api:
        place(api, REFERENCE_POSE)
        ids = register_and_acquire(api)
        first = api.get(f"/api/v1/biopsies/{ids['biopsy']}", role="viewer").json()
        q0 = first["reference_quality"]
        assert q0["ok"] and q0["coverage_ratio"] is None and q0["warning"] is None
        assert q0["surface_points"] == first["n_points"] and q0["fragments"] == 1

        normal = _reference_in_session(api, ids["sample"], NORMAL)
        q1 = normal["reference_quality"]
        assert q1["ok"] and q1["warning"] is None, q1
        assert q1["previous_biopsy_id"] == first["id"]
        assert 0.8 < q1["coverage_ratio"] < 1.25

        dim = _reference_in_session(api, ids["sample"], DIM)
        q2 = dim["reference_quality"]
        assert not q2["ok"], q2
        assert q2["coverage_ratio"] < 0.7 and q2["previous_biopsy_id"] == normal["id"]
        assert q2["coverage_ratio"] == q2["surface_points"] / normal["n_points"]
        words = q2["warning"]
        assert f"{dim['n_points']} surface points" in words and "take it again" in words
        assert f"of the {normal['n_points']} its last reference" in words
        # Stored with the biopsy: its reads say the same, the pose figures stay apart.
        stored = api.get(f"/api/v1/biopsies/{dim['id']}", role="viewer").json()
        assert stored["reference_quality"] == q2
        assert "reference_check" not in stored["quality"]

        # The next reference is judged against the last one not warned of, not the dim one.
        bright = _reference_in_session(api, ids["sample"], BRIGHT)
        q3 = bright["reference_quality"]
        assert q3["ok"] and q3["previous_biopsy_id"] == normal["id"], q3


def test_new_session_answers_its_levels_and_is_audited(tmp_path: Path) -> None:
    with running(make_settings(tmp_path / "d", realism="rig")) as api:
        a = api.post("/api/v1/sim/new-session", role="operator", json={"seed": DIM}).json()
        assert a["session_brightness_db"] < -5 and a["session_noise_floor_db"] > 5
        again = api.post("/api/v1/sim/new-session", role="admin", json={"seed": DIM}).json()
        assert again == a  # seeded: the same day's levels
        drawn = api.post("/api/v1/sim/new-session", role="operator")  # no body: the next
        assert drawn.status_code == 200 and drawn.json() != a
        # What a placement that keeps the session reads back is the session set.
        placed = api.post(
            "/api/v1/sim/placement",
            role="operator",
            json={
                "translation_mm": list(REFERENCE_POSE[:3]),
                "rotation_deg": list(REFERENCE_POSE[3:]),
                "new_session": False,
            },
        ).json()
        assert placed["session_brightness_db"] == drawn.json()["session_brightness_db"]
        assert api.post("/api/v1/sim/new-session", role="lims").status_code == 403
        audit = api.get("/api/v1/audit", role="admin", params={"target": "rig/0", "limit": 100})
        assert audit.status_code == 200, audit.text
        actions = [e["action"] for e in audit.json()["items"]]
        assert actions.count("sim.new_session") == 3, actions
    with running(make_settings(tmp_path / "ideal")) as api:
        r = api.post("/api/v1/sim/new-session", role="operator").json()
        assert r == {"session_brightness_db": None, "session_noise_floor_db": None}
