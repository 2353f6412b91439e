"""The trials of ``octservo demo`` (TABLE II's rows): a trials file's schema (table2.json's),
the built-in sets, and the samples a trial names (procedural ones or mesh files)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from server.data import TRIAL_SETS, trials_text
from server.devices.sim.artefacts import Artefacts
from server.devices.sim.change_specs import Change
from server.devices.sim.samples import (
    SAMPLE_NAMES,
    SampleMeshError,
    SampleModel,
    load_sample_mesh,
    procedural_sample,
)
from server.estimation.site import MAX_SITE_RADIUS_MM, MIN_SITE_RADIUS_MM, SiteRegion

Six = tuple[float, float, float, float, float, float]
#: The mesh files a trial's sample may name (load_sample_mesh reads them).
_MESH_SUFFIXES = frozenset({".stl", ".ply", ".obj"})
#: A trial's poses lie within this of the oct frame's origin (mm, the placement API's bound).
_PLACEABLE_MM = 50.0


class TrialSite(BaseModel):
    """A marked site of the trial's reference (issue 23): a disc in the scanner frame at the
    reference, which the registration is weighted to and whose TRE the trial reports."""

    model_config = ConfigDict(extra="forbid")

    center_mm: tuple[float, float] = Field(description="x, y in the oct frame at the reference")
    radius_mm: float = Field(ge=MIN_SITE_RADIUS_MM, le=MAX_SITE_RADIUS_MM)

    @field_validator("center_mm")
    @classmethod
    def _finite_centre(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("a site's centre must be finite")
        return v

    def region(self, *, weighted: bool = True) -> SiteRegion:
        return SiteRegion(center_mm=self.center_mm, radius_mm=self.radius_mm, weighted=weighted)


class Trial(BaseModel):
    """One row of a trials file (table2.json's schema). An unknown key is refused (a
    misspelt key would otherwise run another trial than the one written)."""

    model_config = ConfigDict(extra="forbid")

    test: int
    sample: str = Field(description="a procedural sample name or a mesh file (mm)")
    repositioned_sample: str | None = Field(
        default=None,
        description="the sample put back, when it changed since the reference: a procedural "
        "name or a mesh file in the REFERENCE mesh's coordinates (a material point keeps its "
        "coordinates)",
    )
    change: list[Change] | None = Field(
        default=None,
        description='how the sample put back changed, applied in order, e.g. [{"cut": '
        '{"fraction": 0.2, "side": "+x"}}, {"shrink": {"pct": 3}}] (server/devices/sim/changes.py)',
    )
    lambda_t: float = Field(gt=0)
    lambda_r: float = Field(gt=0)
    initial_pose: Six
    reference_pose: Six | None = None
    initial_error: Six | None = None
    final_error: Six | None = None
    tol_t_mm: float | None = Field(
        default=None,
        gt=0,
        description="this trial's |t| tolerance (mm; default: the method's; --tol-t-mm wins)",
    )
    tol_r_deg: float | None = Field(
        default=None,
        gt=0,
        description="this trial's |θu| tolerance (deg; default: the method's; --tol-r-deg wins)",
    )
    artefacts: Artefacts | None = Field(
        default=None,
        description='the put-back session\'s artefacts, e.g. {"fixed_lines": [{"depth_mm": 0.2, '
        '"db": 12.0}], "cover": {"kind": "coverslip", "z_mm": 1.5}, "mirror": true} '
        "(server/devices/sim/artefacts.py); the reference session stays without them",
    )
    site: TrialSite | None = Field(
        default=None,
        description='a marked site, {"center_mm": [x, y], "radius_mm": r} (oct frame at the '
        "reference): the registration is weighted to it and the trial reports its TRE",
    )
    # What the built-in files say for people, read and kept (not used by the run).
    reached_pose: Six | None = Field(default=None, description="the paper's reached pose")
    final_t_mean_std: tuple[float, float] | None = None
    final_r_mean_std: tuple[float, float] | None = None
    note: str | None = Field(default=None, description="free text for people")
    poses_of_table2_test: int | None = Field(
        default=None, description="the TABLE II test whose poses the trial takes"
    )

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            unknown = [k for k in data if k not in cls.model_fields]
            if unknown:
                which = f"trial {data['test']}" if "test" in data else "a trial"
                names = ", ".join(repr(k) for k in unknown)
                raise ValueError(
                    f"{which}: unknown key{'s' if len(unknown) > 1 else ''} {names}; "
                    f"the keys are: {', '.join(cls.model_fields)}"
                )
        return data

    @field_validator("sample", "repositioned_sample")
    @classmethod
    def _known_sample(cls, v: str | None) -> str | None:
        # Refused when the file is read: at run time the unknown name was a traceback after
        # the earlier trials had run.
        if v is None or _is_mesh(v) or v.replace(" ", "-") in SAMPLE_NAMES:
            return v
        raise ValueError(
            f"unknown sample {v!r}; name one of {', '.join(SAMPLE_NAMES)} or a mesh file "
            "(.stl, .ply, .obj)"
        )

    @field_validator("change", mode="before")
    @classmethod
    def _one_or_many(cls, v: Any) -> Any:
        return [v] if isinstance(v, dict) else v

    @field_validator("initial_pose", "reference_pose", "initial_error", "final_error")
    @classmethod
    def _finite(cls, v: Six | None) -> Six | None:
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("poses must be finite numbers")
        return v

    @field_validator("initial_pose", "reference_pose")
    @classmethod
    def _placeable(cls, v: Six | None) -> Six | None:
        """A pose the simulator can place, its translation bounded as ``POST
        /api/v1/sim/placement`` bounds it. A rotation θu of any norm is a rotation (a slab
        turned over end to end is written 208.85° about z, the same as 151.15° the other
        way), so only its finiteness is checked (``_finite``)."""
        if v is not None and any(abs(x) > _PLACEABLE_MM for x in v[:3]):
            raise ValueError(f"a pose's x, y, z must lie within ±{_PLACEABLE_MM:g} mm")
        return v

    @model_validator(mode="after")
    def _has_reference(self) -> Trial:
        if self.reference_pose is None and self.initial_error is None:
            raise ValueError(
                f"trial {self.test}: give reference_pose (where the reference was taken) or "
                "initial_error (the reference is then initial_pose + initial_error)"
            )
        return self

    def reference(self) -> Six:
        """Where the reference was taken: given, or initial_pose + initial_error (as printed)."""
        if self.reference_pose is not None:
            return self.reference_pose
        if self.initial_error is None:
            raise ValueError(f"trial {self.test}: give reference_pose or initial_error")
        t_x, t_y, t_z, r_x, r_y, r_z = (
            a + b for a, b in zip(self.initial_pose, self.initial_error, strict=True)
        )
        return t_x, t_y, t_z, r_x, r_y, r_z

    def samples(self) -> tuple[str, str]:
        """(reference sample, repositioned sample). The paper's test 10 ("degraded fly")
        compares an intact fly's reference with the degraded fly put back."""
        if self.repositioned_sample is not None:
            return self.sample, self.repositioned_sample
        if self.sample.replace(" ", "-") == "degraded-fly":
            return "fly", "degraded-fly"
        return self.sample, self.sample


