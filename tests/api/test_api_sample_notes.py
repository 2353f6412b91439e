"""A sample's notes (issue 12, point 4): kept with it from registration, replaced by PATCH,
audited by length, free text with line breaks but no invisible characters, refused in words
beyond 2000 characters."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import assert_problem, make_settings, running_app


def test_notes_are_kept_replaced_and_audited(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        patient = api.post("/api/v1/patients", role="lims", json={"external_id": "P-N"}).json()
        r = api.post(
            f"/api/v1/patients/{patient['id']}/samples",
            role="lims",
            json={"label": "left wing", "kind": "insect", "notes": "fixed in formalin\nday 1"},
        )
        assert r.status_code == 201, r.text
        sample = r.json()
        assert sample["notes"] == "fixed in formalin\nday 1"
        path = f"/api/v1/samples/{sample['id']}"

        assert_problem(api.request("PATCH", path, role="viewer", json={"notes": "x"}), 403)
        r = api.request("PATCH", path, role="operator", json={"notes": "look at the vein  "})
        assert r.status_code == 200, r.text
        assert r.json()["notes"] == "look at the vein"
        assert api.get(path, role="lims").json()["notes"] == "look at the vein"
        audit = api.get("/api/v1/audit", params={"target": f"sample/{sample['id']}"}).json()
        assert audit["items"][0]["action"] == "sample.notes"
        assert audit["items"][0]["detail"] == {"chars_before": 23, "chars": 16}

        problem = assert_problem(
            api.request("PATCH", path, role="lims", json={"notes": "a" * 2001}), 422
        )
        assert "2000" in problem["detail"] or "2000" in str(problem.get("errors"))
        problem = assert_problem(
            api.request("PATCH", path, role="lims", json={"notes": "bidi \u202e trick"}), 422
        )
        assert "U+202E" in str(problem)
        assert api.get(path, role="lims").json()["notes"] == "look at the vein"  # unchanged
        assert_problem(
            api.request("PATCH", "/api/v1/samples/999", role="lims", json={"notes": ""}), 404
        )
