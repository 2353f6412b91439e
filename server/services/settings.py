"""How `octservo serve` was started: one frozen object the app factory reads."""

from __future__ import annotations

import dataclasses
import importlib.metadata
from pathlib import Path

from server.devices.sim.rig import CalibrationError
from server.rigs.config import SIM_RIG_ID, RigConfig, sim_rig_config
from server.servo.safety import SafetyEnvelope

MiB = 1 << 20


def _version() -> str:
    # From the installed metadata rather than ``server.__version__``: a stale editable install
    # can leave ``server`` a namespace package whose ``__init__`` never runs.
    try:
        return importlib.metadata.version("octservo")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


VERSION = _version()
#: The demo's default: a hand-eye calibration 1° and 0.2 mm off.
DEFAULT_CALIBRATION_ERROR = CalibrationError(1.0, 0.2, seed=7)
#: The simulated rig's safety settings (its calibration error, 1°, is within their 2° bound).
DEFAULT_SAFETY = SafetyEnvelope()


@dataclasses.dataclass(frozen=True)
class Settings:
    """Configuration of one server process (one rig)."""

    data_dir: Path = Path("sessions")
    """Root of the sessions store (database, biopsies, uploaded meshes, admin token)."""
    database_url: str | None = None
    """SQLAlchemy URL; None: the embedded SQLite file in ``data_dir``."""
    store_url: str | None = None
    """fsspec URL of the lab's archive of biopsy files (``s3://bucket/prefix``); None: the
    data dir only (``server.store.archive``)."""
    preset: str = "half"
    """The simulated scanner's grid (``full``, ``half``, ``quarter``)."""
    sample: str = "fly"
    """The sample the simulated rig starts with."""
    realism: str = "rig"
    """The simulated scanner's realism level (SPEC §4): ``rig``, the hardest (speckle, lateral
    PSF, saturation, vibration, drift, the rig clock), or ``ideal``, kept for tests tuned on
    the first simulator."""
    seed: int | None = 0
    """Seed of the simulated rig (scanner noise, hexapod repeatability)."""
    realtime: bool = False
    """The simulated rig takes its acquisitions' and moves' time in real time (``serve
    --realtime``): the loop paced as on a real rig."""
    calibration_error: CalibrationError = DEFAULT_CALIBRATION_ERROR
    """How far the controller's hand-eye estimate is from the simulator's truth."""
    host: str = "127.0.0.1"
    """Where the API listens (for the login URL)."""
    port: int = 8000
    viser_port: int | None = 8080
    """Port of the viser scene, bound to 127.0.0.1; 0 picks a free one, None disables it."""
    max_json_bytes: int = 1 * MiB
    """Largest request body of a JSON route (a pose is a few hundred bytes)."""
    max_upload_bytes: int = 64 * MiB
    """Largest sample mesh upload."""
    idempotency_ttl_s: float = 24 * 3600.0
    """How long a POST's Idempotency-Key is remembered."""
    max_scene_points: int = 20_000
    """The live cloud shown in the viser scene is downsampled to at most this many points."""
    shutdown_timeout_s: float = 30.0
    """How long a shutdown waits for a stopped job's thread to end."""
    safety: SafetyEnvelope = DEFAULT_SAFETY
    """The simulated rig's safety envelope, largest step and calibration bound (without a
    rig file; a rig file's ``[safety]`` replaces it)."""
    rig: RigConfig | None = None
    """The rig file (``serve --rig FILE``); None: the implicit simulated rig ``sim`` built
    from ``preset``, ``sample``, ``realism``, ``seed``, ``realtime``, ``calibration_error`` and
    ``safety`` above (which a rig file replaces)."""

    def rig_config(self) -> RigConfig:
        """The rig this server drives: its rig file's, or the implicit simulated one."""
        if self.rig is not None:
            return self.rig
        ce = self.calibration_error
        return sim_rig_config(
            rig_id=SIM_RIG_ID,
            preset=self.preset,
            sample=self.sample,
            realism=self.realism,
            seed=self.seed,
            calibration_error_deg=ce.rotation_deg,
            calibration_error_mm=ce.translation_mm,
            calibration_error_seed=ce.seed,
            realtime=self.realtime,
            safety=self.safety,
        )

    @property
    def rig_id(self) -> str:
        return self.rig.rig_id if self.rig is not None else SIM_RIG_ID
