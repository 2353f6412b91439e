"""``octservo serve``: the API and the console on this rig (its rig file's devices, simulated
ones without ``--rig``), after the checks that end in one line rather than a traceback."""

from __future__ import annotations

import argparse
import contextlib
import os
import ssl
import sys
from typing import TYPE_CHECKING, Any, TypedDict

from server.cli.serve_settings import serve_settings
from server.devices.sim.realism import REALISMS

if TYPE_CHECKING:
    from server.api.connections import ConnectionLimits
    from server.cli.subparsers import Subparsers
    from server.rigs.config import RigConfig
    from server.rigs.rig import Rig
    from server.services.settings import Settings
    from server.store.lease import RigLease


class UvicornLimits(TypedDict):
    """``uvicorn.run``'s keywords of what one client may make the server hold."""

    h11_max_incomplete_event_size: int
    """The largest request head h11 reads (bytes) before it gives up with a 400."""
    timeout_keep_alive: int
    """Seconds an idle connection stays open after its last response."""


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
UVICORN_LIMITS: UvicornLimits = {
    "h11_max_incomplete_event_size": 64 * 1024,
    "timeout_keep_alive": 5,
}


def add_serve(sub: Subparsers, presets: list[str]) -> None:
    s = sub.add_parser(
        "serve",
        help="start the console (its rig file's devices; simulated ones without --rig)",
        description="Start the API and the console. Without --rig: the simulated rig 'sim', "
        "shaped by --preset, --realism and --sample. With --rig FILE: the rig that file "
        "describes (those three flags are then refused: the file says them).",
    )
    s.add_argument("--rig", default=None, metavar="FILE", help="a rig file (examples/*.toml)")
    _add_listen_flags(s)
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
    _add_sim_flags(s, presets)
    _add_lab_flags(s)
    s.set_defaults(func=run_serve)


def _add_listen_flags(s: argparse.ArgumentParser) -> None:
    """Where the server listens: the API's and console's address, the 3D view's port."""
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
        "--ssl-certfile",
        default=None,
        metavar="FILE",
        help="serve HTTPS with this certificate (PEM, the chain after it); needs --ssl-keyfile",
    )
    s.add_argument(
        "--ssl-keyfile",
        default=None,
        metavar="FILE",
        help="the certificate's private key (PEM, unencrypted; keep it 0600)",
    )


