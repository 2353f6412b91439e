"""Alembic migrations of the sessions store (run through ``server.store.db``, not imported)."""
