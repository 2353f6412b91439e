"""Record a session: a wrapper ``OctScanner`` that writes every volume the scanner it wraps
acquires as ``NNNN.oct`` (ThorImage layout, ``write_oct_file``) before returning it, so that
``ReplayScanner`` can serve the folder again, volume for volume.
"""

from __future__ import annotations

import re
import threading
from pathlib import Path

from server.devices.files.octfile import DEFAULT_DB_WINDOW, write_oct_file
from server.devices.interfaces import DeviceError, DeviceState, OctScanner, RigClock, Volume

_NUMBERED = re.compile(r"^(\d+)\.oct$")


class RecordingScanner:
    """Acquires through ``inner`` and records each volume in ``folder`` (created if needed);
    numbering continues after the highest ``NNNN.oct`` already there, so a folder can collect
    several runs in order. Shares ``inner``'s name, grid, and rig clock."""

    def __init__(
        self,
        inner: OctScanner,
        *,
        folder: Path,
        db_window: tuple[float, float] = DEFAULT_DB_WINDOW,
        compress: bool = False,
    ) -> None:
        self.inner = inner
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DeviceError(f"cannot create the recording folder {self.folder}: {exc}") from None
        self.name: str = inner.name
        self.simulated: bool = inner.simulated
        self._db_window = db_window
        self._compress = compress
        self._lock = threading.Lock()
        numbers = [int(m[1]) for p in self.folder.iterdir() if (m := _NUMBERED.match(p.name))]
        self._next = max(numbers, default=-1) + 1
        self.recorded: list[Path] = []
        """The files this wrapper wrote, in order."""

    @property
    def clock(self) -> RigClock | None:
        """The wrapped scanner's rig clock (so the loop keeps the simulated time it keeps)."""
        return getattr(self.inner, "clock", None)

    @property
    def state(self) -> DeviceState:
        return self.inner.state

    @property
    def connected(self) -> bool:
        return self.inner.connected

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.inner.shape

    @property
    def voxel_size_um(self) -> tuple[float, float, float]:
        return self.inner.voxel_size_um

    def close(self) -> None:
        close = getattr(self.inner, "close", None)
        if callable(close):
            close()

    def acquire(self) -> Volume:
        volume = self.inner.acquire()
        with self._lock:
            path = self.folder / f"{self._next:04d}.oct"
            self._next += 1
            try:
                write_oct_file(path, volume, db_window=self._db_window, compress=self._compress)
            except OSError as exc:
                raise DeviceError(
                    f"recording {path.name} in {self.folder} failed ({exc}); free disk space "
                    "or record elsewhere"
                ) from None
            self.recorded.append(path)
        return volume
