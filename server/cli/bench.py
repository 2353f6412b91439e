"""``octservo bench``: the simulator's, the pipeline's and the server's benchmarks (sim, pose,
pipeline, soak, api), one flag set for all of them, each flag saying which it serves."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from server.devices.sim.realism import REALISMS

if TYPE_CHECKING:
    from server.cli.subparsers import Subparsers


def _positive_int(spec: str) -> int:
    try:
        n = int(spec)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"a positive whole number, not {spec!r}")
    return n


def _fraction(spec: str) -> float:
    try:
        f = float(spec)
    except ValueError:
        f = -1.0
    if not 0.0 <= f <= 1.0:
        raise argparse.ArgumentTypeError(f"a fraction from 0 to 1, not {spec!r}")
    return f


def _bad_kinds(spec: str) -> list[str]:
    from server.bench.verdict import BAD_KINDS

    kinds = [k.strip() for k in spec.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in BAD_KINDS]
    if unknown or not kinds:
        raise argparse.ArgumentTypeError(
            f"--bad-kinds takes some of {', '.join(BAD_KINDS)}, not {spec!r}"
        )
    return kinds


def add_bench(sub: Subparsers, presets: list[str]) -> None:
    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument(
        "what",
        choices=["sim", "pose", "pipeline", "soak", "api", "estop"],
        help="sim: the OCT simulator; pose: the pipeline; pipeline: its compute against one "
        "numpy pass; soak: repositionings through the API; "
        "api: the server's latency while a job runs and is watched; estop: the e-stop's "
        "answer and halt under connection floods (a real serve)",
    )
    b.add_argument(
        "--preset",
        choices=presets,
        default=None,
        help="default: full (sim, pose, api), quarter (soak)",
    )
    b.add_argument("--runs", type=int, default=5, help="sim, pose: timed runs")
    b.add_argument(
        "--realism",
        choices=list(REALISMS),
        default="rig",
        help="sim, pipeline: the scanner's realism level (default rig, the hardest: lateral "
        "PSF, speckle, saturation, ...; ideal: the first model)",
    )
    b.add_argument(
        "--method", choices=["pca", "pca+icp"], default="pca", help="pipeline: the pose method"
    )
    b.add_argument("--json", default=None, metavar="PATH")
    _add_soak_flags(b)
    _add_api_flags(b)
    _add_estop_flags(b)
    b.set_defaults(func=run_bench)


def _add_soak_flags(b: argparse.ArgumentParser) -> None:
    b.add_argument("--rounds", type=_positive_int, default=100, help="soak: repositionings")
    b.add_argument("--seed", type=int, default=0, help="soak: placements, bad rounds, rig")
    b.add_argument(
        "--bad-fraction", type=_fraction, default=0.2, help="soak: share of bad-gain rounds"
    )
    b.add_argument(
        "--bad-kinds",
        type=_bad_kinds,
        default=None,
        help="soak: comma-separated bad requests to use in turn (default: all of them)",
    )
    b.add_argument(
        "--job-timeout-s", type=float, default=300.0, help="soak: a job not ended by then is lost"
    )
    b.add_argument(
        "--max-offset-mm", type=float, default=2.5, help="soak: placements' x, y range (±)"
    )
    b.add_argument(
        "--max-rotation-deg", type=float, default=15.0, help="soak: placements' turn (max)"
    )
    b.add_argument(
        "--max-growth-mb",
        type=float,
        default=100.0,
        help="soak: RSS growth after the warm-up rounds that fails the run",
    )


def _add_api_flags(b: argparse.ArgumentParser) -> None:
    b.add_argument("--sse-clients", type=_positive_int, default=20, help="api: SSE followers")
    b.add_argument("--rps", type=float, default=50.0, help="api: GET /jobs/{id} per second")
    b.add_argument("--baseline-s", type=float, default=20.0, help="api: the job alone, in all")
    b.add_argument("--load-s", type=float, default=30.0, help="api: the job under the load")
    b.add_argument(
        "--load-phases",
        type=_positive_int,
        default=3,
        help="api: load phases, each between two baseline phases (the seconds split evenly)",
    )
    b.add_argument(
        "--iterations",
        type=int,
        default=0,
        help="api: then run the job to this many iterations (RSS flat over them?)",
    )
    b.add_argument(
        "--realtime",
        action="store_true",
        help="api: the simulated rig takes its scans' and moves' time in real time, as a real "
        "rig (the loop waits on the rig); default: as fast as the simulator renders",
    )
    b.add_argument(
        "--client",
        choices=("raw", "threads"),
        default="raw",
        help="api: the load's client: raw asyncio streams, the SSE readers in a process of "
        "their own (default); threads: httpx, a thread per stream (a second opinion)",
    )
    b.add_argument(
        "--http",
        choices=("httptools", "serve"),
        default="httptools",
        help="api: the server's HTTP stack: uvicorn's httptools (default), or serve: the "
        "protocol and limits octservo serve runs (h11 with its connection caps)",
    )


def _add_estop_flags(b: argparse.ArgumentParser) -> None:
    b.add_argument(
        "--floods", type=_positive_int, default=3, help="estop: floods of each kind (a job each)"
    )
    b.add_argument(
        "--presses", type=_positive_int, default=6, help="estop: stops pressed under each flood"
    )
    b.add_argument(
        "--flood-connections", type=_positive_int, default=1000, help="estop: each flood's"
    )


def run_bench(args: argparse.Namespace) -> int:
    from server.bench import pipeline as bench

    if args.what == "soak":
        return _run_soak(args)
    if args.what == "api":
        return _run_bench_api(args)
    if args.what == "estop":
        return _run_bench_estop(args)
    preset = args.preset or "full"
    if args.what == "sim":
        result = bench.bench_sim(preset=preset, runs=args.runs, seed=0, realism=args.realism)
    elif args.what == "pose":
        result = bench.bench_pose(preset=preset, runs=args.runs)
    elif args.what == "pipeline":
        result = bench.bench_pipeline(
            preset=preset, method=args.method, runs=args.runs, realism=args.realism
        )
    else:  # pragma: no cover - argparse restricts the choices
        raise AssertionError(args.what)
    print(json.dumps(result, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


def _run_soak(args: argparse.Namespace) -> int:
    from server.bench import soak as bench_soak
    from server.bench.report import format_table, write_json
    from server.bench.verdict import BAD_KINDS, SoakRow, error_norms, outcome

    def progress(row: SoakRow) -> None:
        n = error_norms(row.true_error)
        true = "" if n is None else f" true {n['t_mm'] * 1000:7.1f} µm {n['r_deg']:6.3f}°"
        print(
            f"  round {row.round:3d} {row.kind:14s} {outcome(row):9s}"
            f" {row.iterations or 0:4d} it{true} {row.rss_mb or 0:6.0f} MB"
            + (f"  {row.verdict}: {row.why}" if row.verdict not in ("ok", None) else ""),
            file=sys.stderr,
            flush=True,
        )

    doc = bench_soak.run_soak(
        rounds=args.rounds,
        seed=args.seed,
        bad_fraction=args.bad_fraction,
        preset=args.preset or "quarter",
        bad_kinds=args.bad_kinds or tuple(BAD_KINDS),
        job_timeout_s=args.job_timeout_s,
        max_growth_mb=args.max_growth_mb,
        max_offset_mm=args.max_offset_mm,
        max_rotation_deg=args.max_rotation_deg,
        progress=progress,
    )
    print(format_table(doc))
    if args.json:
        write_json(args.json, doc)
    return 0 if doc["ok"] else 1


def _run_bench_api(args: argparse.Namespace) -> int:
    from server.bench.api import run_bench_api
    from server.bench.api_report import summary
    from server.bench.report import write_json

    doc = run_bench_api(
        preset=args.preset or "full",
        sse_clients=args.sse_clients,
        rps=args.rps,
        baseline_s=args.baseline_s,
        load_s=args.load_s,
        rounds=args.load_phases,
        iterations=args.iterations,
        seed=args.seed,
        realtime=args.realtime,
        client=args.client,
        http=args.http,
        progress=lambda m: print(f"  {m}", file=sys.stderr, flush=True),
    )
    shown = {k: v for k, v in doc.items() if k != "machine"}
    print(json.dumps(shown, indent=1))
    print(summary(doc))
    if args.json:
        write_json(args.json, doc)
    return 0 if doc["ok"] else 1


def _run_bench_estop(args: argparse.Namespace) -> int:
    from server.bench.estop import run_bench_estop, summary
    from server.bench.report import write_json

    doc = run_bench_estop(
        rounds=args.floods,
        presses=args.presses,
        flood_n=args.flood_connections,
        progress=lambda m: print(f"  {m}", file=sys.stderr, flush=True),
    )
    print(summary(doc))
    if args.json:
        write_json(args.json, doc)
    return 0 if doc["all_answered_200"] and doc["every_job_stopped"] else 1
