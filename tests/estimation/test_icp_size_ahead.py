"""The size fit's steps begun on the pool's other thread (``icp_size._Ahead``, issue 27): the
similarity fit and the residual map at the rigid pose, used only where the serial path would
compute them from the same inputs, so the pose and every figure are the serial path's to the
bit: an unchanged sample (the map begun ahead is used), a shrunk one (a size applied: the
map is made again at the fitted pose) and one flattened along its thickness (the anisotropic
fit's result: the similarity fit begun ahead is not used)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.estimation import icp_size
from server.estimation.icp import IcpResult, ReferenceModel, SourceClouds
from server.estimation.icp_pose import refine_pose
from server.geometry.transforms import FloatArray, apply_T, make_T
from tests.estimation.test_icp_aniso import _mesa, _scaled


def _same(a: IcpResult, b: IcpResult) -> None:
    for f in dataclasses.fields(IcpResult):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert np.array_equal(x, y), f.name
        else:
            assert x == y or (x != x and y != y), f.name  # NaN == NaN here


@pytest.mark.parametrize(
    ("pct", "maps"), [((0.0, 0.0, 0.0), 1), ((-3.0, -3.0, -3.0), 2), ((0.0, 0.0, -6.0), 2)]
)
def test_the_steps_begun_ahead_give_the_serial_answer(
    monkeypatch: pytest.MonkeyPatch, pct: tuple[float, float, float], maps: int
) -> None:
    ref = _mesa(1.6, 1.0, dome_mm=0.3, wall_mm=0.3)
    reference = ReferenceModel(ref)
    E = reference.T_oct_sample[:3, :3]
    rng = np.random.default_rng(3)
    cur = _scaled(ref, E, pct) + rng.normal(scale=0.002, size=ref.shape)
    T_move = make_T(
        Rotation.from_euler("xyz", [0.5, 0.3, -2.0], degrees=True).as_matrix(), [0.02, 0.01, 0.0]
    )
    cur = apply_T(T_move, cur)
    T_start = T_move @ reference.T_oct_sample
    answers: list[tuple[FloatArray, IcpResult]] = []
    calls: list[int] = []
    deformation = icp_size.with_deformation
    for workers in (1, 2):
        count = [0]

        def counted(
            reference: ReferenceModel,
            source: SourceClouds,
            res: IcpResult,
            _count: list[int] = count,
        ) -> IcpResult:
            _count[0] += 1
            return deformation(reference, source, res)

        monkeypatch.setattr(icp_size, "default_workers", lambda w=workers: w)
        monkeypatch.setattr(icp_size, "with_deformation", counted)
        answers.append(refine_pose(reference, cur, T_pca=T_start, T_previous=T_start))
        calls.append(count[0])
    (T_serial, serial), (T_ahead, ahead) = answers
    assert np.array_equal(T_serial, T_ahead)
    _same(serial, ahead)
    # Serially one map; ahead, the one begun at the rigid pose, and another where a size or
    # a layer moved the fit off it.
    assert calls == [1, maps], (calls, serial.scale_change_pct, serial.scale_change_axes_pct)
    # The flattened one is the anisotropic fit's; the others the similarity fit's.
    assert (serial.scale_change_axes_pct is not None) == (pct[2] != pct[0])
