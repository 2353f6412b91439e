"""Repositioning: start a servo job that puts a sample back at a reference biopsy's pose,
and stop one.

A start is refused, before anything moves, for a follow-up biopsy, a faulted hexapod, gains
this rig's calibration bound cannot take, too little room for the follow-up and the trace,
or a busy rig (``RigBusyError``). An emergency stop that comes while the job is being set up
keeps it from running (``JobRunner.estops``, read when the request began): it is stored
``stopped``.
"""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy.orm import Session

from server.core.jsonable import to_jsonable
from server.devices.presets import PRESETS, ScanPreset
from server.estimation.platform_shift import OFFSET_METHOD, OFFSET_METHOD_KEY
from server.estimation.site import SiteRegion
from server.services.context import Context
from server.services.errors import Conflict, Unprocessable
from server.services.job_reads import in_worker
from server.services.lookups import load_biopsy, load_job, sample_segmentation
from server.services.robot import start_warnings
from server.services.runner import StartCancelled, on_stop_lane
from server.services.sites import site_region
from server.services.space import require_acquisition_space
from server.servo.law import UnstableStepError
from server.servo.params import ResolvedParams, ServoParams
from server.servo.safety import SafetyEnvelope
from server.servo.session import build_reference
from server.store import repository as repo
from server.store.models import Biopsy, BiopsyRole, JobState, ServoJob

#: Where a job's start warnings are kept in its stored params (``job_warnings``): words for
#: its start, not a setting of its loop.
START_WARNINGS_KEY = "start_warnings"
#: An upper bound of one trace row's bytes in the database (for the free-space check).
TRACE_ROW_BYTES = 4096
#: How long a stop waits for the loop to end (one control step is at most ~2 s).
STOP_WAIT_S = 30.0
#: How long the writer retries a stop's audit before it gives up (the stop has happened).
STOP_AUDIT_RETRY_S = 600.0


def start_repositioning(
    ctx: Context,
    session: Session,
    *,
    biopsy_id: int,
    params: ServoParams,
    actor: str,
    notes: Sequence[str] = (),
) -> ServoJob:
    """Start a servo job to biopsy ``biopsy_id``'s pose with ``params``, in ``actor``'s name:
    the job, queued (its loop runs in the runner's worker thread). Conflict, Unprocessable,
    InsufficientStorage, StorageRefused or RigBusyError, in words, when it cannot start.
    ``notes``: words on the request itself, kept with the job's start warnings."""
    estops_seen = ctx.runner.estops  # an emergency stop from here on: the job does not run
    biopsy = load_biopsy(session, biopsy_id)
    if biopsy.role is not BiopsyRole.REFERENCE:
        raise Conflict(
            f"biopsy {biopsy.id} is a follow-up; reposition to its reference "
            f"{biopsy.reference_biopsy_id}",
            kind="not-a-reference",
        )
    rig = ctx.rig
    if (why := grid_problem(biopsy, rig.preset)) is not None:
        raise Conflict(why, kind="reference-grid")
    fault = rig.hexapod.fault
    if fault is not None:
        raise Conflict(
            f"the hexapod is faulted ({fault}); an operator must clear the fault first "
            "(POST /api/v1/robot/clear-fault)",
            kind="hexapod-fault",
        )
    resolved = resolve(params, rig.safety)
    site = job_site(session, biopsy, params)
    # The follow-up C-scan and the trace (a few kB an iteration) are stored as the job goes.
    require_acquisition_space(
        ctx,
        what="a repositioning (its follow-up biopsy and trace)",
        extra_bytes=TRACE_ROW_BYTES * params.max_iterations,
    )
    rig.try_claim("a servo job (starting)")
    warnings = [*start_warnings(rig.hexapod.q(), rig.hexapod.limits), *notes]
    return _start(
        ctx,
        session,
        biopsy,
        resolved,
        actor=actor,
        estops_seen=estops_seen,
        warnings=warnings,
        site=site,
    )