def _add_sim_flags(s: argparse.ArgumentParser, presets: list[str]) -> None:
    """The simulated rig's shape without ``--rig`` (``SIM_FLAGS``: refused with it)."""
    s.add_argument(
        "--preset",
        choices=presets,
        default=None,
        help="without --rig: the scan grid (half; full; quarter only with --realism ideal: at "
        "rig it does not converge reliably)",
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


def _add_lab_flags(s: argparse.ArgumentParser) -> None:
    """A lab: several rigs on one database and store, each flag also from the environment (a
    systemd unit's Environment=); the flag wins."""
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


class TlsFiles(TypedDict, total=False):
    """``uvicorn.run``'s keywords of HTTPS (none: plain HTTP)."""

    ssl_certfile: str
    """The certificate (PEM, its chain after it)."""
    ssl_keyfile: str
    """Its private key (PEM, unencrypted)."""


def tls_files(*, certfile: str | None, keyfile: str | None) -> tuple[TlsFiles, str | None]:
    """``--ssl-certfile``/``--ssl-keyfile`` checked before anything starts (both or neither,
    readable, a key that matches the certificate): uvicorn's keywords, or why not in words."""
    if certfile is None and keyfile is None:
        return {}, None
    if certfile is None or keyfile is None:
        given, missing = (
            ("--ssl-keyfile", "--ssl-certfile")
            if certfile is None
            else ("--ssl-certfile", "--ssl-keyfile")
        )
        return {}, f"{given} needs {missing} too (HTTPS takes a certificate and its key)"
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        # A password callback that gives none: an encrypted key is refused, not prompted for
        # on a terminal a service does not have.
        context.load_cert_chain(certfile, keyfile, password=lambda: b"")
    except ssl.SSLError as exc:  # before OSError, its base class
        if exc.reason == "KEY_VALUES_MISMATCH":
            return {}, f"--ssl-keyfile {keyfile} is not the private key of {certfile}"
        return {}, (
            f"--ssl-certfile {certfile} and --ssl-keyfile {keyfile} are not a PEM certificate "
            f"and its unencrypted private key ({exc.reason or exc})"
        )
    except OSError as exc:  # a missing or unreadable file
        name = exc.filename or f"{certfile} or {keyfile}"
        why = exc.strerror or str(exc)
        return {}, f"cannot read {name} ({why}); check --ssl-certfile and --ssl-keyfile"
    return {"ssl_certfile": certfile, "ssl_keyfile": keyfile}, None


def _refuse(why: str) -> int:
    """``why`` in one line on stderr; serve's exit status for what it refuses to start on."""
    print(f"octservo serve: {why}", file=sys.stderr)
    return 2


def run_serve(args: argparse.Namespace) -> int:
    """The checks (settings, store, rig lease, devices), then the server until it stops."""
    import uvicorn
    from uvicorn.server import STARTUP_FAILURE

    from server.api.app import create_app
    from server.api.connections import bounded_h11
    from server.api.door_server import DoorServer
    from server.rigs import RigConnectError, connect_rig

    os.umask(0o077)  # what the server creates is its user's alone (the store insists too)
    settings, why_not = serve_settings(args)
    if settings is None:
        return _refuse(str(why_not))
    tls, why_not = tls_files(certfile=args.ssl_certfile, keyfile=args.ssl_keyfile)
    if why_not is not None:
        return _refuse(why_not)
    secret, why_not = _open_store(settings)
    if why_not is not None:
        return _refuse(why_not)
    config = settings.rig_config()
    lease = _take_rig_lease(settings, port=args.port)
    if isinstance(lease, str):
        return _refuse(lease)
    try:  # before anything listens: a device that cannot be reached is said in one line
        rig = connect_rig(config, data_dir=settings.data_dir)
    except RigConnectError as exc:
        lease.release()
        return _refuse(str(exc))
    from server.estimation.kernels import warm_up_in_background

    warm_up_in_background()  # the first reference and repositioning need not compile them
    scheme = "https" if tls else "http"
    _announce(
        settings, config=config, rig=rig, secret=secret, url=f"{scheme}://{args.host}:{args.port}/"
    )
    limits = _connection_limits()
    try:
        app = create_app(settings, rig=rig, lease=lease, limits=limits)
        kw: dict[str, Any] = {"log_level": "info", "http": bounded_h11(limits)}
        served = uvicorn.Config(app, host=args.host, port=args.port, **kw, **UVICORN_LIMITS, **tls)
        # Over plain HTTP on an address the stop door accepts the port (one socket: see
        # server/api/stop_door.py); over HTTPS the bytes are TLS, and a host name may mean
        # several sockets: uvicorn's own accept there, the event loop's stop lane.
        door = not tls and _an_address(args.host)
        server = DoorServer(served, app=app, freeze=True) if door else uvicorn.Server(served)
        with contextlib.suppress(KeyboardInterrupt):  # SIGINT, raised again after shutdown
            server.run()
        if not server.started:
            return STARTUP_FAILURE
    finally:
        rig.close()  # idempotent: the app closes it when it stops; here if it never started
        lease.release()
    return 0


def _an_address(host: str) -> bool:
    """``host`` is an IP address (not a name that may stand for several)."""
    import ipaddress

    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _open_store(settings: Settings) -> tuple[str | None, str | None]:
    """The store checked (the data dir writable, a lab's database and store reachable) and
    the admin token bootstrapped: its secret on a new data dir, else None; or why not."""
    from server.api.app import bootstrap_admin_token
    from server.store.faults import storage_fault
    from server.store.health import lab_problem
    from server.store.space import check_writable

    def unwritable(why: str) -> str:
        return (
            f"the data dir {settings.data_dir} is not writable ({why}); "
            "choose another with --data-dir or fix its permissions"
        )

    why = check_writable(settings.data_dir)
    if why is not None:
        return None, unwritable(why)
    why = lab_problem(database_url=settings.database_url, store_url=settings.store_url)
    if why is not None:
        return None, why
    try:
        return bootstrap_admin_token(settings), None
    except Exception as exc:  # e.g. a database file that is read-only in a writable dir
        fault = storage_fault(exc)
        if fault is None:
            raise
        return None, unwritable(fault.summary)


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


def _announce(
    settings: Settings, *, config: RigConfig, rig: Rig, secret: str | None, url: str
) -> None:
    """Where the console is and its devices; on a new data dir, the admin token's login URL
    (printed once: the only time the admin token is shown)."""
    from server.api.app import ADMIN_TOKEN_FILE

    devices = f"rig {rig.rig_id}: {rig.scanner.name} scanner, {rig.hexapod.name} hexapod"
    if config.path is not None:
        devices += f", from {config.path.name}"
    if secret is not None:
        print(f"octservo console ({devices}): log in at {url}?token={secret}", flush=True)
        print(f"(the admin token is kept in {settings.data_dir / ADMIN_TOKEN_FILE})", flush=True)
    else:
        print(
            f"octservo console on {url} ({devices}); the admin token is in "
            f"{settings.data_dir / ADMIN_TOKEN_FILE}",
            flush=True,
        )


def _connection_limits() -> ConnectionLimits:
    """The connection caps under this process's file-descriptor limit (raised to the hard
    one), said on stderr when that limit makes them lower than the defaults."""
    from server.api.connections import (
        DEFAULT_LIMITS,
        ConnectionLimits,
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
    return limits
