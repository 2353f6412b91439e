"""Replay and recording (issue 10, point 3 and its Show): ``ReplayScanner`` serves a folder of
recorded volumes in order and keeps rig time; ``RecordingScanner`` writes what a scanner
acquires; a repositioning replayed from the recorded ``.oct`` files gives the estimates the
live run gave."""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

import numpy as np
import pytest

from server.bench.demo import load_trials
from server.devices.clock import SimulatedClock
from server.devices.files.readers import read_volume, write_oct_file
from server.devices.files.recorder import RecordingScanner
from server.devices.files.replay import ReplayScanner
from server.devices.interfaces import DeviceError, OctScanner, Volume
from server.devices.presets import PRESETS
from server.devices.sim.oct_model import TELESTO_II
from server.devices.sim.rig import SimulatedRig
from server.estimation.segmentation import SegmentationParams
from server.servo.loop import ServoLoop, ServoParams, platform_plane_hint
from server.servo.session import build_reference


def volume(value: int, *, shape=(4, 3, 5), acquisition_s: float | None = 0.25) -> Volume:
    meta: dict[str, Any] = {"driver": "simulated", "value": value}
    if acquisition_s is not None:
        meta["acquisition_s"] = acquisition_s
    return Volume(
        np.full(shape, value, np.uint8), (20.0, 20.0, 3.46), dt.datetime.now(dt.UTC), meta
    )


def test_replay_serves_in_sorted_order_then_says_it_ran_out(tmp_path) -> None:
    for name, value in (("0002.oct", 30), ("0000.oct", 10), ("0001.oct", 20)):
        write_oct_file(tmp_path / name, volume(value))
    (tmp_path / "notes.txt").write_text("not a volume")  # ignored
    clock = SimulatedClock()
    scanner = ReplayScanner(folder=tmp_path, clock=clock)
    assert isinstance(scanner, OctScanner)
    assert (scanner.name, scanner.simulated, scanner.connected) == ("replay", True, True)
    assert scanner.shape == (4, 3, 5) and scanner.voxel_size_um == pytest.approx((20, 20, 3.46))
    served = [scanner.acquire() for _ in range(3)]
    assert [int(v.data[0, 0, 0]) for v in served] == [10, 20, 30]
    assert [v.metadata["replayed_from"] for v in served] == ["0000.oct", "0001.oct", "0002.oct"]
    assert served[0].metadata["recorded_driver"] == "simulated"
    assert clock.now_s() == pytest.approx(0.75)  # each volume's recorded acquisition time
    with pytest.raises(DeviceError, match=f"no more recorded volumes in {tmp_path}"):
        scanner.acquire()


def test_replay_loop_starts_over(tmp_path) -> None:
    for i in range(2):
        write_oct_file(tmp_path / f"{i:04d}.oct", volume(i + 1))
    scanner = ReplayScanner(folder=tmp_path, loop=True)
    assert [int(scanner.acquire().data[0, 0, 0]) for _ in range(5)] == [1, 2, 1, 2, 1]


def test_replay_without_a_recorded_time_advances_by_the_line_rate(tmp_path) -> None:
    shape = PRESETS["quarter"].shape
    np.save(tmp_path / "a.npy", np.zeros(shape, np.uint8))
    (tmp_path / "a.json").write_text(json.dumps({"voxel_size_um": [80.0, 79.6, 13.84]}))
    scanner = ReplayScanner(folder=tmp_path)
    start = scanner.clock.now_s()
    scanner.acquire()
    # ny B-scans of nx A-scans at 76 kHz plus one line of fly-back each: 0.150 s.
    expected = TELESTO_II.acquisition_s(shape)
    assert scanner.clock.now_s() - start == pytest.approx(expected)
    assert expected == pytest.approx(113 * (100 + 1) / 76_000.0)


def test_replay_refuses_a_missing_empty_or_mixed_folder(tmp_path) -> None:
    with pytest.raises(DeviceError, match="does not exist; record one"):
        ReplayScanner(folder=tmp_path / "nowhere")
    with pytest.raises(DeviceError, match=r"no recorded volumes in .*\.oct, \.npy \+ \.json"):
        ReplayScanner(folder=tmp_path)
    write_oct_file(tmp_path / "0000.oct", volume(1))
    write_oct_file(tmp_path / "0001.oct", volume(2, shape=(4, 3, 6)))
    scanner = ReplayScanner(folder=tmp_path)
    scanner.acquire()
    with pytest.raises(DeviceError, match="record one session per folder"):
        scanner.acquire()


