"""The `octservo` command line: serve, token, demo, bench, calibrate (one ``_add_X`` or block of
``build_parser`` per subcommand)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from server.calibration.cli import add_calibrate
from server.devices.presets import PRESETS
from server.devices.sim.realism import REALISMS

if TYPE_CHECKING:
    from server.services.settings import Settings
    from server.store.lease import RigLease

METHODS = ("pca", "pca+icp")


def _parse_trials(spec: str) -> list[int] | str:
    """A built-in set's name (``paper``, ``changed``) or test numbers of the trials file."""
    from server.data import TRIAL_SETS

    if spec in TRIAL_SETS:
        return spec
    try:
        return [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--trials takes {' or '.join(map(repr, TRIAL_SETS))} or test numbers like "
            f"1,2,10, not {spec!r}"
        ) from None


#: ``serve`` flags that describe the simulated rig: with ``--rig`` the file says these, and
#: giving one too is refused (two sources for one setting; edit the file instead).
SIM_FLAGS = {
    "preset": "--preset",
    "realism": "--realism",
    "sample": "--sample",
    "realtime": "--realtime",
}


def _serve_settings(args: argparse.Namespace) -> tuple[Settings | None, str | None]:
    """The server's settings from the flags and ``--rig``; or None and why not."""
    from server.rigs import RigFileError, load_rig_file
    from server.services.settings import Settings

    rig = None
    if args.rig is not None:
        given = [flag for dest, flag in SIM_FLAGS.items() if getattr(args, dest) is not None]
        if given:
            return None, (
                f"{', '.join(given)} and --rig both describe the rig: set "
                f"{'them' if len(given) > 1 else 'it'} in the rig file's [scanner] table "
                "(preset; realism, sample and realtime in [scanner.sim]) or leave --rig out"
            )
        try:
            rig = load_rig_file(args.rig)
        except RigFileError as exc:
            return None, str(exc)
    settings = Settings(
        data_dir=Path(args.data_dir),
        preset=args.preset or "half",
        sample=args.sample or "fly",
        host=args.host,
        port=args.port,
        viser_port=None if args.no_viser else args.viser_port,
        realism=args.realism or "rig",
        realtime=bool(args.realtime),
        rig=rig,
        database_url=args.database_url or None,
        store_url=args.store_url or None,
    )
    if args.rig_id:
        return _with_rig_id(settings, args.rig_id)
    return settings, None


def _with_rig_id(settings: Settings, rig_id: str) -> tuple[Settings | None, str | None]:
    """``--rig-id``: this rig's id instead of its file's ``[rig] id`` (or ``sim``)."""
    import dataclasses
    import re

    from server.rigs.config import RIG_ID_PATTERN

    if not re.fullmatch(RIG_ID_PATTERN.strip("^$"), rig_id):
        return None, f"--rig-id {rig_id!r}: a rig id is 1-40 of a-z, 0-9 and '-'"
    config = settings.rig_config()
    config = config.model_copy(update={"rig": config.rig.model_copy(update={"id": rig_id})})
    return dataclasses.replace(settings, rig=config), None


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.api.app import ADMIN_TOKEN_FILE, bootstrap_admin_token, create_app
    from server.rigs import RigConnectError, connect_rig

    os.umask(0o077)  # what the server creates is its user's alone (the store insists too)
    settings, why_not = _serve_settings(args)
    if settings is None:
        print(f"octservo serve: {why_not}", file=sys.stderr)
        return 2
    from server.store.faults import storage_fault
    from server.store.space import check_writable

    def unwritable(why: str) -> int:
        print(
            f"octservo serve: the data dir {settings.data_dir} is not writable ({why}); "
            "choose another with --data-dir or fix its permissions",
            file=sys.stderr,
        )
        return 2

    why = check_writable(settings.data_dir)
    if why is not None:
        return unwritable(why)
    from server.store.health import lab_problem

    why = lab_problem(database_url=settings.database_url, store_url=settings.store_url)
    if why is not None:
        print(f"octservo serve: {why}", file=sys.stderr)
        return 2
    try:
        secret = bootstrap_admin_token(settings)
    except Exception as exc:  # e.g. a database file that is read-only in a writable dir
        fault = storage_fault(exc)
        if fault is None:
            raise
        return unwritable(fault.summary)
    config = settings.rig_config()
    lease = _take_rig_lease(settings, port=args.port)
    if isinstance(lease, str):
        print(f"octservo serve: {lease}", file=sys.stderr)
        return 2
    try:  # before anything listens: a device that cannot be reached is said in one line
        rig = connect_rig(config, data_dir=settings.data_dir)
    except RigConnectError as exc:
        lease.release()
        print(f"octservo serve: {exc}", file=sys.stderr)
        return 2
    from server.estimation.kernels import warm_up_in_background

    warm_up_in_background()  # the first reference and repositioning need not compile them
    devices = f"rig {rig.rig_id}: {rig.scanner.name} scanner, {rig.hexapod.name} hexapod"
    if config.path is not None:
        devices += f", from {config.path.name}"
    url = f"http://{args.host}:{args.port}/"
    if secret is not None:
        # Printed once, on a new data dir: the only time the admin token is shown.
        print(f"octservo console ({devices}): log in at {url}?token={secret}", flush=True)
        print(f"(the admin token is kept in {settings.data_dir / ADMIN_TOKEN_FILE})", flush=True)
    else:
        print(
            f"octservo console on {url} ({devices}); the admin token is in "
            f"{settings.data_dir / ADMIN_TOKEN_FILE}",
            flush=True,
        )
    from server.api.connections import (
        DEFAULT_LIMITS,
        ConnectionLimits,
        bounded_h11,
        describe,
        raise_fd_limit,
    )

    nofile = raise_fd_limit()
    limits = ConnectionLimits.for_fd_limit(nofile)
    if limits != DEFAULT_LIMITS:
        print(
            f"octservo serve: the file-descriptor limit (ulimit -n) is {nofile}: "
            f"{describe(limits)}",
            file=sys.stderr,
            flush=True,
        )
    try:
        uvicorn.run(
            create_app(settings, rig=rig, lease=lease, limits=limits),
            host=args.host,
            port=args.port,
            log_level="info",
            http=bounded_h11(limits),
            **UVICORN_LIMITS,  # type: ignore[arg-type]
        )
    finally:
        rig.close()  # idempotent: the app closes it when it stops; here if it never started
        lease.release()
    return 0


