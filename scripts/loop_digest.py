"""The servo loop's behaviour on the demo, whatever this machine's speed: for a refactoring that
must change nothing (issue 25), run it on the code before and after and compare.

The simulated rig's clock advances by the measured compute of each iteration, so two runs of
one seed differ a little (an iteration more or less, a trial on the edge of a verdict). Here
the clock's compute share is fixed (0.05 s per estimate and per control), and each trial's
state, reason, iterations, rig time, follow-up pose and every record's values are written out;
``compare`` says whether two such files agree (to 1e-9: ICP's parallel sums differ by ~1e-12
from run to run of the same code). Run from the repository root of the code to measure:

    python scripts/loop_digest.py run --strategy fast before.json
    python scripts/loop_digest.py compare before.json after.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

#: Record fields compared as numbers (arrays or scalars; None where a method has none).
FIELDS = (
    "T_oct_sample",
    "error",
    "move_translation_mm",
    "move_rotation_deg",
    "robot_q",
    "step_scale",
    "innovation_mm",
    "innovation_deg",
    "icp_fitness",
    "n_points",
)
#: Record fields compared as they are.
FLAGS = ("rejected", "reanchored", "pattern", "bringing_in", "failed_scan", "touches_fov_border")


def run(strategy: str, method: str, dest: Path) -> None:
    sys.path.insert(0, str(Path.cwd()))
    import server.servo.loop as loop_module
    from server.cli import main

    # The loop's name for the compute share (``_compute_s`` before issue 25's steps).
    name = "_compute_s" if hasattr(loop_module, "_compute_s") else "compute_s"
    setattr(loop_module, name, lambda timings: 0.05)
    trials: list[dict[str, Any]] = []
    run_loop = loop_module.ServoLoop.run

    def digest(self: Any) -> Any:
        records: list[Any] = []
        self.subscribe(records.append)
        result = run_loop(self)
        follow = result.followup_estimate
        trials.append(
            {
                "state": result.state,
                "reason": result.reason,
                "iterations": result.iterations,
                "rig_time_s": result.rig_time_s,
                "followup": None if follow is None else follow.T_oct_sample.tolist(),
                "records": [
                    {
                        **{f: _plain(getattr(r, f)) for f in FIELDS},
                        **{f: getattr(r, f) for f in FLAGS},
                        "timings": sorted(r.timings_s),
                        "rig_time_s": r.rig_time_s,
                    }
                    for r in records
                ],
            }
        )
        return result

    loop_module.ServoLoop.run = digest  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as tmp:
        args = ["demo", "--trials", "paper", "--preset", "half", "--strategy", strategy]
        main([*args, "--method", method, "--json", str(Path(tmp) / "demo.json")])
    dest.write_text(json.dumps(trials, indent=1))


def compare(a_path: Path, b_path: Path, *, tol: float = 1e-9) -> bool:
    a, b = json.loads(a_path.read_text()), json.loads(b_path.read_text())
    same, worst_all = len(a) == len(b), 0.0
    for i, (x, y) in enumerate(zip(a, b, strict=False), start=1):
        ok = all(x[k] == y[k] for k in ("state", "reason", "iterations"))
        ok = ok and abs(x["rig_time_s"] - y["rig_time_s"]) < 1e-6
        ok = ok and len(x["records"]) == len(y["records"])
        worst = _diff(x["followup"], y["followup"])
        for rx, ry in zip(x["records"], y["records"], strict=False):
            ok = ok and all(rx[f] == ry[f] for f in (*FLAGS, "timings"))
            worst = max([worst, abs(rx["rig_time_s"] - ry["rig_time_s"])])
            worst = max([worst, *(_diff(rx[f], ry[f]) for f in FIELDS)])
        ok = ok and worst <= tol
        same, worst_all = same and ok, max(worst_all, worst)
        print(
            f"trial {i:2d}: {x['state']}/{y['state']}, {x['iterations']}/{y['iterations']} "
            f"iterations, rig {x['rig_time_s']:.3f}/{y['rig_time_s']:.3f} s, "
            f"largest difference {worst:.1e}{'' if ok else '  DIFFERS'}"
        )
    print(f"{'the same' if same else 'DIFFERENT'} (largest difference {worst_all:.1e})")
    return same


def _plain(value: Any) -> Any:
    return np.asarray(value, float).tolist() if isinstance(value, np.ndarray) else value


def _diff(u: Any, v: Any) -> float:
    if u is None or v is None:
        return 0.0 if u is None and v is None else float("inf")
    return float(np.max(np.abs(np.asarray(u, float) - np.asarray(v, float))))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run")
    p_run.add_argument("--strategy", default="fast", choices=["paper", "fast"])
    p_run.add_argument("--method", default="pca+icp", choices=["pca", "pca+icp"])
    p_run.add_argument("dest", type=Path)
    p_cmp = sub.add_parser("compare")
    p_cmp.add_argument("a", type=Path)
    p_cmp.add_argument("b", type=Path)
    ns = parser.parse_args()
    if ns.command == "run":
        run(ns.strategy, ns.method, ns.dest)
    else:
        sys.exit(0 if compare(ns.a, ns.b) else 1)