def test_recording_numbers_on_after_what_is_there_and_shares_the_clock(tmp_path) -> None:
    rig = SimulatedRig(preset="quarter", sample="fly", seed=4)
    write_oct_file(tmp_path / "0004.oct", volume(9))
    recorder = RecordingScanner(rig.scanner, folder=tmp_path)
    assert recorder.clock is rig.clock  # the loop keeps the simulated rig time
    assert (recorder.name, recorder.shape) == (rig.scanner.name, rig.scanner.shape)
    live = recorder.acquire()
    assert recorder.recorded == [tmp_path / "0005.oct"]
    back = read_volume(tmp_path / "0005.oct")
    np.testing.assert_array_equal(back.data, live.data)  # byte for byte
    assert back.metadata["acquisition_s"] == pytest.approx(rig.scanner.acquisition_s)


# --- the Show: a repositioning replayed from recorded .oct files ----------------------------------


class Capture:
    """Keeps every volume the scanner it wraps returns (attributes pass through)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.volumes: list[Volume] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def acquire(self) -> Volume:
        self.volumes.append(self.inner.acquire())
        return self.volumes[-1]


def reposition(make_scanner, *, iterations: int = 5):
    """Trial 6 on the quarter preset: the reference acquired through the scanner, then a
    short closed loop from the trial's initial pose (the same rig seed each time, so the
    hexapod starts alike and moves alike as long as the estimates agree)."""
    trial = {t.test: t for t in load_trials()}[6]
    rig = SimulatedRig(preset="quarter", sample="fly", seed=6000)
    rig.place_sample_at_pose(trial.reference())
    scanner = make_scanner(rig)
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    reference = build_reference(
        scanner.acquire(), method="pca+icp", params=SegmentationParams(), platform_plane_hint=hint
    )
    rig.place_sample_at_pose(trial.initial_pose)
    loop = ServoLoop(
        scanner=scanner,
        hexapod=rig.hexapod,
        T_oct_base_estimate=rig.calibration,
        reference=reference,
        params=ServoParams(
            method="pca+icp",
            lambda_t=trial.lambda_t,
            lambda_r=trial.lambda_r,
            max_iterations=iterations,
            acquire_followup=False,
        ),
    )
    return loop.run()


def test_a_repositioning_replayed_from_recorded_oct_files_gives_the_live_estimates(
    tmp_path,
) -> None:
    folder = tmp_path / "session"
    captured: list[Capture] = []

    def live_scanner(rig: SimulatedRig) -> Any:
        captured.append(Capture(rig.scanner))
        return RecordingScanner(captured[0], folder=folder)  # type: ignore[arg-type]

    live = reposition(live_scanner)
    files = sorted(p.name for p in folder.iterdir())
    assert files == [f"{i:04d}.oct" for i in range(1 + live.iterations)]  # reference + loop
    assert live.iterations == 5

    replay = reposition(lambda rig: ReplayScanner(folder=folder, clock=rig.clock))
    assert replay.iterations == live.iterations and replay.state == live.state
    # The volumes come back byte for byte: uint8 → float32 dB → uint8 is exact on the count
    # grid (octfile's window), so the uint8 round trip loses nothing.
    for path, seen in zip(sorted(folder.iterdir()), captured[0].volumes, strict=True):
        np.testing.assert_array_equal(read_volume(path).data, seen.data)
    # Hence the same estimates, iteration by iteration. The only freedom left is the order of
    # floating-point sums in Open3D's multithreaded ICP (differences ~1e-13 mm/deg here):
    # 1e-9 mm / 1e-9 deg is far below any effect of one count of intensity.
    for a, b in zip(live.records, replay.records, strict=True):
        np.testing.assert_allclose(b.error, a.error, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.robot_q, a.robot_q, rtol=0, atol=1e-9)
        assert (b.n_points, b.rejected) == (a.n_points, a.rejected)
        assert b.step_scale == pytest.approx(a.step_scale, abs=1e-12)
        assert b.icp_fitness == pytest.approx(a.icp_fitness, abs=1e-12)
    # The replay keeps rig time like the live scanner: one recorded acquisition per volume.
    acq = SimulatedRig(preset="quarter").scanner.acquisition_s
    assert replay.rig_time_s > live.iterations * acq
