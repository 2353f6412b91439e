"""The GCS 2.0 words the loopback emulator (``emulator.py``) speaks: its identity, the command
and parameter lists it answers ``HLP?`` and ``HPA?`` with, the form of an answer, the parsing of
a command's arguments, and the error a refused command leaves for ``ERR?`` (``GcsError``)."""

from __future__ import annotations

import numpy as np

AXES: tuple[str, ...] = ("X", "Y", "Z", "U", "V", "W")
PIVOT_AXES: tuple[str, ...] = ("R", "S", "T")
IDN = "octservo GCS emulator, C-887, EMU-0001, 0.1.0"
CODEPAGE = "cp1252"  # PI controllers' character set (#7 answers 0xB1 / 0xB0 in it)
COMMANDS_HELP = (  # what HLP? lists (pipython derives its Has...() from it)
    "#5 Request Motion Status",
    "#7 Request Controller Ready Status",
    "#8 Query Macro Running",
    "#24 Stop All Axes",
    "*IDN? Get Device Identification",
    "CST? Get Assignment Of Stages",
    "CSV? Get Current Syntax Version",
    "ERR? Get Error Number",
    "FRF [{<AxisID>}] Reference",
    "FRF? [{<AxisID>}] Get Referencing Result",
    "HLP? Get List Of Available Commands",
    "HLT [{<AxisID>}] Halt Motion Smoothly",
    "HPA? Get List Of Available Parameters",
    "MOV {<AxisID> <Position>} Set Target Position",
    "MOV? [{<AxisID>}] Get Target Position",
    "MVR {<AxisID> <Distance>} Move Relative",
    "ONT? [{<AxisID>}] Get On Target State",
    "POS? [{<AxisID>}] Get Real Position",
    "SAI? [ALL] Get List Of Current Axis Identifiers",
    "SPI {<PivotCoord> <Position>} Set Pivot Point",
    "SPI? [{<PivotCoord>}] Get Pivot Point",
    "STP Stop All Axes",
    "SVO {<AxisID> <ServoState>} Set Servo Mode",
    "SVO? [{<AxisID>}] Get Servo Mode",
    "TMN? [{<AxisID>}] Get Minimum Commandable Position",
    "TMX? [{<AxisID>}] Get Maximum Commandable Position",
    "VER? Get Versions",
    "VLS <SystemVelocity> Set System Velocity",
    "VLS? Get System Velocity",
)
PARAMETERS = (  # HPA?: id = item count, type, group, name (enough for pipython's paramconv)
    "0x19001500=\t1\t1\tFLOAT\tgeometry\tDefault pivot point R",
    "0x19001501=\t1\t1\tFLOAT\tgeometry\tDefault pivot point S",
    "0x19001502=\t1\t1\tFLOAT\tgeometry\tDefault pivot point T",
)


class GcsError(Exception):
    """A refused command: its GCS error code goes to ERR?."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


def lines(items: list[str]) -> str:
    """A GCS answer: lines joined by ' \\n', ended by a bare LF."""
    return " \n".join(items) + "\n"


def axis_index(name: str) -> int:
    try:
        return AXES.index(name.upper())
    except ValueError:
        raise GcsError(15) from None


def axis_indices(args: list[str]) -> list[int]:
    return [axis_index(a) for a in args] if args else list(range(6))


def pivot_index(name: str) -> int:
    n = name.upper()
    if n in PIVOT_AXES:
        return PIVOT_AXES.index(n)
    if n in AXES[:3]:  # older firmware names the pivot coordinates X, Y, Z
        return AXES.index(n)
    raise GcsError(15)


def pairs(args: list[str]) -> list[tuple[str, str]]:
    if not args or len(args) % 2:
        raise GcsError(1)
    return list(zip(args[::2], args[1::2], strict=True))


def number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise GcsError(1) from None
    if not np.isfinite(value):
        raise GcsError(1)
    return value


#: The queries whose answer never changes (the controller's identity, its lists).
FIXED_ANSWERS = {
    "*IDN?": IDN + "\n",
    "CSV?": "2.0\n",
    "VER?": "emulator: octservo GCS emulator 0.1.0\n",
    "HLP?": lines(["The following commands are available:", *COMMANDS_HELP, "end of help"]),
    "HPA?": lines(["The following parameters are valid:", *PARAMETERS, "end of help"]),
    "SAI?": lines(list(AXES)),
}
