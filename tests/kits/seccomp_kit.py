"""The systemd unit's ``SystemCallFilter=`` without systemd: a seccomp filter of the same
system calls, put on a process before it execs (``python seccomp_kit.py UNIT -- ARGV``).

What the unit allows (``@system-service``, minus the ``~`` groups) is read from
``systemd-analyze syscall-filter``; the numbers from the kernel's x86-64 header. A call
outside it fails with ``SystemCallErrorNumber=`` (EPERM), a foreign architecture's kills the
process (``SystemCallArchitectures=native``): as systemd would run the service, short of
its namespaces. x86-64 Linux only (``unavailable`` says why not elsewhere).
"""

from __future__ import annotations

import ctypes
import os
import platform
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

UNISTD = Path("/usr/include/x86_64-linux-gnu/asm/unistd_64.h")
_AUDIT_ARCH_X86_64 = 0xC000003E
_RET_ALLOW, _RET_KILL, _RET_ERRNO = 0x7FFF0000, 0x80000000, 0x00050000
_PR_SET_NO_NEW_PRIVS, _PR_SET_SECCOMP, _SECCOMP_MODE_FILTER = 38, 22, 2


def unavailable() -> str | None:
    """Why the filter cannot be emulated here, or None."""
    if platform.system() != "Linux" or platform.machine() != "x86_64":
        return f"seccomp emulation is for x86-64 Linux (this is {platform.machine()})"
    if shutil.which("systemd-analyze") is None:
        return "systemd-analyze is not installed (apt-get install systemd)"
    if not UNISTD.exists():
        return f"{UNISTD} is missing (apt-get install linux-libc-dev)"
    return None


def _group(name: str, seen: set[str]) -> set[str]:
    out = subprocess.run(
        ["systemd-analyze", "syscall-filter", name], capture_output=True, text=True, check=True
    ).stdout
    calls: set[str] = set()
    for line in out.splitlines()[1:]:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("@"):
            if line not in seen:
                seen.add(line)
                calls |= _group(line, seen)
        else:
            calls.add(line)
    return calls


def allowed_calls(unit: Path) -> set[str]:
    """The system calls the unit's ``SystemCallFilter=`` lines leave allowed."""
    allowed: set[str] = set()
    for line in unit.read_text().splitlines():
        if not line.startswith("SystemCallFilter="):
            continue
        value = line.split("=", 1)[1]
        deny = value.startswith("~")
        names = value.lstrip("~").split()
        calls = set().union(*(_group(n, set()) if n.startswith("@") else {n} for n in names))
        allowed = allowed - calls if deny else allowed | calls
    return allowed


def _program(numbers: list[int]) -> bytes:
    def stmt(code: int, k: int) -> bytes:
        return struct.pack("HBBI", code, 0, 0, k)

    def jump(code: int, k: int, jt: int, jf: int) -> bytes:
        return struct.pack("HBBI", code, jt, jf, k)

    ld, jeq, jge, ret = 0x20, 0x15, 0x35, 0x06  # BPF_LD|W|ABS, BPF_JMP|JEQ|K, …|JGE|K, BPF_RET
    prog = [
        stmt(ld, 4),  # seccomp_data.arch
        jump(jeq, _AUDIT_ARCH_X86_64, 1, 0),
        stmt(ret, _RET_KILL),
        stmt(ld, 0),  # seccomp_data.nr
        jump(jge, 0x40000000, 0, 1),  # the x32 ABI: not native
        stmt(ret, _RET_ERRNO | 1),
    ]
    for nr in numbers:
        prog += [jump(jeq, nr, 0, 1), stmt(ret, _RET_ALLOW)]
    prog.append(stmt(ret, _RET_ERRNO | 1))  # EPERM
    return b"".join(prog)


def exec_filtered(unit: Path, argv: list[str]) -> None:
    """Replace this process by ``argv`` under the unit's system call filter."""
    table = {m[1]: int(m[2]) for m in re.finditer(r"#define __NR_(\w+) (\d+)", UNISTD.read_text())}
    numbers = sorted({table[c] for c in allowed_calls(unit) if c in table})
    code = ctypes.create_string_buffer(_program(numbers))

    class Prog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]

    prog = Prog(len(code.raw) // 8, ctypes.cast(code, ctypes.c_void_p))
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS)")
    if libc.prctl(_PR_SET_SECCOMP, _SECCOMP_MODE_FILTER, ctypes.byref(prog), 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_SECCOMP)")
    os.execv(argv[0], argv)


if __name__ == "__main__":
    sep = sys.argv.index("--")
    exec_filtered(Path(sys.argv[1]), sys.argv[sep + 1 :])
