"""An integrator's view of the API (issue 12): a client generated with
``openapi-python-client`` from a running server's ``/openapi.json`` alone, without one warning,
then a LIMS flow written against that generated client on a real ``octservo serve``:
register a patient and a sample, acquire a reference, place the sample near it (simulator),
reposition, poll the job until it converged, read what the job says (its sample, patient,
rig time, the error with its units named), and every download through the generated
functions: the follow-up's volume, cloud and comparison PLY, the job's trace CSV, a slice
(issue 26: the CSV and the PLY raised JSONDecodeError and UnicodeDecodeError when one route
served JSON or them by a ``format`` parameter).
"""

from __future__ import annotations

import importlib
import io
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest
from kits.api_testkit import NEAR_POSE, REFERENCE_POSE
from kits.examples_kit import load_example
from kits.served import Served, served

from server.store.clouds import decode_ply

PACKAGE = "octservo_client"
#: The generator's own config: no post-hooks (they format the code with ruff, a matter of
#: this machine's PATH, not of the document).
GENERATOR_CONFIG = "post_hooks: []\n"
JOB_TIMEOUT_S = 120.0
TERMINAL = {"converged", "settled", "failed", "stopped", "interrupted"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with served(tmp_path_factory.mktemp("client") / "d") as s:
        yield s


def generate(spec: bytes, out_dir: Path) -> str:
    """The generator's output (stdout and stderr) for ``spec``; the package in ``out_dir``."""
    spec_path = out_dir / "openapi.json"
    spec_path.write_bytes(spec)
    config = out_dir / "generator.yaml"
    config.write_text(GENERATOR_CONFIG)
    done = subprocess.run(
        [
            sys.executable, "-m", "openapi_python_client", "generate",
            "--path", str(spec_path), "--output-path", str(out_dir / PACKAGE),
            "--meta", "none", "--config", str(config), "--overwrite",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )  # fmt: skip
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    return output


@pytest.fixture(scope="module")
def client_pkg(server: Served, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    out_dir = tmp_path_factory.mktemp("generated")
    spec = httpx.get(f"{server.url}/openapi.json", timeout=30).content
    output = generate(spec, out_dir)
    # Any warning means a part of the API the client lacks (or a response it cannot parse).
    assert "warning" not in output.lower(), output
    assert "error" not in output.lower(), output
    sys.path.insert(0, str(out_dir))
    try:
        yield importlib.import_module(PACKAGE)
    finally:
        sys.path.remove(str(out_dir))
        for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
            del sys.modules[name]


def _mod(name: str) -> Any:
    return importlib.import_module(f"{PACKAGE}.{name}")


def test_generated_client_runs_a_lims_flow(server: Served, client_pkg: ModuleType) -> None:
    models = _mod("models")
    api = {
        name: _mod(f"api.{tag}.{name}")
        for tag, names in {
            "patients": ["create_patient", "list_patients"],
            "samples": ["create_sample", "get_sample_segmentation"],
            "biopsies": [
                "acquire_biopsy",
                "get_biopsy",
                "download_biopsy_volume",
                "download_biopsy_cloud",
                "get_biopsy_slice",
                "get_biopsy_comparison",
                "download_biopsy_comparison_ply",
            ],
            "jobs": ["reposition_to_biopsy", "get_job", "get_job_trace", "download_job_trace_csv"],
            "simulator": ["place_sample", "new_session"],
        }.items()
        for name in names
    }

    def client(role: str) -> Any:
        return client_pkg.AuthenticatedClient(
            base_url=server.url, token=server.tokens[role], timeout=httpx.Timeout(60.0)
        )

    lims, operator = client("lims"), client("operator")

    # The LIMS registers a patient, safely retried with the same Idempotency-Key.
    body = models.PatientCreate(external_id="LIMS-0042")
    first = api["create_patient"].sync_detailed(client=lims, body=body, idempotency_key="k-42")
    again = api["create_patient"].sync_detailed(client=lims, body=body, idempotency_key="k-42")
    assert first.status_code == 201, first.content
    patient = first.parsed
    assert isinstance(patient, models.Patient)
    assert first.headers["location"] == f"/api/v1/patients/{patient.id}"
    assert again.status_code == 201
    assert again.headers["idempotent-replayed"] == "true"
    assert again.parsed.id == patient.id
    listed = api["list_patients"].sync(client=lims, external_id="LIMS-0042")
    assert [p.id for p in listed.items] == [patient.id]

    sample = api["create_sample"].sync(
        client=lims,
        patient_id=patient.id,
        body=models.SampleCreate(label="fly, left wing", kind="insect"),
    )
    assert isinstance(sample, models.Sample)
    seg = api["get_sample_segmentation"].sync(client=lims, sample_id=sample.id)
    assert seg is not None and seg.to_dict()  # the advanced set, typed, not in the sample

    def place(pose: tuple[float, ...]) -> None:
        placed = api["place_sample"].sync(
            client=operator,
            body=models.PlacementRequest(
                translation_mm=list(pose[:3]), rotation_deg=list(pose[3:])
            ),
        )
        assert isinstance(placed, models.Placement), placed

    place(REFERENCE_POSE)
    session = api["new_session"].sync(client=operator, body=models.NewSessionRequest(seed=4))
    assert isinstance(session, models.SimSession), session
    ref = api["acquire_biopsy"].sync(client=operator, sample_id=sample.id)
    assert isinstance(ref, models.Biopsy), ref
    # The sample's first reference: checked, nothing to compare with.
    assert isinstance(ref.reference_quality, models.ReferenceQuality), ref.reference_quality
    assert ref.reference_quality.ok and ref.reference_quality.coverage_ratio is None
    assert ref.role == models.BiopsyRole.REFERENCE
    assert ref.n_points > 0
    assert ref.quality.n_pca_points is not None and 0 < ref.quality.n_pca_points <= ref.n_points

    place(NEAR_POSE)
    started = api["reposition_to_biopsy"].sync_detailed(
        client=lims, biopsy_id=ref.id, body=models.RepositionRequest(acquire_followup=True)
    )
    assert started.status_code == 202, started.content
    job = started.parsed
    assert started.headers["location"] == f"/api/v1/jobs/{job.id}"
    assert job.warnings == []  # from home, with the defaults
    assert models.RepositionRequest().strategy == models.RepositionRequestStrategy.FAST
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while job.state.value not in TERMINAL and time.monotonic() < deadline:
        time.sleep(0.25)
        job = api["get_job"].sync(client=lims, job_id=job.id)
    assert job.state == models.JobState.CONVERGED, (job.state, job.reason)
    followup_id = job.followup_biopsy_id
    assert isinstance(followup_id, int)

    # The job says whose sample it put back, its rig time and its error in named units.
    assert (job.patient_id, job.sample_id) == (patient.id, sample.id)
    assert isinstance(job.rig_time_s, float) and job.rig_time_s > 0
    assert isinstance(job.error_named, models.FeatureError)
    assert job.error_named.t_mm == job.error[:3]
    assert job.error_named.theta_u_deg == job.error[3:]
    assert job.error_named.t_norm_um < 10  # converged: within the tolerance, in µm

    # The trace: JSON (typed rows) and CSV (text) from their own routes, the same rows.
    trace = api["get_job_trace"].sync(client=lims, job_id=job.id)
    assert isinstance(trace, models.Trace), trace
    assert trace.rows[-1].rig_time_s == job.rig_time_s
    csv_text = api["download_job_trace_csv"].sync(client=lims, job_id=job.id)
    assert isinstance(csv_text, str), csv_text
    lines = csv_text.strip().splitlines()
    assert lines[0].startswith("iteration,time_s,rig_time_s,")
    assert len(lines) == len(trace.rows) + 1 == job.iteration + 1
    detailed = api["download_job_trace_csv"].sync_detailed(client=lims, job_id=job.id)
    assert detailed.headers["content-disposition"] == (
        f'attachment; filename="octservo-LIMS-0042-sample-{sample.id}-job-{job.id}-trace.csv"'
    )

    # Its events, through the generated client's own httpx client (examples/octservo_sse.py:
    # the generated stream_job_events reads the stream whole).
    sse = load_example("octservo_sse")
    events = list(sse.follow_job_events(lims.get_httpx_client(), job.id))
    assert events[-1].terminal and events[-1].data["state"] == "converged"
    assert len([e for e in events if e.event == "iteration"]) == job.iteration

    followup = api["get_biopsy"].sync(client=lims, biopsy_id=followup_id)
    assert followup.role == models.BiopsyRole.FOLLOW_UP
    assert followup.reference_biopsy_id == ref.id
    comparison = api["get_biopsy_comparison"].sync(client=lims, biopsy_id=followup_id)
    assert isinstance(comparison, models.Comparison), comparison
    assert comparison.distances.n_points == followup.n_points  # one count per cloud

    coloured = api["download_biopsy_comparison_ply"].sync(client=lims, biopsy_id=followup_id)
    assert isinstance(coloured, client_pkg.types.File), coloured
    ply = decode_ply(coloured.payload.read())
    assert len(ply) == comparison.distances.n_points and ply.colors is not None
    comparison_link = comparison.cloud_url
    assert comparison_link == f"/api/v1/biopsies/{followup_id}/comparison.ply"

    stem = f"octservo-LIMS-0042-sample-{sample.id}-biopsy-{followup_id}"
    volume = api["download_biopsy_volume"].sync_detailed(client=lims, biopsy_id=followup_id)
    assert volume.status_code == 200 and isinstance(volume.parsed, client_pkg.types.File)
    assert volume.headers["content-disposition"] == (
        f'attachment; filename="{stem}-volume.ome.zarr.zip"'
    )
    with zipfile.ZipFile(io.BytesIO(volume.parsed.payload.read())) as z:
        assert "zarr.json" in z.namelist() or ".zattrs" in z.namelist(), z.namelist()[:5]
    cloud = api["download_biopsy_cloud"].sync_detailed(client=lims, biopsy_id=followup_id)
    assert cloud.status_code == 200 and isinstance(cloud.parsed, client_pkg.types.File)
    assert cloud.headers["content-disposition"] == f'attachment; filename="{stem}-cloud.ply"'
    assert len(decode_ply(cloud.parsed.payload.read())) == followup.n_points
    png = api["get_biopsy_slice"].sync(client=lims, biopsy_id=followup_id)
    assert png is not None and png.payload.read().startswith(b"\x89PNG\r\n\x1a\n")

    # Errors come back typed, as problems.
    missing = api["get_biopsy"].sync(client=lims, biopsy_id=10**6)
    assert isinstance(missing, models.Problem)
    assert missing.status == 404
