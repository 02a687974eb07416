"""Where the bytes live: raw dumps, the decoded-stream cache and the product folders.

One fsspec filesystem under one root (``file:///var/lib/flightmet/store`` or
``s3://bucket/prefix``). Keys:

- ``dumps/<sha256>/<name>``: the upload as received, immutable (content-addressed);
- ``soundings/<sha256>/<name>``: sounding files as received;
- ``cache/ingest/<sha256>/<decode key>/``: decoded streams (Parquet) and the ingest report,
  so reprocessing with a new chain does not decode again;
- ``results/<version>/<config hash>/<YYYY-MM-DD>/<flight id>/<job id>/``: one complete result
  folder of a flight; never changed once the catalog points at it.

Folders are published by rename on a local root (atomic) and by upload then catalog switch
on object storage (a reader follows the catalog, so it never sees a folder being written).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
from pathlib import Path

import fsspec
import pyarrow.parquet as pq

SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]")


def safe_filename(name: str | None, default: str = "upload.bin") -> str:
    """The last path component of a client-given name, in a safe alphabet."""
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1]
    base = SAFE_NAME.sub("_", base).lstrip(".")[:120]
    return base or default


class StorageUnavailable(OSError):
    """The object store did not answer (retried as a transient fault)."""


def _remote_errors() -> tuple[type[BaseException], ...]:
    """Exceptions of the object-store clients that mean "not reachable right now"."""
    found: list[type[BaseException]] = []
    try:
        from botocore.exceptions import BotoCoreError

        found.append(BotoCoreError)
    except ImportError:
        pass
    try:
        from aiohttp import ClientError

        found.append(ClientError)
    except ImportError:
        pass
    return tuple(found)


def _transient(method):
    """Re-raise an object store client's connection errors as ``StorageUnavailable``."""
    import functools

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except self.remote_errors as exc:
            raise StorageUnavailable(f"the object store did not answer "
                                     f"({type(exc).__name__})") from exc

    return wrapper


class Storage:
    """The object store (or local folder) under one URL."""

    def __init__(self, url: str):
        self.url = url
        self.fs, root = fsspec.core.url_to_fs(url)
        self.root = root.rstrip("/")
        self.local = self.fs.protocol in ("file", "local") or "file" in self.fs.protocol
        self.remote_errors = () if self.local else _remote_errors()

    def path(self, key: str) -> str:
        return f"{self.root}/{key}"

    @_transient
    def exists(self, key: str) -> bool:
        return self.fs.exists(self.path(key))

    @_transient
    def put_file(self, local: Path, key: str) -> None:
        """Store a local file under ``key`` (moved when the store is local)."""
        target = self.path(key)
        if self.local:
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            os.replace(local, target)
            os.chmod(target, 0o444)
        else:
            self.fs.put_file(str(local), target)
            Path(local).unlink()

    @_transient
    def publish_dir(self, local: Path, key: str) -> None:
        """Move a complete local folder to ``key``, replacing what an earlier try left."""
        target = self.path(key)
        if self.fs.exists(target):
            self.fs.rm(target, recursive=True)
        if self.local:
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            staging = Path(f"{target}.staging-{os.getpid()}")
            try:
                os.rename(local, staging)
            except OSError:
                shutil.copytree(local, staging)
            os.replace(staging, target)
        else:
            self.fs.put(str(local), target, recursive=True)

    @_transient
    def fetch(self, key: str, dest: Path) -> Path:
        """A local path holding ``key`` (the file itself when the store is local)."""
        if self.local:
            return Path(self.path(key))
        dest.parent.mkdir(parents=True, exist_ok=True)
        self.fs.get(self.path(key), str(dest), recursive=True)
        return dest

    @_transient
    def move(self, src: str, dst: str) -> None:
        """Move a stored file or folder to another key."""
        source, target = self.path(src), self.path(dst)
        if self.local:
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)
        else:
            self.fs.mv(source, target, recursive=True)

    @_transient
    def remove(self, key: str) -> None:
        if self.fs.exists(self.path(key)):
            self.fs.rm(self.path(key), recursive=True)

    @_transient
    def list(self, key: str) -> list[str]:
        """Names directly under ``key`` ([] when absent)."""
        if not self.fs.exists(self.path(key)):
            return []
        return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(self.path(key),
                                                                           detail=False))

    @_transient
    def read_bytes(self, key: str) -> bytes:
        with self.fs.open(self.path(key), "rb") as f:
            return f.read()

    @_transient
    def parquet_file(self, key: str) -> pq.ParquetFile:
        return pq.ParquetFile(self.fs.open(self.path(key), "rb"))


def dump_key(sha256: str, filename: str) -> str:
    return f"dumps/{sha256}/{filename}"


def sounding_key(sha256: str, filename: str) -> str:
    return f"soundings/{sha256}/{filename}"


def ingest_cache_key(sha256: str, decode_key: str) -> str:
    return f"cache/ingest/{sha256}/{decode_key}"


def result_key(version: str, config_hash: str, flight_id: str, job_id: str) -> str:
    day = f"{flight_id[0:4]}-{flight_id[4:6]}-{flight_id[6:8]}"
    return f"results/{version}/{config_hash[:16]}/{day}/{flight_id}/{job_id}"


class UploadTooLarge(Exception):
    """The body went past the size limit while it was being received."""


class HashingWriter:
    """Writes a stream to a local file, hashing it and enforcing a size limit."""

    def __init__(self, path: Path, limit: int):
        self.path = path
        self.limit = limit
        self.size = 0
        self.sha = hashlib.sha256()
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "wb")  # noqa: SIM115 - closed in close()

    def write(self, data: bytes) -> None:
        self.size += len(data)
        if self.size > self.limit:
            raise UploadTooLarge(self.limit)
        self.sha.update(data)
        self._f.write(data)

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()

    def discard(self) -> None:
        self._f.close()
        self.path.unlink(missing_ok=True)

    @property
    def hexdigest(self) -> str:
        return self.sha.hexdigest()


def file_sha256_and_size(path: Path, chunk: int = 1 << 20) -> tuple[str, int]:
    """sha256 and size of a local file, read once."""
    h, n = hashlib.sha256(), 0
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n
