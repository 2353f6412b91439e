"""Request and response models of the REST API (pydantic 2), a module per resource.

Units are in the field names (mm, deg, s, µm). Requests refuse unknown fields and
NaN/Infinity; ranges are validated here so that a bad request is a 422 that names the field,
never an error deep in the servo loop. Numbers and booleans are taken as JSON says them
(``Real``, ``Whole``, ``StrictBool``): "1" or true is not a number, 2.0 not a whole number.
"""

from __future__ import annotations

from server.api.schemas.base import (
    MAX_ID,
    Finite,
    Health,
    Matrix4,
    Page,
    Real,
    Request,
    Response,
    Vec3,
    Vec6,
    Whole,
)
from server.api.schemas.biopsies import (
    Biopsy,
    BiopsyAcquire,
    BiopsyQuality,
    Comparison,
    DistanceStats,
    ReferenceQuality,
)
from server.api.schemas.jobs import (
    MIN_CONTROL_STEP_S,
    MIN_GAIN,
    AdaptiveGainIn,
    Closeness,
    FeatureError,
    Gain,
    Job,
    JobSettings,
    RepositionRequest,
    Trace,
    TraceRow,
)
from server.api.schemas.patients import Patient, PatientCreate, Sample, SampleCreate, SampleUpdate
from server.api.schemas.remedies import AnyRemedy, CoverRemedy, Remedy
from server.api.schemas.rig import (
    AxisRoom,
    Devices,
    DeviceStatus,
    JogRequest,
    Mesh,
    NewSessionRequest,
    Placement,
    PlacementRequest,
    RobotPose,
    RobotStop,
    ScanGrid,
    SimSession,
)
from server.api.schemas.text import Label, Name, Notes, label, refuse_invisible
from server.api.schemas.tokens import AuditEvent, Token, TokenCreate, TokenCreated

__all__ = [
    "MAX_ID",
    "MIN_CONTROL_STEP_S",
    "MIN_GAIN",
    "AdaptiveGainIn",
    "AnyRemedy",
    "AuditEvent",
    "AxisRoom",
    "Biopsy",
    "BiopsyAcquire",
    "BiopsyQuality",
    "Closeness",
    "Comparison",
    "CoverRemedy",
    "DeviceStatus",
    "Devices",
    "DistanceStats",
    "FeatureError",
    "Finite",
    "Gain",
    "Health",
    "Job",
    "JobSettings",
    "JogRequest",
    "Label",
    "Matrix4",
    "Mesh",
    "Name",
    "NewSessionRequest",
    "Notes",
    "Page",
    "Patient",
    "PatientCreate",
    "Placement",
    "PlacementRequest",
    "Real",
    "ReferenceQuality",
    "Remedy",
    "RepositionRequest",
    "Request",
    "Response",
    "RobotPose",
    "RobotStop",
    "Sample",
    "SampleCreate",
    "SampleUpdate",
    "ScanGrid",
    "SimSession",
    "Token",
    "TokenCreate",
    "TokenCreated",
    "Trace",
    "TraceRow",
    "Vec3",
    "Vec6",
    "Whole",
    "label",
    "refuse_invisible",
]
