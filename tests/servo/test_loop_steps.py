"""The servo loop's structure (issue 25): one acquire-and-estimate for every caller, the plane
hint built in one place from the hand-eye estimate and the hexapod's reported pose, a run's
state in one object (not on the loop), and no ``assert`` standing in for a runtime check."""

from __future__ import annotations

import ast
import datetime as dt
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from kits.kinematic import KinematicRig, make_loop

from server.data import paper_trials
from server.devices.interfaces import Volume
from server.devices.presets import ScanPreset
from server.estimation.estimator import PoseEstimate, PoseQuality
from server.geometry.transforms import pose_to_T
from server.servo.observe import acquire, observe

ROOT = Path(__file__).resolve().parents[2]
TRIAL = paper_trials()[2]
#: Where a direct call of ``platform_plane_hint`` is allowed: the observation itself, and the
#: follow-up route until it moves into the services layer (it is to call ``observe`` then).
HINT_BUILT_IN = {"server/servo/observe.py"}


class _Log:
    def __init__(self) -> None:
        self.calls: list[str] = []


class _Hexapod:
    """Reports a pose that is not the identity (the hint must be built from it)."""

    def __init__(self, log: _Log) -> None:
        self.log = log
        self.reported = pose_to_T([1.0, -2.0, 0.5, 3.0, -4.0, 10.0])

    def T_base_platform(self) -> np.ndarray:
        self.log.calls.append("pose")
        return self.reported


class _Scanner:
    name = "fake"
    simulated = True
    connected = True
    shape = (2, 2, 2)
    voxel_size_um = (20.0, 20.0, 3.46)

    def __init__(self, log: _Log) -> None:
        self.log = log

    def acquire(self) -> Volume:
        self.log.calls.append("acquire")
        return Volume(np.zeros(self.shape, np.uint8), self.voxel_size_um, dt.datetime.now(dt.UTC))


class _PatternScanner(_Scanner):
    patterns = (ScanPreset("coarse", (1, 1, 2), (40.0, 40.0, 3.46)),)

    def acquire_pattern(self, pattern: ScanPreset) -> Volume:
        self.log.calls.append(f"acquire {pattern.name}")
        return self.acquire()


class _Estimator:
    def __init__(self, log: _Log) -> None:
        self.log = log
        self.seen: dict[str, Any] = {}

    def estimate(
        self,
        volume: Volume,
        *,
        platform_plane_hint: Any = None,
        previous_T_oct_sample: Any = None,
        predicted_T_oct_sample: Any = None,
    ) -> PoseEstimate:
        self.log.calls.append("estimate")
        self.seen = {
            "volume": volume,
            "hint": platform_plane_hint,
            "previous": previous_T_oct_sample,
        }
        quality = PoseQuality(
            n_points=10,
            eigenvalues_mm2=np.array([3.0, 1.0, 0.1]),
            eigen_ratios=np.array([3.0, 10.0]),
            degenerate=False,
            touches_fov_border=False,
            icp_fitness=None,
            icp_rmse_mm=None,
        )
        return PoseEstimate(
            T_oct_sample=np.eye(4),
            quality=quality,
            points_mm=np.zeros((10, 3)),
            method="fake",
            timings_s={"segment": 0.25, "total": 0.5},
        )


def test_observe_estimates_the_scan_with_the_hint_of_the_reported_pose() -> None:
    log = _Log()
    hexapod, estimator = _Hexapod(log), _Estimator(log)
    T_oct_base = pose_to_T([4.0, 4.5, 9.0, 180.0, 1.0, -2.0])
    previous = pose_to_T([4.0, 4.5, 1.0, 0.0, 0.0, 5.0])
    obs = observe(
        scanner=_Scanner(log),  # type: ignore[arg-type]
        hexapod=hexapod,  # type: ignore[arg-type]
        T_oct_base_estimate=T_oct_base,
        estimator=estimator,
        previous=previous,
    )
    assert log.calls == ["acquire", "pose", "estimate"]  # the pose where the scan was taken
    T_oct_platform = T_oct_base @ hexapod.reported
    point, normal = estimator.seen["hint"]
    np.testing.assert_allclose(point, T_oct_platform[:3, 3])
    np.testing.assert_allclose(normal, T_oct_platform[:3, 2])
    assert estimator.seen["volume"] is obs.volume
    assert estimator.seen["previous"] is previous
    np.testing.assert_array_equal(obs.acquisition.T_base_platform, hexapod.reported)
    assert list(obs.timings_s) == ["acquire", "estimate.segment", "estimate.total"]
    assert obs.timings_s["estimate.total"] == 0.5


def test_a_pattern_is_acquired_on_its_grid_and_refused_by_a_scanner_without_patterns() -> None:
    log = _Log()
    scanner = _PatternScanner(log)
    coarse = scanner.patterns[0]
    acquire(scanner=scanner, hexapod=_Hexapod(log), T_oct_base_estimate=np.eye(4), pattern=coarse)  # type: ignore[arg-type]
    assert log.calls[:2] == ["acquire coarse", "acquire"]
    with pytest.raises(ValueError, match="takes no scan pattern"):
        acquire(
            scanner=_Scanner(log),  # type: ignore[arg-type]
            hexapod=_Hexapod(log),  # type: ignore[arg-type]
            T_oct_base_estimate=np.eye(4),
            pattern=coarse,
        )


def _calls_of(name: str, path: Path) -> int:
    tree = ast.parse(path.read_text(), filename=str(path))
    return sum(
        isinstance(node, ast.Call)
        and (
            (isinstance(node.func, ast.Name) and node.func.id == name)
            or (isinstance(node.func, ast.Attribute) and node.func.attr == name)
        )
        for node in ast.walk(tree)
    )


def test_the_plane_hint_is_built_in_one_place() -> None:
    """Every acquisition that estimates a pose goes through ``observe`` (or ``acquire``):
    none builds the platform plane hint itself."""
    builders = {
        str(path.relative_to(ROOT))
        for path in sorted((ROOT / "server").rglob("*.py"))
        if _calls_of("platform_plane_hint", path)
    }
    assert builders - HINT_BUILT_IN == set()
    assert "server/servo/observe.py" in builders


def test_the_servo_package_checks_at_run_time_in_words_not_by_assert() -> None:
    """``python -O`` drops an ``assert``: a check the loop relies on must raise or end the job
    in words."""
    asserts = [
        f"{path.relative_to(ROOT)}:{node.lineno}"
        for path in sorted((ROOT / "server" / "servo").glob("*.py"))
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Assert)
    ]
    assert asserts == []


@pytest.mark.parametrize("strategy", ["paper", "fast"])
def test_a_run_keeps_its_state_off_the_loop(strategy: str) -> None:
    """A run's state is one object of its own: the loop is left with its configuration and
    its lifecycle (the state, the stop), so nothing of one run is carried into a look at it."""
    rig = KinematicRig(TRIAL["initial_pose"])
    loop = make_loop(
        rig,
        TRIAL["reference_pose"],
        lambda_t=TRIAL["lambda_t"],
        lambda_r=TRIAL["lambda_r"],
        strategy=strategy,
    )
    before = set(vars(loop))
    result = loop.run()
    assert result.state == "converged", result.reason
    assert set(vars(loop)) == before
