"""The simulator's controls: a person puts the sample back (at a pose, or at a random one,
changed or not), the scanner switched off and on again (a new session), and the sample meshes
users upload for it. Real devices have no simulator
(NotFound ``no-simulator``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from server.devices.sim.artefacts import Artefacts
from server.devices.sim.change_specs import Change
from server.devices.sim.rig import SimulatedRig
from server.devices.sim.samples import SampleMeshError, SampleModel, visible_margin_mm
from server.geometry.transforms import FloatArray, T_to_pose, pose_to_T
from server.rigs import Rig
from server.services.context import Context
from server.services.errors import Conflict, NotFound, Unprocessable
from server.services.meshes import MeshLibrary
from server.store import repository as repo


@dataclasses.dataclass(frozen=True)
class Placed:
    """Where the simulator put the sample: its truth, which the servo never sees."""

    sample: str
    T_oct_sample: FloatArray
    """The true pose set (4x4, mm)."""
    visible_margin_mm: float
    """Distance of the surface to the field of view's faces."""
    true_scale_change_pct: float | None
    """For a changed sample: how much its material grew (> 0) or shrank (< 0)."""
    session_brightness_db: float | None
    session_noise_floor_db: float | None
    artefacts: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The artefacts in force, as given (``{}``: none)."""

    @property
    def pose(self) -> FloatArray:
        """t (mm) then θu (deg), oct frame."""
        return T_to_pose(self.T_oct_sample)


def simulator(rig: Rig) -> SimulatedRig:
    """The rig's simulator; NotFound on a rig of real devices."""
    if rig.sim is None:
        raise NotFound(
            "the rig runs real devices: there is no simulator to control", kind="no-simulator"
        )
    return rig.sim


def sample_model(meshes: MeshLibrary, name: str) -> SampleModel:
    """A procedural sample or an uploaded mesh by name; Unprocessable when there is none."""
    try:
        return meshes.get(name)
    except KeyError:
        raise Unprocessable(
            f"unknown sample {name!r}; choose one of {', '.join(meshes.names())} "
            "or upload a mesh (POST /api/v1/sim/meshes)",
            kind="unknown-sample",
        ) from None
    except SampleMeshError as exc:
        raise Unprocessable(str(exc), kind="bad-mesh") from None


def place_sample(
    ctx: Context,
    *,
    actor: str,
    pose: Sequence[float] | None,
    seed: int | None = None,
    sample: str | None = None,
    change: Sequence[Change] | None = None,
    new_session: bool = True,
    artefacts: Artefacts | None = None,
) -> Placed:
    """Put the sample back at ``pose`` (t mm, θu deg, oct frame; None: a random pose drawn
    from ``seed``), ``sample`` (None: the one on the mount) changed by ``change``; the
    scanner starts a new session unless ``new_session`` is False. Unprocessable (the sample
    stays as it was) when the change leaves too little of it or it would leave the field of
    view, or when ``artefacts`` (None: keep those in force) are asked of an ``ideal``
    scanner; RigBusyError while the rig is busy. Audited."""
    sim = simulator(ctx.rig)
    if artefacts is not None and not artefacts.empty and sim.realism != "rig":
        raise Unprocessable(
            f"artefacts need the simulator at realism 'rig' (this rig runs {sim.realism!r}): "
            'set realism = "rig" in the rig file\'s [scanner.sim], or send no artefacts',
            kind="artefacts-need-rig",
        )
    # With a change and no sample named, the change applies to the current sample's reference.
    chosen = sample_model(ctx.meshes, sample) if sample is not None else None
    ctx.rig.try_claim("a sample placement")
    try:
        T, margin, model = _put(ctx, sim, pose=pose, seed=seed, chosen=chosen, change=change)
        if new_session:
            sim.new_session()
        if artefacts is not None:  # for the put-back session (the reference's had its own)
            sim.set_artefacts(artefacts)
    finally:
        ctx.rig.release()
    session = sim.scanner.session
    with ctx.db.session() as s:
        repo.audit(
            s,
            actor=actor,
            action="sim.placement",
            target="rig/0",
            detail={
                "sample": model.name,
                "pose": T_to_pose(T),
                "random": pose is None,
                "seed": seed,
                "change": [c.model_dump(exclude_none=True) for c in change or []],
                "new_session": new_session,
                "artefacts": None if artefacts is None else artefacts.as_given(),
            },
        )
    return Placed(
        sample=model.name,
        T_oct_sample=T,
        visible_margin_mm=margin,
        true_scale_change_pct=sim.true_scale_change_pct(),
        session_brightness_db=None if session is None else session.brightness_db,
        session_noise_floor_db=None if session is None else session.noise_floor_db,
        artefacts=sim.artefacts.as_given(),
    )