def _take_rig_lease(settings: Settings, *, port: int) -> RigLease | str:
    """The rig's lease, before the rig is connected (a second server must not even connect to
    the robot's controller: connecting halts it); or why not, in one sentence."""
    from server.store import open_database
    from server.store.lease import Holder, RigLeaseHeld, acquire_rig_lease

    db = open_database(settings.data_dir, settings.database_url)
    holder = Holder.this_process(port=port, data_dir=settings.data_dir)
    try:
        return acquire_rig_lease(db, settings.rig_id, holder, owns_db=True)
    except RigLeaseHeld as exc:
        return str(exc)


#: What one client may make the server hold, besides ``server/api/connections.py`` (the
#: HTTP protocol ``serve`` runs: a deadline for each request head, connection caps per
#: address and in all, under the file-descriptor limit it raises to the hard one) and
#: ``server/api/inflight.py`` (requests in flight per address and in all, 503 past them,
#: the stop lane exempt). h11 (that protocol's base) rather than httptools: httptools buffers
#: a request's header block without any limit (a 32 MiB header was read whole), h11 gives up
#: past ``h11_max_incomplete_event_size`` (400, connection closed); measured no slower here
#: (a lab console's request rate; the app's own work dominates). The app refuses more than
#: 100 headers or 32 KiB of them with a 431 (``HeaderLimitMiddleware``) and a body that
#: stalls for 10 s or trickles with a 408 (``BodyLimitMiddleware``). No ``limit_concurrency``:
#: it answered 503 to every request past 1000 connections, the e-stop's too (issue 22).
#: ``timeout_keep_alive``: an idle connection is closed 5 s after its last response.
UVICORN_LIMITS: dict[str, object] = {
    "h11_max_incomplete_event_size": 64 * 1024,
    "timeout_keep_alive": 5,
}


