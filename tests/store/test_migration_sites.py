"""Migration 0009: the marked sites' table (issue 23), created on an older database, undone
by its downgrade; a site goes with its biopsy."""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from alembic import command
from kits.store_kit import _biopsy

from server.store import open_database
from server.store import repository as repo
from server.store.db import alembic_config, current_revision, upgrade


def test_the_sites_table_comes_and_goes(tmp_path: Path, database_url: str | None) -> None:
    db = open_database(tmp_path / "d", database_url)
    biopsy, _ = _biopsy(db)
    with db.engine.begin() as conn:
        command.downgrade(alembic_config(connection=conn), "0008")
    with db.engine.connect() as conn:
        assert "site" not in sa.inspect(conn).get_table_names()
    upgrade(db.engine)
    assert current_revision(db.engine) == "0009"
    with db.engine.connect() as conn:
        columns = {c["name"] for c in sa.inspect(conn).get_columns("site")}
        keys = sa.inspect(conn).get_foreign_keys("site")
    assert {"biopsy_id", "label", "center_x_mm", "center_y_mm", "radius_mm"} <= columns
    assert keys[0]["referred_table"] == "biopsy"
    with db.session() as s:
        ref = repo.get_biopsy(s, biopsy.id)
        site = repo.create_site(
            s, biopsy=ref, label="a", center_mm=(1.0, 2.0), radius_mm=0.3, actor="op"
        )
        assert [x.id for x in repo.list_sites(s, ref.id)] == [site.id]
        repo.delete_biopsy(s, biopsy=ref, data_dir=db.data_dir, admin=True, actor="admin")
        assert repo.list_sites(s, biopsy.id) == []
    db.close()