def grid_problem(biopsy: Biopsy, grid: ScanPreset) -> str | None:
    """Why a job to ``biopsy`` cannot run on a scanner of ``grid``: the reference was taken
    on another of the named grids (None: the same, or a grid this cannot tell, say a replay's).
    A job compares its scans with the reference's on the reference's own grid (the points it
    must keep, the verdict's pattern): on another, a fly in view ended "too few points (the
    sample is not in view)" (full reference, half rig), or converged "within 0.05°" 0.079° off
    (half reference, full rig)."""
    name = (biopsy.device_settings or {}).get("preset")
    taken = PRESETS.get(name) if isinstance(name, str) else None
    if taken is None or (taken.shape, taken.voxel_size_um) == (grid.shape, grid.voxel_size_um):
        return None

    def said(p: ScanPreset) -> str:
        (nx, ny, _), (sx, sy, _) = p.shape, p.voxel_size_um
        return f"the {p.name} grid ({nx} x {ny} A-scans, {sx:g} x {sy:g} µm)"

    return (
        f"biopsy {biopsy.id} was taken on {said(taken)} and this rig scans {said(grid)}: a "
        "job compares its scans with the reference on the reference's own grid, so it cannot "
        f"run here. Reposition on a rig that scans the {taken.name} grid (octservo serve "
        f"--preset {taken.name}, or the rig file's [scanner] preset), or take a new reference "
        "on this one"
    )


def job_warnings(job: ServoJob) -> list[str]:
    """What a person should know at the job's start, in words (the robot near a travel
    limit); stored with it."""
    return list((job.params or {}).get(START_WARNINGS_KEY) or [])


class UnstableGains(Unprocessable):
    """Gains and a control step this rig's stability bound cannot take (``unstable-gains``),
    with the offending gain's field and the control steps that would do."""

    def __init__(self, detail: str, *, cause: UnstableStepError, bound: float) -> None:
        super().__init__(detail, kind="unstable-gains")
        self.gain = cause.gain
        """``lambda_t`` or ``lambda_r``."""
        self.most_s = cause.most_s
        self.dead_beat_s = cause.dead_beat_s
        self.bound = bound
        """This rig's largest λΔt."""


def job_site(session: Session, biopsy: Biopsy, params: ServoParams) -> SiteRegion | None:
    """The site a repositioning names (``params.site_id``), for its estimator; Unprocessable
    for a site of another biopsy, or with ``pca`` (which registers nothing it could weight)."""
    if params.site_id is None:
        return None
    if params.method != "pca+icp":
        raise Unprocessable(
            "a site weights the registration, and method 'pca' registers nothing: use method "
            "'pca+icp' with site_id, or leave site_id out",
            kind="site-needs-icp",
        )
    site = repo.get_site(session, biopsy.id, params.site_id)
    if site is None:
        raise Unprocessable(
            f"biopsy {biopsy.id} has no site {params.site_id}: name one of its sites (GET "
            f"/api/v1/biopsies/{biopsy.id}/sites) or mark one there first",
            kind="unknown-site",
        )
    return site_region(site)


def resolve(params: ServoParams, safety: SafetyEnvelope) -> ResolvedParams:
    """``params`` against the rig's envelope; Unprocessable (``UnstableGains``) for gains it
    cannot take."""
    try:
        return params.resolve(safety)  # the stability margin of this rig's calibration bound
    except UnstableStepError as exc:
        raise UnstableGains(
            f"{exc}. This rig's hand-eye calibration may be off by up to "
            f"{safety.calibration_error_deg:g}°, so λΔt must stay below "
            f"{safety.max_gain_step:.3g}: use smaller gains or a shorter control_step_s",
            cause=exc,
            bound=safety.max_gain_step,
        ) from None
    except ValueError as exc:
        raise Unprocessable(str(exc), kind="unstable-gains") from None