def _cmd_token(args: argparse.Namespace) -> int:
    from server.store import open_database
    from server.store import repository as repo
    from server.store.faults import storage_fault
    from server.store.health import lab_problem

    # The database ``serve`` reads tokens from: a lab's shared one, else the data dir's SQLite.
    database_url = args.database_url or None
    why = lab_problem(database_url=database_url, store_url=None)
    if why is not None:
        print(f"octservo token create: {why}", file=sys.stderr)
        return 2
    try:
        with open_database(Path(args.data_dir), database_url) as db, db.session() as session:
            secret = repo.create_token(
                session, name=args.name or args.role, role=args.role, actor="octservo-cli"
            )
    except Exception as exc:  # a read-only data dir or database: one line, not a traceback
        fault = storage_fault(exc)
        if fault is None:
            raise
        print(f"octservo token create: {fault.sentence('no token was issued')}", file=sys.stderr)
        return 2
    print(secret)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from server.bench.demo import load_trials, run_demo, write_json
    from server.devices.sim.rig import CalibrationError

    builtin = args.trials if isinstance(args.trials, str) else "paper"
    if args.trials_file and builtin != "paper":
        print(
            f"octservo demo: --trials {builtin} is a built-in set; with --trials-file give "
            "test numbers (or leave --trials out)",
            file=sys.stderr,
        )
        return 2
    try:
        trials = load_trials(args.trials_file, builtin=builtin)
    except ValueError as exc:
        print(f"octservo demo: {exc}", file=sys.stderr)
        return 2
    wanted = None if isinstance(args.trials, str) else args.trials
    if wanted is not None:
        known = {t.test for t in trials}
        missing = sorted(set(wanted) - known)
        if missing:
            print(
                f"octservo demo: no trial {missing} in the file (it has {sorted(known)})",
                file=sys.stderr,
            )
            return 2
        trials = [t for t in trials if t.test in wanted]
    methods = list(METHODS) if args.method == "both" else [args.method]
    base_dir = Path(args.trials_file).parent if args.trials_file else None

    def progress(r: object) -> None:
        print(
            f"  test {r.test:2d} {r.method:8s} {r.state:9s} {r.iterations:3d} it"  # type: ignore[attr-defined]
            f" {r.wall_s:6.1f} s compute {r.rig_time_s:6.1f} s rig"  # type: ignore[attr-defined]
            f" ({r.strategy})",  # type: ignore[attr-defined]
            file=sys.stderr,
            flush=True,
        )

    strategies = ["paper", "fast"] if args.strategy == "both" else [args.strategy]
    docs = {
        strategy: run_demo(
            trials=trials,
            methods=methods,
            preset=args.preset,
            calibration_error=CalibrationError(args.calib_error_deg, args.calib_error_mm, seed=7),
            base_dir=base_dir,
            progress=progress,
            tol_t_mm=args.tol_t_mm,
            tol_r_deg=args.tol_r_deg,
            realism=args.realism,
            strategy=strategy,
        )
        for strategy in strategies
    }
    for strategy, one in docs.items():
        for method in methods:
            print(
                f"\n== method {method}, strategy {strategy}, preset {args.preset}, "
                f"realism {args.realism} =="
            )
            print(one["methods"][method]["table"])
    doc = (
        docs[strategies[0]]
        if len(strategies) == 1
        else {"preset": args.preset, "realism": args.realism, "strategies": docs}
    )
    if args.json:
        write_json(args.json, doc)
    all_converged = all(  # a converged beyond 3x its tolerance of the truth is a failure
        m["summary"]["converged_within_3x_tolerance"] == m["summary"]["trials"]
        for one in docs.values()
        for m in one["methods"].values()
    )
    return 0 if all_converged else 1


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


def _cmd_soak(args: argparse.Namespace) -> int:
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


def _cmd_bench_api(args: argparse.Namespace) -> int:
    from server.bench.api import run_bench_api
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
        progress=lambda m: print(f"  {m}", file=sys.stderr, flush=True),
    )
    shown = {k: v for k, v in doc.items() if k != "machine"}
    print(json.dumps(shown, indent=1))
    if args.json:
        write_json(args.json, doc)
    return 0 if doc["ok"] else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from server.bench import pipeline as bench

    if args.what == "soak":
        return _cmd_soak(args)
    if args.what == "api":
        return _cmd_bench_api(args)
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


