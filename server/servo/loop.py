"""The closed loop: acquire → estimate → control → move, headless and stoppable.

One object, `ServoLoop`, used by the CLI demo and by the server's background task. It talks
only to the device ports (`OctScanner`, `Hexapod`, and the `RigClock` they keep) and to
the controller's own hand-eye estimate ``T_oct_base``: it never knows whether the devices are
simulated.

Two times per iteration: ``time_s``, this computer's wall time (on a simulated rig that
includes rendering the volumes, and not the rig's waits), and ``rig_time_s``, the rig clock:
what a real rig spends — acquisitions, the pose estimate and control, moves and settling.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from server.devices.clock import rig_clock_of
from server.devices.interfaces import (
    DeviceError,
    Hexapod,
    HexapodLimitError,
    OctScanner,
    RigClock,
    unsettled_mover,
)
from server.geometry.transforms import FloatArray
from server.servo.command import command as command_step
from server.servo.cover_tilt import CoverTilt, clipping_cover_tilt, lost_cover_tilt
from server.servo.ending import command_end, iterations_end, with_artefacts
from server.servo.followup import Followup, run_result, take_followup
from server.servo.judge import LOST_COVER, judge
from server.servo.moves import MoveLimiter
from server.servo.observe import observe, platform_plane_hint
from server.servo.params import JobState, Method, ResolvedParams, ServoParams
from server.servo.records import IterationRecord, Reference, ServoResult
from server.servo.safety import SafetyEnvelope
from server.servo.steps import (
    Command,
    JobEnds,
    Judged,
    RunState,
    Seen,
    compute_s,
    device_words,
    fast_plan,
    iteration_record,
    judges,
    min_points,
    scan_grids,
)

__all__ = [
    "IterationRecord",
    "JobState",
    "Method",
    "Reference",
    "ServoLoop",
    "ServoParams",
    "ServoResult",
    "platform_plane_hint",
]


class ServoLoop:
    """Runs one repositioning, headless. ``run()`` blocks; ``stop()`` may come from any
    thread and halts the robot within one control step."""

    def __init__(
        self,
        *,
        scanner: OctScanner,
        hexapod: Hexapod,
        T_oct_base_estimate: npt.ArrayLike,
        reference: Reference,
        params: ServoParams | ResolvedParams = ServoParams(),
        safety: SafetyEnvelope = SafetyEnvelope(),
        clock: RigClock | None = None,
    ) -> None:
        self.scanner = scanner
        self.hexapod = hexapod
        self.clock = rig_clock_of((scanner, hexapod)) if clock is None else clock
        """The rig clock (the devices', else the wall clock)."""
        self.T_oct_base = np.asarray(T_oct_base_estimate, dtype=np.float64)
        self.reference = reference
        # Resolved once (the server resolves them against ``safety`` when the job starts);
        # ValueError (in words) for gains the rig can't take.
        resolved = params if isinstance(params, ResolvedParams) else params.resolve(safety)
        self.params, self.dt_s = resolved.params, resolved.dt_s
        self.safety = safety
        self._stop = threading.Event()
        self._stop_reason = ""
        self._emergency = False
        self._ending = threading.Lock()
        """Orders ``stop()`` against the loop's end: an orderly stop that arrives after the
        end must not fault a robot no loop will clear."""
        self._subscribers: list[Callable[[IterationRecord], None]] = []
        self.state: JobState = JobState.QUEUED

    def subscribe(self, callback: Callable[[IterationRecord], None]) -> None:
        """Call ``callback(record)`` after every iteration (from the loop's thread)."""
        self._subscribers.append(callback)

    def stop(
        self, reason: str = "stopped by operator", *, emergency: bool = False, halt: bool = True
    ) -> bool:
        """Ask the loop to end: from here it begins no scan and no move (the checks and the
        flag are ordered by one lock), and a stop that came before its end ends it
        ``stopped`` (no follow-up is taken). The robot halts now (a move in progress is cut
        short) unless ``halt`` is False (the caller halts it itself); after an emergency stop
        the hexapod stays faulted until an operator clears it. An orderly stop of a loop that
        has already ended leaves the robot alone (the store writer's failure callback can come
        after the end); an emergency stop always halts it. Returns whether the stop reached
        the loop before its end (False: the loop had already ended, ``state`` says how; the
        stop did not end it)."""
        with self._ending:
            ended = self.state.terminal
            # The first stop's words stand (an e-stop's are not overwritten by a later
            # orderly stop's), save that an emergency replaces an orderly stop's.
            if not ended and (not self._stop.is_set() or (emergency and not self._emergency)):
                self._stop_reason = reason
            self._emergency = self._emergency or emergency
            self._stop.set()
            if halt and (emergency or not ended):
                self.hexapod.stop()
            return not ended

    def _may_begin(self) -> bool:
        """Whether the loop may begin a scan or a move: not once a stop has reached it (the
        same lock as ``stop``, so that no scan or move begins after a stop was told it ended
        the loop)."""
        with self._ending:
            return not self._stop.is_set()

    # -- the loop: observe → judge → command → move → record --------------------------------
    def run(self) -> ServoResult:
        """The repositioning, start to end (blocks): one iteration a control step until a
        verdict, a stop, a fault or ``max_iterations``; then the follow-up scan of a converged
        run (``acquire_followup``)."""
        t0_s, rig_t0_s = time.perf_counter(), self.clock.now_s()
        self.state = JobState.RUNNING
        tracker, gate = judges(self.params, safety=self.safety, dt_s=self.dt_s)
        try:
            q_start = np.asarray(self.hexapod.q(), dtype=np.float64)
        except DeviceError as exc:
            self.state = JobState.FAILED
            return self._unstarted(f"hexapod: {exc}", t0=t0_s, rig_t0=rig_t0_s)
        patterns, own_pattern = scan_grids(self.scanner)
        run = RunState(
            t0_s=t0_s,
            rig_t0_s=rig_t0_s,
            own_pattern=own_pattern,
            min_points=min_points(self.params, self.reference.n_points),
            reference_points=self.reference.n_points,
            tracker=tracker,
            gate=gate,
            # (a test's stand-in estimator may have none: then no window ends a series)
            reference_model=getattr(self.reference.estimator, "reference", None),
            plan=fast_plan(
                self.params,
                scanner=self.scanner,
                patterns=patterns,
                own_pattern=own_pattern,
                safety=self.safety,
            ),
            limiter=MoveLimiter(
                hexapod=self.hexapod,
                safety=self.safety,
                T_oct_base=self.T_oct_base,
                dt_s=self.dt_s,
                q_start=q_start,
                paced=self.params.strategy != "fast",
            ),
        )
        end = self._servo(run)
        return self._end(run, end)

    def _servo(self, run: RunState) -> JobEnds:
        """The iterations, until one ends the job: how it ends, and why."""
        for iteration in range(self.params.max_iterations):
            try:
                seen = self._observe(run, iteration)
                judged = judge(
                    run, seen, params=self.params, T_reference=self.reference.T_oct_sample
                )
                command = self._command(run, seen, judged)
                fault = self._move(command, seen.timings_s)
                self._record(run, seen, judged, command)
                self._conclude(run, seen, judged, command, fault)
            except JobEnds as end:
                return end
        return iterations_end(
            run, method=self.params.method, max_iterations=self.params.max_iterations
        )

    def _observe(self, run: RunState, iteration: int) -> Seen:
        """observe: unless a stop has reached the loop, the hexapod's axes and a C-scan on the
        plan's pattern, its pose estimated (warm-started from the last accepted one)."""
        if not self._may_begin():
            raise JobEnds(JobState.STOPPED, self._stop_reason)
        pattern = None if run.plan is None else run.plan.pattern()
        try:
            q_before = np.asarray(self.hexapod.q(), dtype=np.float64)
            T_oct_platform = self._platform_pose()
        except DeviceError as exc:
            raise JobEnds(JobState.FAILED, f"hexapod: {exc}") from exc
        try:
            obs = observe(
                scanner=self.scanner,
                hexapod=self.hexapod,  # its reported pose: the plane hint
                T_oct_base_estimate=self.T_oct_base,
                estimator=self.reference.estimator,
                pattern=None if pattern == run.own_pattern else pattern,
                previous=run.previous,
                predicted=run.gate.predicted,  # where the commanded step took it
            )
        except DeviceError as exc:
            raise JobEnds(JobState.FAILED, device_words(exc)) from exc
        run.estimate = obs.estimate
        return Seen(
            iteration=iteration,
            pattern=pattern,
            q_before=q_before,
            estimate=obs.estimate,
            timings_s=obs.timings_s,
            T_oct_platform=T_oct_platform,
        )

    def _command(self, run: RunState, seen: Seen, judged: Judged) -> Command:
        """command (``command.command``: the law's twist, the verdict, the robot's step), and
        the rig's wait for the computer's time so far."""
        out = command_step(
            run,
            seen,
            judged,
            params=self.params,
            T_reference=self.reference.T_oct_sample,
            dt_s=self.dt_s,
            stopped=self._stop.is_set,
        )
        # The rig waits for the computer (a simulated clock counts it; a wall clock has).
        self.clock.advance(compute_s(seen.timings_s), cause="compute")
        return out

    def _move(self, command: Command, timings_s: dict[str, float]) -> str | None:
        """move: the step, unless none is due or a stop has reached the loop. It returns once
        the platform has settled (the port's contract, and the rig clock's cost): the next
        acquisition sees a still sample; before a look that only steers (``command.settled``
        False) it returns at the end of the travel where the hexapod can (the look sees the
        ringing: it is not judged). Why the hexapod did not make it, in words."""
        t_move = time.perf_counter()
        fault: str | None = None
        translation_mm, rotation_deg, scale = command.move
        unsettled = None if command.settled else unsettled_mover(self.hexapod)
        mover = (
            self.hexapod.move_relative if unsettled is None else unsettled.move_relative_unsettled
        )
        if not command.done and scale > 0.0 and self._may_begin():
            try:
                mover(translation_mm=translation_mm, rotation_deg=rotation_deg)
            except HexapodLimitError as exc:
                fault = f"hexapod limit: {exc}"
            except DeviceError as exc:
                fault = f"hexapod: {exc}"
        timings_s["move"] = time.perf_counter() - t_move
        return fault

    def _record(self, run: RunState, seen: Seen, judged: Judged, command: Command) -> None:
        """record: the iteration's trace row, to the run's records and the subscribers."""
        record = iteration_record(
            seen,
            judged,
            command,
            time_s=time.perf_counter() - run.t0_s,
            rig_time_s=self.clock.now_s() - run.rig_t0_s,
        )
        run.records.append(record)
        for callback in self._subscribers:
            callback(record)

    def _conclude(
        self, run: RunState, seen: Seen, judged: Judged, command: Command, fault: str | None
    ) -> None:
        """Whether the iteration ends the job (raises JobEnds): a stop, the hexapod's fault,
        too many scans not used, the gate's refusal, the convergence verdict, no step left."""
        p = self.params
        if self._stop.is_set():
            raise JobEnds(JobState.STOPPED, self._stop_reason)
        if fault is not None:
            raise JobEnds(JobState.FAILED, fault)
        run.failed_scans = run.failed_scans + 1 if judged.failed is not None else 0
        if run.failed_scans >= p.max_rejections:
            tilt = self._lost_cover_tilt(run, seen, judged.failed)
            tilt = tilt or clipping_cover_tilt(seen.estimate)  # its streak hid the sample
            also = "" if tilt is None else f" ({tilt.reason()})"
            raise JobEnds(
                JobState.FAILED,
                f"{run.failed_scans} scans in a row not used: {judged.failed}{also}",
                cover_tilt=tilt,
            )
        if not judged.verdict.accepted:
            if judged.verdict.hard or judged.verdict.give_up:
                m = seen.estimate.quality.matched_reference_fraction
                raise JobEnds(JobState.FAILED, judged.verdict.words(p.max_rejections, matched=m))
            return
        ends = command_end(run, seen, command, method=p.method)
        if ends is not None:
            raise ends

    # -- the end ----------------------------------------------------------------------------
    def _end(self, run: RunState, ends: JobEnds) -> ServoResult:
        """The run's result as ``ends`` ends it: settled against a stop (``_settle``), then for
        a converged run the follow-up scan (``acquire_followup``; ``followup``), with its
        remedy and whether its verdict found too few scans to say how close."""
        state, reason = self._settle(ends.state, ends.reason)
        end = Followup(state, with_artefacts(state, reason, run.estimate))
        if state.reached and self.params.acquire_followup:  # settled too: marked so
            end = take_followup(
                run,
                end.state,
                end.reason,
                scanner=self.scanner,
                hexapod=self.hexapod,
                T_oct_base=self.T_oct_base,
                reference=self.reference,
            )
            if end.estimate is not None:
                self.clock.advance(compute_s(end.estimate.timings_s), cause="compute")
            self.state = end.state
        return run_result(
            run,
            end,
            clock=self.clock,
            method=self.params.method,
            replacement=ends.replacement,
            cover_tilt=ends.cover_tilt,
            unbounded=ends.unbounded,
        )

    def _settle(self, state: JobState, reason: str) -> tuple[JobState, str]:
        """The end, under the lock ``stop`` takes: ``state`` is set, so that a stop after it
        knows it came too late (and a stop before it has ended the job)."""
        with self._ending:
            if self._stop.is_set() and state.reached:
                # A stop reached the loop before this end (between the last look at the
                # flag and here): it was told it stopped the job, so it has; no follow-up.
                state, reason = (
                    JobState.STOPPED,
                    f"{self._stop_reason} (as it {state.value}: {reason})",
                )
            self.state = state
            if self._stop.is_set() and not self._emergency:
                # An orderly stop (whatever the loop ended with: it may have come just as
                # it converged): the move was cut short, the robot may move again.
                # Cleared here, in the loop's thread, so that it cannot race the halting
                # move, and under the lock, so that no orderly stop faults it after.
                try:
                    self.hexapod.clear_fault()
                except DeviceError as exc:  # e.g. a lost link: it stays faulted, and says so
                    reason = f"{reason}; the hexapod stays faulted: {exc}"
        return state, reason

    # -- pieces -----------------------------------------------------------------------------
    def _unstarted(self, reason: str, *, t0: float, rig_t0: float) -> ServoResult:
        """The result of a run that failed before its first scan."""
        wall_s, rig_time_s = time.perf_counter() - t0, self.clock.now_s() - rig_t0
        return ServoResult.unstarted(reason, wall_s=wall_s, rig_time_s=rig_time_s)

    def _lost_cover_tilt(self, run: RunState, seen: Seen, failed: str | None) -> CoverTilt | None:
        """Where the scans were refused because a coverslip seen earlier is not seen near the
        reference (``judge.cover_problem``'s words): the tilt against the platform that shows
        it there (``cover_tilt.lost_cover_tilt``)."""
        if failed is None or LOST_COVER not in failed:
            return None
        return lost_cover_tilt(
            run.cover,
            R_seen=run.cover_R_oct_sample,
            estimate=seen.estimate,
            T_oct_platform=seen.T_oct_platform,
            T_reference=self.reference.T_oct_sample,
        )

    def _platform_pose(self) -> FloatArray | None:
        """The platform's pose in the oct frame by the hand-eye estimate and the hexapod's
        reported pose (None: a hexapod that does not say it, as some test stand-ins)."""
        pose = getattr(self.hexapod, "T_base_platform", None)
        return None if pose is None else self.T_oct_base @ np.asarray(pose(), dtype=np.float64)
