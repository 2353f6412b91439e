"""A reference under a coverslip whose reflection blanks the sample is refused at the API
as a problem of its own kind, in the cover's words, and nothing is stored (the service's
side: ``tests/servo/test_reference_cover.py``)."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import make_settings, running_app


def test_a_reference_under_a_blanking_coverslip_is_refused_as_a_problem(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path, preset="half", realism="rig")) as api:
        r = api.post("/api/v1/patients", role="lims", json={"external_id": "PAT-C"})
        patient = r.json()["id"]
        r = api.post(
            f"/api/v1/patients/{patient}/samples",
            role="lims",
            json={"label": "fly", "kind": "insect"},
        )
        sample = r.json()["id"]
        cover = {"kind": "coverslip", "z_mm": 2.0, "tilt_deg": 0.0}
        r = api.post(
            "/api/v1/sim/placement",
            role="operator",
            json={
                "sample": "fly",
                "translation_mm": [4.0, 4.5, 1.0],
                "rotation_deg": [0.0, 0.0, 5.0],
                "artefacts": {"cover": cover},
            },
        )
        assert r.status_code == 200, r.text
        r = api.post(f"/api/v1/samples/{sample}/biopsies", role="operator")
        assert r.status_code == 409, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.json()["type"].endswith(":cover-blanks-sample")
        assert "tilt the coverslip" in r.json()["detail"]
        r = api.get(f"/api/v1/samples/{sample}/biopsies", role="viewer")
        items = r.json()
        assert (items["items"] if isinstance(items, dict) else items) == []
