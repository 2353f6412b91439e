"""Bearer-token authentication with four ordered roles: viewer < lims < operator < admin.

A request names its token in ``Authorization: Bearer …`` or, for what a browser opens
itself (the console page, an ``EventSource``, the viewer), in the ``octservo_token`` cookie
that ``GET /?token=…`` sets (HttpOnly, SameSite=Strict, so another site cannot ride on
it). Only the SHA-256 of a token is stored and looked up; the secret itself is never
logged: ``RedactTokenFilter`` scrubs it from every log line (uvicorn's access log prints
the query string of ``/?token=…``).
"""

from __future__ import annotations

import dataclasses
import logging
import re
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.problems import ProblemError
from server.store import repository as repo
from server.store.models import TokenRole

COOKIE_NAME = "octservo_token"

#: Order of the roles: each one may do everything the ones before it may.
ROLE_ORDER: tuple[TokenRole, ...] = (
    TokenRole.VIEWER,
    TokenRole.LIMS,
    TokenRole.OPERATOR,
    TokenRole.ADMIN,
)


def role_rank(role: TokenRole | str) -> int:
    return ROLE_ORDER.index(TokenRole(role))


@dataclasses.dataclass(frozen=True)
class Principal:
    """Who is asking: the token's id, name (what the audit trail records) and role."""

    token_id: int
    name: str
    role: TokenRole
    token_hash: str
    """SHA-256 of the secret: scopes Idempotency-Keys to the token."""

    @property
    def actor(self) -> str:
        """The audit trail's actor: the token's name and id, never the secret."""
        return f"{self.name}#{self.token_id}"


_bearer = HTTPBearer(auto_error=False, description="an octservo API token")


def _unauthorized(detail: str) -> ProblemError:
    return ProblemError(
        401,
        detail,
        kind="unauthorized",
        headers={"WWW-Authenticate": 'Bearer realm="octservo"'},
    )


def authenticate(request: Request, credentials: HTTPAuthorizationCredentials | None) -> Principal:
    """The token's principal; a 401 problem when there is no valid token."""
    secret = credentials.credentials if credentials is not None else None
    if secret is None:
        secret = request.cookies.get(COOKIE_NAME)
    if not secret:
        raise _unauthorized("this route needs a token: send 'Authorization: Bearer <token>'")
    db = request.app.state.ctx.db
    with db.session() as session:
        token = repo.lookup_token(session, secret)
    if token is None:
        raise _unauthorized("the token is unknown or revoked; ask an admin for a new one")
    return Principal(
        token_id=token.id, name=token.name, role=token.role, token_hash=token.token_hash
    )


def require(role: TokenRole) -> Callable[..., Principal]:
    """A dependency that admits tokens of ``role`` or a higher one (403 otherwise)."""

    def dependency(
        request: Request,
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    ) -> Principal:
        principal = authenticate(request, credentials)
        if role_rank(principal.role) < role_rank(role):
            raise ProblemError(
                403,
                f"this route needs the {role.value} role or higher; "
                f"the token {principal.name!r} has {principal.role.value}",
                kind="forbidden",
            )
        return principal

    dependency.__name__ = f"require_{role.value}"
    return dependency


Viewer = Annotated[Principal, Depends(require(TokenRole.VIEWER))]
Lims = Annotated[Principal, Depends(require(TokenRole.LIMS))]
Operator = Annotated[Principal, Depends(require(TokenRole.OPERATOR))]
Admin = Annotated[Principal, Depends(require(TokenRole.ADMIN))]


# -- keeping secrets out of the logs -------------------------------------------------------

_SECRET_PATTERNS = (
    re.compile(r"(?i)([?&](?:token|access_token)=)[^&\s\"']+"),
    re.compile(r"(?i)(bearer\s+)[A-Za-z0-9._~+/=-]+"),
    re.compile(rf"(?i)({COOKIE_NAME}=)[^;\s\"']+"),
)


def redact(text: str) -> str:
    """``text`` with every token (query parameter, bearer header, cookie) replaced."""
    for pattern in _SECRET_PATTERNS:
        text = pattern.sub(r"\1[redacted]", text)
    return text


def _redact_value(value: Any) -> Any:
    return redact(value) if isinstance(value, str) else value


class RedactTokenFilter(logging.Filter):
    """Scrubs tokens from a record's message and arguments (uvicorn's access log passes the
    request line, query string included, as an argument)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_redact_value(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _redact_value(v) for k, v in record.args.items()}
        return True


REDACTED_LOGGERS = ("uvicorn", "uvicorn.access", "uvicorn.error", "octservo", "octservo.api")


def install_log_redaction() -> RedactTokenFilter:
    """Attach the filter to the loggers that see requests (and to their handlers: a filter on
    a logger does not apply to records propagated from its children)."""
    filt = RedactTokenFilter()
    for name in REDACTED_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokenFilter) for f in logger.filters):
            logger.addFilter(filt)
        for handler in logger.handlers:
            if not any(isinstance(f, RedactTokenFilter) for f in handler.filters):
                handler.addFilter(filt)
    return filt
