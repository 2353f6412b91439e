"""What a use case may use of the server: the parts one process holds (the API's
``AppContext`` is one; a test may build its own)."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

from server.rigs import Rig
from server.services.job_reads import JobReads
from server.services.meshes import MeshLibrary
from server.services.metrics import Metrics
from server.services.runner import JobRunner
from server.services.scene import LiveScene
from server.store.db import Database
from server.store.space import SpaceReserve
from server.store.writer import StoreWriter


class Context(Protocol):
    """The server's parts, as the use cases see them."""

    @property
    def db(self) -> Database: ...
    @property
    def rig(self) -> Rig: ...
    @property
    def runner(self) -> JobRunner: ...
    @property
    def jobs(self) -> JobReads: ...
    @property
    def writer(self) -> StoreWriter: ...
    @property
    def reserve(self) -> SpaceReserve: ...
    @property
    def metrics(self) -> Metrics: ...
    @property
    def meshes(self) -> MeshLibrary: ...
    @property
    def scene(self) -> LiveScene | None: ...
    @property
    def data_dir(self) -> Path: ...
