"""The live 3D scene (viser, on its own port, bound to loopback, answering only the app's
``/viewer/`` proxy: see ``viser_guard``): the reference cloud and the
live cloud in two colours, the reference and current sample frames, the OCT field of view
and the platform, all in the ``oct`` frame (mm; z points down into the sample).

Everything shown comes from what the controller knows (its estimates, its hand-eye
calibration and the hexapod's reported pose), never from the simulator's ground truth.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading

import numpy as np
import numpy.typing as npt
import viser
from scipy.spatial.transform import Rotation

from server.geometry.transforms import FloatArray
from server.services import viser_guard

log = logging.getLogger("octservo.api")

REFERENCE_RGB = (40, 140, 255)
LIVE_RGB = (255, 120, 30)
PLATFORM_SIZE_MM = (40.0, 40.0, 5.0)
"""The platform plate (its top is the platform frame's plane z = 0)."""


def _wxyz(T: FloatArray) -> npt.NDArray[np.float64]:
    return Rotation.from_matrix(T[:3, :3]).as_quat(scalar_first=True)


def downsample(points: npt.ArrayLike, max_points: int) -> npt.NDArray[np.float32]:
    """Every k-th point, so that at most ``max_points`` remain (cheap and deterministic)."""
    P = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(P) > max_points:
        P = P[:: int(np.ceil(len(P) / max_points))]
    return P


#: Where the camera stands relative to what it looks at, in radii of it: above (-z is up in
#: the oct frame) and to one side, so the sample's relief shows.
CAMERA_OFFSET = np.array([-0.9, -1.3, -1.9])
#: Points large enough to read as a surface at the framed distance.
CLOUD_POINT_SIZE_MM = 0.035


class LiveScene:
    """A viser server and the handles of what it shows. Thread-safe (the job's worker thread
    updates it while requests may replace the reference)."""

    def __init__(
        self,
        *,
        port: int,
        fov_mm: tuple[float, float, float],
        max_points: int = 20_000,
        host: str = "127.0.0.1",
    ) -> None:
        viser_guard.install()  # viser's port answers only the /viewer/ proxy
        # viser prints its own "HTTP http://host:port" box whatever ``verbose`` says; that
        # address answers 403 to a browser (the console's /viewer/ proxy is the way in), so
        # the box is kept off the terminal and the log says where the 3D view is.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, label="octservo", verbose=False)
        log.info("3D view on %s:%d, seen through the console's /viewer/", host, self.port)
        try:
            viser_guard.check_guarded(self.port, host=host)
        except (OSError, viser_guard.ViserGuardError):
            self.server.stop()
            raise
        self.max_points = max_points
        self._lock = threading.Lock()
        self.updates = 0
        """Live updates shown so far (for tests and diagnostics)."""
        scene = self.server.scene
        scene.set_up_direction("-z")  # the oct frame's z points down, into the sample
        fov = np.asarray(fov_mm, dtype=np.float64)
        scene.add_box(
            "/oct/fov",
            color=(200, 200, 200),
            dimensions=tuple(fov),
            wireframe=True,
            position=tuple(fov / 2),
        )
        scene.add_frame("/oct/frame", axes_length=1.0, axes_radius=0.02)
        self._platform = scene.add_box(
            "/platform",
            color=(90, 90, 100),
            dimensions=PLATFORM_SIZE_MM,
            opacity=0.35,
            visible=False,
        )
        self._reference = scene.add_point_cloud(
            "/reference/cloud",
            np.zeros((1, 3), np.float32),
            colors=REFERENCE_RGB,
            point_size=CLOUD_POINT_SIZE_MM,
            visible=False,
        )
        self._reference_frame = scene.add_frame(
            "/reference/frame", axes_length=1.0, axes_radius=0.03, visible=False
        )
        self._live = scene.add_point_cloud(
            "/live/cloud",
            np.zeros((1, 3), np.float32),
            colors=LIVE_RGB,
            point_size=CLOUD_POINT_SIZE_MM,
            visible=False,
        )
        self._live_frame = scene.add_frame(
            "/live/frame", axes_length=0.8, axes_radius=0.02, visible=False
        )
        self.frame_camera(fov / 2, radius_mm=float(np.max(fov)) / 2)

    def frame_camera(
        self, centre_mm: npt.ArrayLike, *, radius_mm: float, move_clients: bool = False
    ) -> None:
        """Aim the camera (new viewers, and "Reset View") at ``centre_mm`` from above and
        to one side (the oct frame's -z is up), far enough to see ``radius_mm`` around it;
        ``move_clients`` also turns the connected viewers' cameras there."""
        c = np.asarray(centre_mm, dtype=np.float64)
        eye = c + max(radius_mm, 0.5) * CAMERA_OFFSET
        self.server.initial_camera.look_at = tuple(c)
        self.server.initial_camera.position = tuple(eye)
        if move_clients:
            for client in self.server.get_clients().values():
                client.camera.look_at = tuple(c)
                client.camera.position = tuple(eye)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def upstream_headers(self) -> dict[str, str]:
        """What the proxy must send viser (its per-process secret; never to a browser)."""
        return {viser_guard.UPSTREAM_HEADER: viser_guard.SECRET}

    def show_reference(self, points_mm: npt.ArrayLike, T_oct_sample: npt.ArrayLike) -> None:
        T = np.asarray(T_oct_sample, dtype=np.float64)
        with self._lock:
            self._reference.points = downsample(points_mm, self.max_points)
            self._reference.visible = True
            self._reference_frame.wxyz = _wxyz(T)
            self._reference_frame.position = T[:3, 3]
            self._reference_frame.visible = True
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if len(pts):  # a new reference: every viewer looks at its cloud
            radius = float(np.max(np.ptp(pts, axis=0))) / 2
            self.frame_camera(pts.mean(axis=0), radius_mm=radius * 1.3, move_clients=True)

    def show_platform(self, T_oct_platform: npt.ArrayLike) -> None:
        T = np.asarray(T_oct_platform, dtype=np.float64)
        # The plate's centre lies half its thickness below its top (platform -z).
        centre = T[:3, 3] - T[:3, 2] * PLATFORM_SIZE_MM[2] / 2
        with self._lock:
            self._platform.wxyz = _wxyz(T)
            self._platform.position = centre
            self._platform.visible = True

    def show_live(
        self,
        points_mm: npt.ArrayLike,
        T_oct_sample: npt.ArrayLike,
        *,
        T_oct_platform: npt.ArrayLike | None = None,
    ) -> None:
        """One iteration: the current cloud and frame (and the platform where it now is)."""
        T = np.asarray(T_oct_sample, dtype=np.float64)
        pts = downsample(points_mm, self.max_points)
        with self._lock:
            if len(pts):
                self._live.points = pts
                self._live.visible = True
            if np.all(np.isfinite(T)):
                self._live_frame.wxyz = _wxyz(T)
                self._live_frame.position = T[:3, 3]
                self._live_frame.visible = True
            self.updates += 1
        if T_oct_platform is not None:
            self.show_platform(T_oct_platform)

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception:  # stopping is best effort at shutdown
            log.warning("the viser server did not stop cleanly", exc_info=True)
