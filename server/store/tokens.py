"""API tokens: only the SHA-256 of a secret is stored; the secret is shown once."""

from __future__ import annotations

import hashlib
import hmac
import secrets

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.store.audit import add_audit, commit, insert_audited
from server.store.errors import NotFoundError
from server.store.models import ApiToken, TokenRole, utcnow


def new_token_secret() -> str:
    """A fresh bearer secret (256 random bits, URL-safe)."""
    return secrets.token_urlsafe(32)


def hash_token(secret: str) -> str:
    """SHA-256 hex of a secret. A fast hash suffices: the secret has 256 bits of entropy."""
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def create_token(
    session: Session, *, name: str, role: TokenRole | str, actor: str = "system"
) -> str:
    """Issue a token; returns its secret, the only time it is seen (only the hash is stored)."""
    role = TokenRole(role)
    secret = new_token_secret()
    token = ApiToken(name=name, role=role, token_hash=hash_token(secret), created_at=utcnow())
    insert_audited(
        session,
        token,
        actor=actor,
        action="token.create",
        kind="token",
        detail={"name": name, "role": role.value},
    )
    return secret


def lookup_token(session: Session, secret: str) -> ApiToken | None:
    """The active token whose secret this is, else None."""
    if not secret:
        return None
    digest = hash_token(secret)
    token = session.scalars(sa.select(ApiToken).where(ApiToken.token_hash == digest)).first()
    # The lookup is by hash (an attacker cannot steer it); compare_digest keeps the final
    # check constant-time all the same.
    if token is None or not hmac.compare_digest(token.token_hash, digest) or not token.active:
        return None
    return token


def list_tokens(session: Session, *, include_revoked: bool = False) -> list[ApiToken]:
    q = sa.select(ApiToken).order_by(ApiToken.id)
    if not include_revoked:
        q = q.where(ApiToken.revoked_at.is_(None))
    return list(session.scalars(q))


def revoke_token(session: Session, *, token_id: int, actor: str) -> ApiToken:
    """Revoke a token (kept for the audit trail). NotFoundError if there is none."""
    token = session.get(ApiToken, token_id)
    if token is None:
        raise NotFoundError(f"no token {token_id}")
    if token.revoked_at is None:
        token.revoked_at = utcnow()
        add_audit(session, actor=actor, action="token.revoke", target=f"token/{token.id}")
        commit(session)
    return token
