"""Shared fixtures: the two database backends the store and API tests run on.

``database_url`` is parametrised: ``sqlite`` gives None (the embedded file in the data dir,
the default of one rig), ``postgresql`` a fresh database on a throwaway PostgreSQL server
this test session starts itself (``pg_server.py``). Without PostgreSQL binaries or psycopg
the PostgreSQL cases skip, saying so, except where ``OCTSERVO_REQUIRE_POSTGRES=1`` (CI's
``.ci/run`` sets it): there they fail. The same holds for the S3 tests (moto, s3fs) with
``OCTSERVO_REQUIRE_S3=1``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import os
import socket
import uuid
from collections.abc import Iterator

import pytest
from kits.pg_server import PgServer, find_bin_dir, pg_server

BACKENDS = ("sqlite", "postgresql")


def required(what: str) -> bool:
    """CI asks for the real thing: a missing PostgreSQL or S3 server fails, not skips."""
    return os.environ.get(f"OCTSERVO_REQUIRE_{what.upper()}", "") not in ("", "0")


def missing_or_skip(what: str, why: str) -> None:
    if required(what):
        pytest.fail(f"{why}, and OCTSERVO_REQUIRE_{what.upper()}=1 asks for it", pytrace=False)
    pytest.skip(why)


def postgres_unavailable() -> str | None:
    """Why the PostgreSQL cases cannot run here, or None."""
    if importlib.util.find_spec("psycopg") is None:
        return "psycopg is not installed (pip install -e '.[test]')"
    if find_bin_dir() is None:
        return (
            "no PostgreSQL binaries (initdb, pg_ctl): apt-get install postgresql, "
            "or set OCTSERVO_PG_BIN"
        )
    return None


@pytest.fixture(scope="session")
def pg() -> Iterator[PgServer]:
    """One PostgreSQL server for the whole test session."""
    why = postgres_unavailable()
    if why is not None:
        missing_or_skip("postgres", why)
    bin_dir = find_bin_dir()
    assert bin_dir is not None
    with pg_server(bin_dir) as server:
        yield server


@pytest.fixture(params=BACKENDS)
def database_url(request: pytest.FixtureRequest) -> str | None:
    """None (SQLite in the data dir) or the URL of a fresh PostgreSQL database."""
    if request.param == "sqlite":
        return None
    server: PgServer = request.getfixturevalue("pg")
    return server.new_database()


@pytest.fixture
def pg_url(pg: PgServer) -> str:
    """A fresh PostgreSQL database (for the tests that only make sense there)."""
    return pg.new_database()


def s3_unavailable() -> str | None:
    """Why the S3 cases cannot run here, or None."""
    for module, package in (("moto", "moto[s3]"), ("s3fs", "s3fs"), ("flask_cors", "flask-cors")):
        if importlib.util.find_spec(module) is None:
            return f"{package} is not installed (pip install -e '.[test]')"
    return None


@dataclasses.dataclass(frozen=True)
class S3Server:
    """moto's S3 on loopback: its endpoint and the environment an AWS client needs."""

    endpoint: str
    env: dict[str, str]

    def new_bucket(self) -> str:
        """A fresh empty bucket; returns its name."""
        import boto3

        name = f"octservo-{uuid.uuid4().hex[:12]}"
        client = boto3.client("s3", endpoint_url=self.endpoint, **_aws_keys(self.env))
        client.create_bucket(Bucket=name)
        return name


def _aws_keys(env: dict[str, str]) -> dict[str, str]:
    return {
        "aws_access_key_id": env["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": env["AWS_SECRET_ACCESS_KEY"],
        "region_name": env["AWS_DEFAULT_REGION"],
    }


@pytest.fixture(scope="session")
def s3() -> Iterator[S3Server]:
    """An S3-compatible server for the whole session (moto in server mode, loopback)."""
    why = s3_unavailable()
    if why is not None:
        missing_or_skip("s3", why)
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one line per request otherwise

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    env = {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ACCESS_KEY_ID": "octservo-test",
        "AWS_SECRET_ACCESS_KEY": "octservo-test-secret",
        "AWS_DEFAULT_REGION": "us-east-1",
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # what a rig's server reads (s3fs, botocore)
    try:
        yield S3Server(endpoint=endpoint, env=env)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()