def _platform_offset_um(biopsy: Biopsy) -> float | None:
    """The reference scan's platform against the robot's prediction, stored with its quality
    figures (None: an older reference, one read another way (``OFFSET_METHOD``), or none
    found): what tells an unseen cover."""
    quality = biopsy.quality or {}
    if quality.get(OFFSET_METHOD_KEY) != OFFSET_METHOD:
        return None
    value = quality.get("platform_offset_um")
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _start(
    ctx: Context,
    session: Session,
    biopsy: Biopsy,
    resolved: ResolvedParams,
    *,
    actor: str,
    estops_seen: int,
    warnings: list[str],
    site: SiteRegion | None = None,
) -> ServoJob:
    """The job stored (with its start ``warnings``) and handed to the runner, once the rig is
    claimed (released here unless the runner took it)."""
    rig = ctx.rig
    job: ServoJob | None = None
    try:
        cloud = repo.open_biopsy_cloud(biopsy, ctx.data_dir)
        reference = build_reference(
            cloud.points_mm,
            method=resolved.params.method,
            params=sample_segmentation(biopsy.sample, reference=biopsy),
            T_oct_sample=biopsy.T_oct_sample,
            site=site,
            platform_offset_um=_platform_offset_um(biopsy),
        )
        if reference.n_points is not None and resolved.params.min_points > reference.n_points:
            # No scan keeps more than its reference: the job would end "too few points (the
            # sample is not in view)" with the sample in view.
            raise Unprocessable(
                f"min_points {resolved.params.min_points} is more than biopsy {biopsy.id}'s "
                f"own {reference.n_points} points: no scan of this sample can keep that many; "
                f"give at most {reference.n_points}, or leave it out (the default, "
                f"{ServoParams().min_points})",
                kind="min-points",
            )
        job = repo.create_job(
            session,
            reference_biopsy=biopsy,
            params=to_jsonable(resolved.params) | {START_WARNINGS_KEY: warnings},
            created_by=actor,
            rig_id=rig.rig_id,
        )
        ctx.runner.start(
            job=job,
            reference=reference,
            reference_points_mm=cloud.points_mm,
            params=resolved,
            actor=actor,
            estops_seen=estops_seen,
        )
    except StartCancelled as exc:
        rig.release()
        assert job is not None
        repo.update_job_state(session, job, state=JobState.STOPPED, reason=str(exc))
        raise Conflict(
            f"{exc} (it ended 'stopped'); clear the hexapod's fault (POST "
            "/api/v1/robot/clear-fault), then start it again",
            kind="emergency-stopped",
        ) from None
    except BaseException:
        rig.release()
        if job is not None:  # stored but never started: it must not stay queued
            repo.update_job_state(
                session, job, state=JobState.FAILED, reason="the job could not be started"
            )
        raise
    return job


async def stop_job(ctx: Context, job_id: int, *, actor: str) -> ServoJob:
    """Stop a running job: the robot halts within one control step and the job ends
    ``stopped``; returns it once it has (Conflict ``job-ended`` when it had ended). The job
    this rig runs is stopped on the stop lane, without waiting for the database (the audit
    is written after); one the store has queued or running with no loop here is ended in
    the store."""
    reason = f"stopped by {actor}"
    held = ctx.runner.held(job_id)
    # A flag and a halt, on the stop lane (a real controller's round trip): no worker needed.
    if (
        held is not None
        and not held.view.state.terminal
        and await on_stop_lane(ctx.runner.stop, job_id, reason=reason)
    ):

        def audit(s: Session) -> None:
            repo.audit(s, actor=actor, action="job.stop", target=f"job/{job_id}")

        ctx.writer.submit(
            audit, what=f"the stop of job {job_id}", give_up_after_s=STOP_AUDIT_RETRY_S
        )
        await ctx.runner.wait_async(job_id, STOP_WAIT_S)
        # Memory while the runner holds it, else the store, which then has its end.
        return await ctx.jobs.view_async(job_id)
    if held is not None and held.view.state.terminal:
        raise Conflict(
            f"job {job_id} has already ended ({held.view.state.value})", kind="job-ended"
        )

    def end_in_store() -> ServoJob:
        # Queued or running in the store, but no loop runs it here: end it in the store.
        with ctx.db.session() as s:
            job = load_job(s, job_id)
            if job.state.terminal:
                raise Conflict(
                    f"job {job_id} has already ended ({job.state.value})", kind="job-ended"
                )
            return repo.update_job_state(s, job, state=JobState.STOPPED, reason=reason, actor=actor)

    return await in_worker(end_in_store)