@dataclasses.dataclass(frozen=True)
class NewSession:
    """The simulated scanner's new session: what it shows (rig realism; None at ideal)."""

    brightness_db: float | None
    """Signal brightness, dB from nominal."""
    noise_floor_db: float | None
    """Noise floor, dB from nominal."""


def new_session(ctx: Context, *, actor: str, seed: int | None = None) -> NewSession:
    """The scanner switched off and on again, the sample where it lies (as a placement's
    ``new_session`` does, without moving it): at ``rig`` realism its brightness and noise
    floor drawn again (``seed``; default the rig's next session). RigBusyError while the rig
    is busy. Audited."""
    sim = simulator(ctx.rig)
    ctx.rig.try_claim("a new scanner session")
    try:
        sim.new_session(seed=seed)
    finally:
        ctx.rig.release()
    levels = sim.scanner.session
    out = NewSession(
        brightness_db=None if levels is None else levels.brightness_db,
        noise_floor_db=None if levels is None else levels.noise_floor_db,
    )
    with ctx.db.session() as s:
        repo.audit(
            s,
            actor=actor,
            action="sim.new_session",
            target="rig/0",
            detail={"seed": seed},
        )
    return out


def _put(
    ctx: Context,
    sim: SimulatedRig,
    *,
    pose: Sequence[float] | None,
    seed: int | None,
    chosen: SampleModel | None,
    change: Sequence[Change] | None,
) -> tuple[FloatArray, float, SampleModel]:
    """The placement itself (the rig claimed): the true pose set, the visible margin and the
    sample placed (the changed one, if changed); the previous sample and pose back on a
    refusal."""
    previous = (sim.sample, sim.T_platform_mesh.copy())
    try:
        if pose is None:
            T = sim.place_sample_randomly(seed=seed, sample=chosen, change=change)
        else:
            T = sim.place_sample(T_oct_sample=pose_to_T(pose), sample=chosen, change=change)
    except ValueError as exc:  # a change that leaves too little of the sample
        sim.set_sample(previous[0])
        sim.T_platform_mesh = previous[1]
        raise Unprocessable(
            f"the change cannot be applied: {exc}; ask for less", kind="bad-change"
        ) from None
    model, fov_mm = sim.sample, ctx.rig.preset.fov_mm
    margin = visible_margin_mm(model, T_oct_sample=T, fov_mm=fov_mm)
    if margin < 0:
        sim.set_sample(previous[0])
        sim.T_platform_mesh = previous[1]
        raise Unprocessable(
            f"the sample would leave the field of view by {-margin:.3f} mm; "
            "choose a pose closer to the middle (the FOV is "
            f"{' x '.join(f'{v:.2f}' for v in fov_mm)} mm)",
            kind="out-of-view",
        )
    return T, margin, model


def add_mesh(
    ctx: Context, *, actor: str, name: str, filename: str | None, data: bytes, kind: str
) -> SampleModel:
    """Add an uploaded sample mesh to the library (audited): Conflict when the name is
    taken, Unprocessable when it cannot be used."""
    simulator(ctx.rig)
    try:
        model = ctx.meshes.add(name=name, filename=filename or "", data=data, kind=kind)
    except FileExistsError as exc:
        raise Conflict(str(exc), kind="mesh-exists") from None
    except (SampleMeshError, ValueError) as exc:
        raise Unprocessable(str(exc), kind="bad-mesh") from None
    with ctx.db.session() as s:
        repo.audit(
            s,
            actor=actor,
            action="sim.mesh.upload",
            target=f"mesh/{model.name}",
            detail={"filename": filename, "bytes": len(data), "kind": kind},
        )
    return model


def mesh_extent_mm(model: SampleModel) -> list[float]:
    """The mesh's bounding box size (mm)."""
    V = np.asarray(model.mesh.vertices)
    return (V.max(axis=0) - V.min(axis=0)).tolist() if len(V) else [0.0, 0.0, 0.0]