def _add_serve(sub: Any, presets: list[str]) -> None:
    s = sub.add_parser(
        "serve",
        help="start the console (its rig file's devices; simulated ones without --rig)",
        description="Start the API and the console. Without --rig: the simulated rig 'sim', "
        "shaped by --preset, --realism and --sample. With --rig FILE: the rig that file "
        "describes (those three flags are then refused: the file says them).",
    )
    s.add_argument("--rig", default=None, metavar="FILE", help="a rig file (examples/*.toml)")
    # %(default)s, not ArgumentDefaultsHelpFormatter: that would print the environment's
    # --database-url, password and all.
    s.add_argument(
        "--host", default="127.0.0.1", help="the address to listen on (default: %(default)s)"
    )
    s.add_argument(
        "--port", type=int, default=8000, help="the API's and console's port (default: %(default)s)"
    )
    s.add_argument(
        "--viser-port",
        type=int,
        default=8080,
        help="the 3D view's port; 0 picks a free one (default: %(default)s)",
    )
    s.add_argument("--no-viser", action="store_true", help="serve without the 3D view")
    s.add_argument(
        "--realism",
        choices=REALISMS,
        default=None,
        help="without --rig: the simulated scanner's realism level (default rig: lateral PSF, "
        "speckle, saturation, vibration, drift; ideal: the first simulator's clean surface)",
    )
    s.add_argument(
        "--data-dir",
        default="sessions",
        help="where the SQLite database, the biopsy files and the admin token are kept "
        "(default: %(default)s, in the current directory)",
    )
    s.add_argument(
        "--preset", choices=presets, default=None, help="without --rig: the scan grid (half)"
    )
    s.add_argument(
        "--sample", default=None, help="without --rig: the simulated sample on the mount (fly)"
    )
    s.add_argument(
        "--realtime",
        action="store_const",
        const=True,
        default=None,
        help="without --rig: the simulated rig takes its scans' and moves' time in real time "
        "(a full C-scan 2.37 s), as a real rig does; default: as fast as it renders",
    )
    # A lab: each flag also from the environment (a systemd unit's Environment=); the flag wins.
    env = os.environ.get
    s.add_argument(
        "--database-url",
        default=env("OCTSERVO_DATABASE_URL"),
        metavar="URL",
        help="SQLAlchemy URL of a database several rigs share, e.g. "
        "postgresql+psycopg://octservo@db-host/octservo (default: $OCTSERVO_DATABASE_URL, "
        "else SQLite in the data dir)",
    )
    s.add_argument(
        "--store-url",
        default=env("OCTSERVO_STORE_URL"),
        metavar="URL",
        help="where biopsy volumes and clouds are archived, e.g. s3://bucket/prefix "
        "(endpoint and keys from AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, ...; default: "
        "$OCTSERVO_STORE_URL, else the data dir only)",
    )
    s.add_argument(
        "--rig-id",
        default=env("OCTSERVO_RIG_ID"),
        metavar="ID",
        help="this rig's id (1-40 of a-z, 0-9, '-'), instead of its rig file's [rig] id "
        "(default: $OCTSERVO_RIG_ID, else the file's, else 'sim')",
    )
    s.set_defaults(func=_cmd_serve)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="octservo",
        description="Reposition a sample under an OCT scanner at an earlier biopsy's pose.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    presets = sorted(PRESETS)

    _add_serve(sub, presets)

    t = sub.add_parser("token", help="manage API tokens")
    tsub = t.add_subparsers(dest="token_command", required=True)
    tc = tsub.add_parser("create", help="issue a new token and print it (shown only once)")
    tc.add_argument("--role", choices=["admin", "operator", "lims", "viewer"], required=True)
    tc.add_argument("--name", default=None, help="who or what uses it (default: the role)")
    tc.add_argument(
        "--data-dir",
        default="sessions",
        help="the server's data dir: its SQLite database without --database-url "
        "(default: %(default)s)",
    )
    # As serve's: a token must go where the server looks for it (a lab's shared database).
    tc.add_argument(
        "--database-url",
        default=os.environ.get("OCTSERVO_DATABASE_URL"),
        metavar="URL",
        help="SQLAlchemy URL of the database the server uses, as serve's --database-url "
        "(default: $OCTSERVO_DATABASE_URL, else SQLite in the data dir)",
    )
    tc.set_defaults(func=_cmd_token)

    d = sub.add_parser("demo", help="run the paper's trials (TABLE II) in simulation")
    d.add_argument(
        "--trials",
        type=_parse_trials,
        default="paper",
        help="'paper' (TABLE II, all), 'changed' (samples that changed since their reference,"
        " server/data/changed.json), 'offset' (put back partly outside the field of view,"
        " server/data/offset.json) or test numbers of the trials file: 1,2,10",
    )
    d.add_argument("--trials-file", default=None, help="a file of table2.json's schema")
    d.add_argument("--method", choices=[*METHODS, "both"], default="pca+icp")
    d.add_argument("--preset", choices=presets, default="half")
    d.add_argument("--calib-error-deg", type=float, default=1.0)
    d.add_argument("--calib-error-mm", type=float, default=0.2)
    d.add_argument(
        "--tol-t-mm", type=float, default=None, help="|t| tolerance (default: the method's)"
    )
    d.add_argument(
        "--tol-r-deg", type=float, default=None, help="|θu| tolerance (default: the method's)"
    )
    d.add_argument(
        "--realism",
        choices=list(REALISMS),
        default="rig",
        help="the simulated scanner: rig (the default, the hardest: lateral PSF, speckle,"
        " focus gate, saturation, session levels, vibration and drift) or ideal (the first"
        " model)",
    )
    d.add_argument(
        "--strategy",
        choices=["paper", "fast", "both"],
        default="paper",
        help="paper: its law and gains, a full scan every iteration; fast: coarse scans while"
        " far, dead-beat steps, a verdict from full scans (both: one after the other)",
    )
    d.add_argument("--json", default=None, metavar="PATH")
    d.set_defaults(func=_cmd_demo)

    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument(
        "what",
        choices=["sim", "pose", "pipeline", "soak", "api"],
        help="sim: the OCT simulator; pose: the pipeline; pipeline: its compute against one "
        "numpy pass; soak: repositionings through the API; "
        "api: the server's latency while a job runs and is watched",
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
    b.set_defaults(func=_cmd_bench)
    add_calibrate(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
