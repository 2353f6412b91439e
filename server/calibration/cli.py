"""``octservo calibrate``: the hand-eye calibration of a rig file's rig, written back into it.

With ``--rig FILE`` the rig that file describes is connected (a real scanner without a
``[calibration]`` yet is allowed: this is how it gets one), calibrated, and its
``[calibration]`` table updated in place unless ``--no-write``. Without ``--rig`` the
simulated rig of ``--preset``/``--realism``/``--sample`` is calibrated and nothing is
written. ``--json PATH`` writes the result (``rotation_error_deg`` and
``translation_error_um`` against the simulator's truth, null on a real rig).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from server.devices.presets import PRESETS
from server.devices.sim.realism import REALISMS

#: OpenCV's solvers (``hand_eye.METHODS``; named here so that building the parser does not
#: import OpenCV).
HAND_EYE_METHODS = ("andreff", "daniilidis", "horaud", "park", "tsai")
#: Defaults measured to meet the issue's target (docs/deployment.md, "Hand-eye calibration").
DEFAULT_MOTIONS = 36
DEFAULT_STEP_DEG = 14.0
DEFAULT_STEP_MM = 0.2


def add_calibrate(sub: Any) -> None:
    """The ``calibrate`` subcommand on ``sub`` (the top-level subparsers)."""
    c = sub.add_parser(
        "calibrate",
        help="hand-eye calibration (T_oct_base) of a rig, written into its rig file",
        description="Move the hexapod through small motions about non-parallel axes, register "
        "the sample's C-scans onto the first one, solve AX = XB (OpenCV) and write T_oct_base "
        "into the rig file's [calibration] table (comments kept). The hexapod ends where it "
        "started.",
    )
    c.add_argument("--rig", default=None, metavar="FILE", help="the rig file (examples/*.toml)")
    c.add_argument("--json", default=None, metavar="PATH", help="write the result as JSON")
    c.add_argument("--no-write", action="store_true", help="leave the rig file as it is")
    c.add_argument("--motions", type=int, default=DEFAULT_MOTIONS, help="motions (poses - 1)")
    c.add_argument("--step-deg", type=float, default=DEFAULT_STEP_DEG, help="turn of a motion")
    c.add_argument(
        "--step-mm", type=float, default=DEFAULT_STEP_MM, help="pivot displacement of a motion"
    )
    c.add_argument("--method", choices=HAND_EYE_METHODS, default="park", help="OpenCV's solver")
    c.add_argument(
        "--preset", choices=sorted(PRESETS), default=None, help="without --rig: the scan grid"
    )
    c.add_argument("--realism", choices=REALISMS, default=None, help="without --rig: realism (rig)")
    c.add_argument("--sample", default=None, help="without --rig: the simulated sample (fly)")
    c.set_defaults(func=cmd_calibrate)


def _fail(message: str) -> int:
    print(f"octservo calibrate: {message}", file=sys.stderr)
    return 2


def cmd_calibrate(args: argparse.Namespace) -> int:
    from server.calibration.procedure import CalibrationFailed, run_calibration
    from server.calibration.rig_file import write_calibration
    from server.estimation.segmentation import SegmentationParams
    from server.rigs import (
        RigConnectError,
        RigFileError,
        connect_rig,
        load_rig_file,
        sim_rig_config,
    )

    if args.rig is not None:
        given = [f"--{k}" for k in ("preset", "realism", "sample") if getattr(args, k)]
        if given:
            return _fail(f"{', '.join(given)}: the rig file says these; edit it instead")
        try:
            config = load_rig_file(args.rig)
        except RigFileError as exc:
            return _fail(str(exc))
    else:
        config = sim_rig_config(
            preset=args.preset or "half",
            realism=args.realism or "rig",
            sample=args.sample or "fly",
        )
    try:
        rig = connect_rig(config, require_calibration=False)
    except RigConnectError as exc:
        return _fail(str(exc))

    def progress(done: int, total: int, what: str) -> None:
        print(f"[{done}/{total}] {what}", file=sys.stderr, flush=True)

    try:
        params = SegmentationParams.from_dict(rig.segmentation_defaults)
        result = run_calibration(
            rig,
            n_motions=args.motions,
            step_deg=args.step_deg,
            step_mm=args.step_mm,
            method=args.method,
            params=params,
            progress=progress,
        )
    except (CalibrationFailed, ValueError) as exc:
        return _fail(str(exc))
    finally:
        rig.close()

    out = result.to_json()
    out["rig_id"] = rig.rig_id
    out["rig_file"] = None if args.rig is None else str(Path(args.rig))
    written = False
    if args.rig is not None and not args.no_write:
        try:
            write_calibration(args.rig, result)
        except (OSError, ValueError) as exc:
            return _fail(f"calibrated, but the rig file was not updated: {exc}")
        written = True
    out["written"] = written
    summary = {k: out[k] for k in _SUMMARY}
    print(json.dumps(summary, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0


_SUMMARY = (
    "rig_id",
    "rotation_error_deg",
    "translation_error_um",
    "residual_um",
    "rotation_residual_deg",
    "n_motions",
    "rig_time_s",
    "written",
)
