"""The lab's archive of biopsy files on an fsspec store: an S3-compatible bucket by URL
(``--store-url s3://bucket/prefix``), or another folder (``file:///mnt/archive``).

Without a store URL nothing changes: a biopsy's OME-Zarr and PLY live under
``<data-dir>/biopsies/<uuid>/`` and nowhere else. With one, that folder is the rig's local
copy and the archive holds the same tree under ``<url>/biopsies/<uuid>/``, where every rig
of the lab (and napari, ``ome-zarr``, zarr with ``storage_options``) reads it:

- **write then publish**: ``create_biopsy`` writes the local folder atomically as before,
  uploads its files under the new, never used ``<uuid>`` prefix, then writes the manifest
  ``<uuid>/.octservo-manifest.json`` (every file's size and SHA-256) *last*, itself under a
  temporary key moved into place (a rename on a folder; on S3 a server-side copy and a
  delete: a key appears whole or not at all). Only then is the row inserted. A reader trusts
  an archived folder only with its manifest, and nothing points at it before its row
  commits: an upload cut short is invisible and its keys are removed (at once on an error;
  at the next start, ``sweep_unpublished``, for a killed process). Copying every chunk a
  second time (upload to a temporary prefix, copy to the final one) would double the
  traffic for no gain, since the prefix is new and unreferenced until the row exists.
- **the same checks on read**: a rig that lacks a biopsy's folder (taken on another rig)
  fetches it into its data dir (each file against the manifest's size and digest, the tree
  then against the row's SHA-256, as for a local file), atomically: an interrupted fetch
  leaves nothing under the real name.

One archive per data dir (``attach``), looked up by the store's functions, which take the
data dir as they always did.

S3 credentials and endpoint come from the environment as for any AWS client
(``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL`` for MinIO, Ceph,
Garage or moto, ``AWS_DEFAULT_REGION``); needs ``pip install 'octservo[s3]'``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import logging
import os
import threading
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from server.core.files import atomic_write_dir, sha256_file
from server.store.errors import StoreIntegrityError

log = logging.getLogger("octservo.store")

MANIFEST_NAME = ".octservo-manifest.json"
#: An unreferenced archived folder younger than this may be another rig's upload in flight.
UNPUBLISHED_GRACE_S = 3600.0
_BLOCK = 1 << 20


class ArchiveError(RuntimeError):
    """The store URL cannot be used (a missing backend, a bad URL)."""


def _filesystem(url: str) -> tuple[Any, str]:
    try:
        import fsspec
    except ImportError:  # pragma: no cover - the [s3] extra brings it
        raise ArchiveError(
            "a --store-url needs fsspec (and s3fs for s3://): pip install 'octservo[s3]'"
        ) from None
    options: dict[str, Any] = {}
    scheme = url.split("://", 1)[0] if "://" in url else "file"
    if scheme in ("s3", "s3a"):
        endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        if endpoint:
            options["endpoint_url"] = endpoint
        # Another rig writes the same bucket: never answer from a stale listing.
        options["use_listings_cache"] = False
    elif scheme in ("file", "local"):
        options["auto_mkdir"] = True
    try:
        fs, root = fsspec.url_to_fs(url, **options)
    except (ImportError, ValueError) as exc:
        raise ArchiveError(f"cannot open the store {url!r}: {exc}") from None
    return fs, root.rstrip("/")


class Archive:
    """Biopsy folders under ``url`` (``s3://bucket/prefix``, ``file:///path``, ``memory://x``)."""

    def __init__(self, url: str) -> None:
        self.url = url.rstrip("/")
        self.fs, self.root = _filesystem(self.url)

    def __repr__(self) -> str:
        return f"Archive({self.url!r})"

    def key(self, rel: str) -> str:
        """The filesystem path of ``rel`` (POSIX, relative to the data dir)."""
        return f"{self.root}/{rel.strip('/')}"

    def url_of(self, rel: str) -> str:
        """The URL a reader opens ``rel`` at (e.g. ``s3://bucket/prefix/biopsies/…``)."""
        return f"{self.url}/{rel.strip('/')}"

    # -- writing ----------------------------------------------------------------------------
    def publish(self, local_dir: Path, rel_dir: str) -> dict[str, Any]:
        """Upload the files of ``local_dir`` under ``rel_dir``, then its manifest (last).
        Returns the manifest."""
        local_dir = Path(local_dir)
        files = sorted(p for p in local_dir.rglob("*") if p.is_file())
        entries = {
            p.relative_to(local_dir).as_posix(): {
                "size": p.stat().st_size,
                "sha256": sha256_file(p),
            }
            for p in files
        }
        if files:
            remote = [self.key(f"{rel_dir}/{rel}") for rel in entries]
            self.fs.put([str(p) for p in files], remote)
        manifest = {
            "format_version": 1,
            "published_at": dt.datetime.now(dt.UTC).isoformat(),
            "files": entries,
        }
        final = self.key(f"{rel_dir}/{MANIFEST_NAME}")
        tmp = f"{final}.tmp-{uuid.uuid4().hex[:12]}"
        self.fs.pipe_file(tmp, json.dumps(manifest, sort_keys=True).encode())
        try:
            self.fs.mv(tmp, final)
        except BaseException:
            with contextlib.suppress(Exception):
                self.fs.rm_file(tmp)
            raise
        return manifest

    def delete(self, rel_dir: str) -> None:
        """Remove an archived folder (manifest first, so that it is unpublished at once)."""
        base = self.key(rel_dir)
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm_file(f"{base}/{MANIFEST_NAME}")
        with contextlib.suppress(FileNotFoundError):
            if self.fs.exists(base):
                self.fs.rm(base, recursive=True)

    # -- reading ----------------------------------------------------------------------------
    def manifest(self, rel_dir: str) -> dict[str, Any] | None:
        """The folder's manifest, or None when it is not (or not yet) published."""
        try:
            raw = self.fs.cat_file(self.key(f"{rel_dir}/{MANIFEST_NAME}"))
        except FileNotFoundError:
            return None
        return dict(json.loads(raw))

    def fetch(self, rel_dir: str, local_dir: Path) -> bool:
        """Copy the published folder ``rel_dir`` to ``local_dir`` (atomically; each file
        checked against the manifest). False when the archive has no such folder;
        StoreIntegrityError when a file differs from its manifest."""
        manifest = self.manifest(rel_dir)
        if manifest is None:
            return False
        local_dir = Path(local_dir)
        with atomic_write_dir(local_dir) as tmp:
            for rel, want in manifest["files"].items():
                target = tmp / rel
                if not target.resolve().is_relative_to(tmp.resolve()):
                    raise StoreIntegrityError(f"archive manifest of {rel_dir} names {rel!r}")
                target.parent.mkdir(parents=True, exist_ok=True)
                h = hashlib.sha256()
                size = 0
                with (
                    self.fs.open(self.key(f"{rel_dir}/{rel}"), "rb") as src,
                    open(target, "xb") as dst,
                ):
                    while block := src.read(_BLOCK):
                        h.update(block)
                        size += len(block)
                        dst.write(block)
                if (size, h.hexdigest()) != (want["size"], want["sha256"]):
                    raise StoreIntegrityError(
                        f"archived {self.url_of(f'{rel_dir}/{rel}')} was changed after it was "
                        f"published: {size} bytes, SHA-256 {h.hexdigest()}; the manifest "
                        f"recorded {want['size']} bytes, {want['sha256']}"
                    )
        return True

    # -- upkeep -----------------------------------------------------------------------------
    def probe(self) -> str | None:
        """None when the archive takes a write (and a delete), else why not."""
        key = self.key(f".octservo-probe-{uuid.uuid4().hex[:12]}")
        try:
            self.fs.pipe_file(key, b"ok")
            self.fs.rm_file(key)
        except Exception as exc:
            return f"{type(exc).__name__}: {exc}"[:300]
        return None

    def folders(self, parent: str) -> list[str]:
        """The names of the folders under ``parent`` (e.g. ``biopsies``)."""
        try:
            entries = self.fs.ls(self.key(parent), detail=False)
        except FileNotFoundError:
            return []
        return [e.rstrip("/").rsplit("/", 1)[-1] for e in entries]

    def sweep_unpublished(
        self, parent: str, *, referenced: Iterable[str], grace_s: float = UNPUBLISHED_GRACE_S
    ) -> list[str]:
        """Remove the folders under ``parent`` that no row references and that have not
        changed for ``grace_s`` (uploads a killed process left; younger ones may be another
        rig's upload in flight). Returns their names."""
        keep = set(referenced)
        cutoff = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=grace_s)
        removed: list[str] = []
        for name in self.folders(parent):
            if name in keep:
                continue
            rel = f"{parent}/{name}"
            try:
                found = self.fs.find(self.key(rel), detail=True)
            except FileNotFoundError:
                continue
            times = [_modified(info) for info in found.values()]
            if any(t is None or t > cutoff for t in times):
                continue
            self.delete(rel)
            removed.append(name)
        return removed


def _modified(info: dict[str, Any]) -> dt.datetime | None:
    value = info.get("LastModified", info.get("mtime", info.get("created")))
    if isinstance(value, dt.datetime):
        return value if value.tzinfo else value.replace(tzinfo=dt.UTC)
    if isinstance(value, int | float):
        return dt.datetime.fromtimestamp(value, dt.UTC)
    return None


# -- one archive per data dir ---------------------------------------------------------------
_ARCHIVES: dict[Path, Archive] = {}
_LOCK = threading.Lock()


def _dir_key(data_dir: Path) -> Path:
    return Path(data_dir).resolve()


def attach(data_dir: Path, archive: Archive | None) -> None:
    """Make ``archive`` the store of ``data_dir``'s biopsies (None: local only)."""
    with _LOCK:
        if archive is None:
            _ARCHIVES.pop(_dir_key(data_dir), None)
        else:
            _ARCHIVES[_dir_key(data_dir)] = archive


def archive_for(data_dir: Path) -> Archive | None:
    with _LOCK:
        return _ARCHIVES.get(_dir_key(data_dir))


def open_archive(url: str | None) -> Archive | None:
    """The archive at ``url``; None for None or an empty URL (local only)."""
    return Archive(url) if url else None