class TrialsFile(BaseModel):
    model_config = ConfigDict(extra="ignore")
    trials: list[Trial]


def load_trials(path: str | Path | None = None, *, builtin: str = "paper") -> list[Trial]:
    """Trials from a file of table2.json's schema; when path is None, a built-in set: the
    paper's own (``paper``) or the changed samples (``changed``)."""
    if path is None:
        text = trials_text(builtin)
        source = TRIAL_SETS[builtin]
    else:
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ValueError(f"cannot read trials file {p}: {exc.strerror}") from None
        source = str(p)
    try:
        trials = TrialsFile.model_validate_json(text).trials
    except ValidationError as exc:
        raise ValueError(f"{source} is not a valid trials file:\n{_error_lines(exc)}") from None
    if not trials:
        raise ValueError(f'{source} has no trials: its "trials" list is empty')
    seen = [t.test for t in trials]
    twice = sorted({n for n in seen if seen.count(n) > 1})
    if twice:
        raise ValueError(
            f"{source}: test number{'s' if len(twice) > 1 else ''} {twice} used more than once;"
            " each trial needs its own (the results and --trials name trials by it)"
        )
    if path is not None:
        _meshes_exist(trials, base_dir=Path(path).parent, source=source)
    return trials


def _is_mesh(name: str) -> bool:
    return Path(name).suffix.lower() in _MESH_SUFFIXES


def _meshes_exist(trials: list[Trial], *, base_dir: Path, source: str) -> None:
    """Every mesh a trial names is a file that reads as a sample (as ``trial_sample``
    resolves it), checked before any trial runs: at run time it was a traceback."""
    for t in trials:
        for name in sorted({n for n in (t.sample, t.repositioned_sample) if n and _is_mesh(n)}):
            mesh = Path(name) if Path(name).is_absolute() else base_dir / name
            if not mesh.is_file():
                raise ValueError(
                    f"{source}: trial {t.test}'s sample {name!r} is not a file ({mesh}); "
                    "a relative mesh path is read from the trials file's folder"
                )
            try:
                load_sample_mesh(mesh, name=mesh.stem)
            except SampleMeshError as exc:
                raise ValueError(
                    f"{source}: trial {t.test}'s sample {name!r} cannot be used: {exc}"
                ) from None


def _error_lines(exc: ValidationError) -> str:
    """One line per error, ``trials.2.artefacts.cover: what is wrong`` (no echo of the
    input: a trial's whole text would drown the message)."""
    lines = []
    for err in exc.errors(include_url=False):
        where = ".".join(str(p) for p in err["loc"]) or "(the file)"
        lines.append(f"  {where}: {err['msg'].removeprefix('Value error, ')}")
    return "\n".join(lines)


def trial_sample(
    name: str, base_dir: Path | None, *, reference: SampleModel | None = None
) -> SampleModel:
    """A procedural sample or a mesh file; with ``reference``, the sample put back: a mesh
    file is then in the reference's coordinates and keeps the reference's true frame."""
    key = name.replace(" ", "-")
    if _is_mesh(name):
        path = Path(name) if base_dir is None or Path(name).is_absolute() else base_dir / name
        return load_sample_mesh(path, name=path.stem, reference=reference)
    return procedural_sample(key)
