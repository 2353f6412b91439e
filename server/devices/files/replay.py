"""A scanner that replays a folder of recorded C-scans (an ``OctScanner``), for recorded
sessions and tests: each ``acquire`` returns the next volume in file-name order (``0000.oct``,
``0001.oct``… as ``RecordingScanner`` writes them), in any format ``read_volume`` reads.

Time: a replay takes no real time, so it keeps a simulated rig clock and advances it by the
acquisition time each volume recorded (``metadata["acquisition_s"]``, a ThorImage
``ScanTime``), else by what the paper's scanner would take on that grid
(``ScanTiming.acquisition_s``: B-scans of A-scans at the line rate plus fly-back).
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy.typing as npt

from server.devices.clock import SimulatedClock
from server.devices.files.readers import is_volume_path, read_volume
from server.devices.interfaces import DeviceError, RigClock, Volume
from server.devices.lifecycle import Lifecycle, LifecycleDevice
from server.devices.sim.oct_model import TELESTO_II, ScanTiming


class ReplayScanner(LifecycleDevice):
    """Serves the volumes of ``folder`` in sorted order; with ``loop`` it starts over after
    the last, else it raises ``DeviceError`` ("no more recorded volumes in <folder>").

    Every volume must have the grid of the first (the loop's reference depends on it). Its
    ``state``: ``ready`` once the first volume is read, ``active`` while it reads one,
    ``disconnected`` once closed."""

    name: str = "replay"
    simulated: bool = True

    def __init__(
        self,
        *,
        folder: Path,
        loop: bool = False,
        clock: RigClock | None = None,
        timing: ScanTiming = TELESTO_II,
        db_window: tuple[float, float] | None = None,
        dtype: npt.DTypeLike | None = None,
    ) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DeviceError(
                f"replay folder {self.folder} does not exist; record one (RecordingScanner) "
                "or point [scanner.replay] folder at it"
            )
        self.files = sorted(p for p in self.folder.iterdir() if is_volume_path(p))
        if not self.files:
            raise DeviceError(
                f"no recorded volumes in {self.folder}; it needs .oct, .npy + .json, .nrrd "
                "files or OME-Zarr folders"
            )
        self.loop = loop
        self.timing = timing
        self.clock: RigClock = SimulatedClock() if clock is None else clock
        self._db_window, self._dtype = db_window, dtype
        """How a file's dB become counts (None: as it records, else ``read_volume``'s)."""
        self._lock = threading.Lock()
        self._next = 0
        self._life = Lifecycle(
            device="the replay scanner", not_ready="the replay scanner is closed"
        )
        # The grid comes from the first volume; it is served first, so read it only once.
        self._first: Volume | None = self._read(self.files[0])
        self._shape = self._first.shape
        self._voxel_size_um = self._first.voxel_size_um
        self._life.linked()  # its folder is there and its grid known: nothing to configure
        self._life.configured()

    @property
    def shape(self) -> tuple[int, int, int]:
        return self._shape

    @property
    def voxel_size_um(self) -> tuple[float, float, float]:
        return self._voxel_size_um

    @property
    def remaining(self) -> int:
        """Volumes left before the end (before starting over, with ``loop``)."""
        return len(self.files) - self._next

    def close(self) -> None:
        self._life.unlinked(forget=True)

    def acquire(self) -> Volume:
        """The next recorded volume (its recorded time and metadata, plus ``replayed_from``)."""
        with self._lock, self._life.activity():
            if self._next >= len(self.files):
                if not self.loop:
                    raise DeviceError(f"no more recorded volumes in {self.folder}")
                self._next = 0
            path = self.files[self._next]
            self._next += 1
            if self._first is not None and path == self.files[0]:
                volume, self._first = self._first, None
            else:
                volume = self._read(path)
        if volume.shape != self._shape or volume.voxel_size_um != self._voxel_size_um:
            raise DeviceError(
                f"{path.name} is a {volume.shape} grid of {volume.voxel_size_um} µm, but the "
                f"replay started with {self._shape} of {self._voxel_size_um} µm; record one "
                "session per folder"
            )
        self.clock.advance(self._acquisition_s(volume), cause="acquisition")
        return Volume(
            data=volume.data,
            voxel_size_um=volume.voxel_size_um,
            acquired_at=volume.acquired_at,
            metadata={
                **volume.metadata,
                "recorded_driver": volume.metadata.get("driver"),
                "driver": self.name,
                "simulated": True,
                "replayed_from": path.name,
            },
        )

    def _read(self, path: Path) -> Volume:
        return read_volume(path, db_window=self._db_window, dtype=self._dtype)

    def _acquisition_s(self, volume: Volume) -> float:
        recorded = volume.metadata.get("acquisition_s")
        if isinstance(recorded, int | float) and math.isfinite(recorded) and recorded >= 0:
            return float(recorded)
        return self.timing.acquisition_s(volume.shape)
