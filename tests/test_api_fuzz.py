"""Property-based fuzzing of the whole API from its OpenAPI document (schemathesis): no
request, valid or not, makes the server answer 5xx.

The default run is small (a few examples per operation, with an operator token, on a
quarter-preset app); ``pytest -m slow`` runs a longer one. The event stream is left out: it
stays open while a fuzzed job runs (it has its own tests).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from api_testkit import issue_tokens, make_settings
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.python import asgi

from server.api.app import create_app

FUZZ_CHECKS = [not_a_server_error]
_HEALTH = list(HealthCheck)


# The schema comes from an app that never starts (no lifespan, no files); the requests go to
# the module's app, which schemathesis starts on its first call.
_SPEC = create_app(make_settings(Path("unused"))).openapi()
#: The default run: generated examples only (no boundary-value "coverage" phase, which alone
#: takes ~10 s here); the slow run adds it.
quick = schemathesis.openapi.from_dict(
    _SPEC, config=schemathesis.Config.from_dict({"phases": {"coverage": {"enabled": False}}})
).exclude(path_regex=r"/events$")
thorough = schemathesis.openapi.from_dict(_SPEC).exclude(path_regex=r"/events$")


@pytest.fixture(scope="module")
def fuzz_target(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    app_settings = make_settings(tmp_path_factory.mktemp("fuzz"))
    tokens = issue_tokens(app_settings)
    yield {"app": create_app(app_settings), "tokens": tokens}
    asgi.shutdown_lifespans()  # stops a fuzzed job cleanly, closes the store


def _call(case: Any, fuzz_target: dict[str, Any]) -> None:
    token = fuzz_target["tokens"]["operator"]
    response = case.call(app=fuzz_target["app"], headers={"Authorization": f"Bearer {token}"})
    case.validate_response(response, checks=FUZZ_CHECKS)
    if response.status_code >= 400:
        assert response.headers["content-type"][0].startswith("application/problem+json")


@quick.parametrize()
@settings(max_examples=5, deadline=None, suppress_health_check=_HEALTH, database=None)
def test_fuzz_no_server_errors(case: Any, fuzz_target: dict[str, Any]) -> None:
    _call(case, fuzz_target)


@pytest.mark.slow
@thorough.parametrize()
@settings(max_examples=60, deadline=None, suppress_health_check=_HEALTH, database=None)
def test_fuzz_no_server_errors_long(case: Any, fuzz_target: dict[str, Any]) -> None:
    _call(case, fuzz_target)
