"""Where blobs and published model files live: one `ObjectStore` interface, two backends.

* `LocalStore` (``CONDO_STORE=local``, the default): files under a directory, today's layout
  (``<data dir>/blobs/...``, ``<data dir>/models/...``), every write durable via `shared.durable`
  (temporary file, fsync, rename, fsync of the directory). A shared volume mounted as the data dir on
  several hosts gives them all the same store.
* `S3Store` (``CONDO_STORE=s3``): an S3-compatible bucket through boto3 (the ``s3`` extra), keys
  ``<CONDO_S3_PREFIX><area>/<key>``; credentials from the standard AWS variables (``AWS_ACCESS_KEY_ID``,
  ``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``, or any source boto3 reads). A PUT is atomic (a reader
  sees the whole object or none), so a write needs no temporary name.

Keys are ``/``-separated relative paths (``ab/cd/<sha256>.jpg``, ``lab/v3/weights.pt``), the same on both
backends: the database stores them and never a host path. Libraries that need a file (torch, the trainer's
data loader) call `materialise`: the file itself on `LocalStore`, a verified download into the cache dir
(``CONDO_STORE_CACHE_DIR``, default ``<data dir>/work/cache``) on `S3Store`.

Missing objects raise `FileNotFoundError` on both backends; a key that is not a clean relative path
raises `ValueError`.
"""

from __future__ import annotations

import os
import shutil
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from shared.durable import atomic_open, atomic_write, fsync_dir, group_sync, make_dirs, publish_dir

CHUNK = 1 << 20


@dataclass(frozen=True)
class ObjectInfo:
    key: str
    size: int
    mtime: float  # seconds since the epoch (the object's last write)
    etag: str  # changes whenever the bytes do (S3's ETag; "<mtime_ns>-<size>" on LocalStore)


class ObjectStore(Protocol):
    def put(self, key: str, data: bytes, sync: bool = True) -> None: ...  # atomic; durable (sync=False: after sync())
    def sync(self) -> None: ...  # every put made before the call is durable once it returns
    def put_file(self, key: str, path: Path) -> None: ...
    def get(self, key: str) -> bytes: ...
    def iter_bytes(self, key: str, etag: str | None = None) -> Iterator[bytes]: ...  # etag: refuse a change
    def stat(self, key: str) -> ObjectInfo | None: ...
    def exists(self, key: str) -> bool: ...
    def delete(self, key: str) -> None: ...  # a missing key is not an error
    def move(self, src: str, dst: str) -> None: ...  # atomic on LocalStore; dst's mtime becomes now
    def delete_prefix(self, prefix: str) -> None: ...
    def list(self, prefix: str = "") -> Iterator[ObjectInfo]: ...
    def children(self, prefix: str) -> set[str]: ...  # names one level below prefix ("v1", "v2", ...)
    def materialise(self, key: str) -> Path: ...
    def local_path(self, key: str) -> Path | None: ...  # the file itself, where the backend has one
    def staging_dir(self, prefix: str) -> Path: ...  # where to build a directory `publish_dir` then stores
    def publish_dir(self, src: Path, prefix: str, last: Iterable[str] = ()) -> None: ...
    def uri(self, key: str) -> str: ...


def check_key(key: str) -> str:
    """A clean relative key (no ``.``/``..``/empty segment, no leading ``/``, no backslash; a prefix may end
    with ``/``), or ValueError."""
    parts = (key[:-1] if key.endswith("/") else key).split("/")
    if key.startswith("/") or "\\" in key or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"not a store key: {key!r}")
    return key


def sha256_of(store: ObjectStore, key: str) -> str:
    import hashlib

    h = hashlib.sha256()
    for block in store.iter_bytes(key):
        h.update(block)
    return h.hexdigest()


class LocalStore:
    """Files under ``root``; the key is the path relative to it."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / check_key(key)

    def uri(self, key: str) -> str:
        return str(self.path(key))

    def put(self, key: str, data: bytes, sync: bool = True) -> None:
        path = self.path(key)
        try:
            atomic_write(path, data, sync)
        except FileNotFoundError:  # a new directory: made only then (no stat per put in the common case)
            make_dirs(path.parent, sync)
            atomic_write(path, data, sync)

    def sync(self) -> None:  # concurrent callers share one syncfs (`shared.durable.group_sync`)
        group_sync(self.root).sync()

    def put_file(self, key: str, path: Path) -> None:
        dest = self.path(key)
        make_dirs(dest.parent)
        with open(path, "rb") as src, atomic_open(dest) as out:
            shutil.copyfileobj(src, out, CHUNK)

    def get(self, key: str) -> bytes:
        return self.path(key).read_bytes()

    def iter_bytes(self, key: str, etag: str | None = None) -> Iterator[bytes]:
        with open(self.path(key), "rb") as f:
            if etag is not None and _local_etag(os.fstat(f.fileno())) != etag:
                raise FileNotFoundError(f"{self.path(key)} changed since it was checked")
            while block := f.read(CHUNK):
                yield block

    def stat(self, key: str) -> ObjectInfo | None:
        try:
            st = os.stat(self.path(key))
        except FileNotFoundError:
            return None
        return ObjectInfo(key, st.st_size, st.st_mtime, _local_etag(st)) if os.path.isfile(self.path(key)) else None

    def exists(self, key: str) -> bool:
        return self.path(key).is_file()

    def delete(self, key: str) -> None:
        self.path(key).unlink(missing_ok=True)

    def move(self, src: str, dst: str) -> None:
        """Rename (FileNotFoundError when ``src`` is missing); ``dst``'s mtime is set to now."""
        source, dest = self.path(src), self.path(dst)
        make_dirs(dest.parent)
        os.replace(source, dest)
        os.utime(dest)
        fsync_dir(dest.parent)

    def delete_prefix(self, prefix: str) -> None:
        shutil.rmtree(self.path(prefix), ignore_errors=True)

    def list(self, prefix: str = "") -> Iterator[ObjectInfo]:
        base = self.path(prefix) if prefix else self.root
        if not base.is_dir():
            return
        for path in sorted(base.rglob("*")):
            try:
                st = path.stat()
            except FileNotFoundError:  # deleted meanwhile
                continue
            if path.is_file():
                yield ObjectInfo(path.relative_to(self.root).as_posix(), st.st_size, st.st_mtime, _local_etag(st))

    def children(self, prefix: str) -> set[str]:
        base = self.path(prefix)
        return {p.name for p in base.iterdir()} if base.is_dir() else set()

    def materialise(self, key: str) -> Path:
        path = self.path(key)
        if not path.is_file():
            raise FileNotFoundError(path)
        return path

    def local_path(self, key: str) -> Path | None:
        return self.path(key)

    def staging_dir(self, prefix: str) -> Path:
        directory = self.path(prefix)  # beside the final name: the rename stays on one filesystem
        directory.mkdir(parents=True, exist_ok=True)
        return directory

    def publish_dir(self, src: Path, prefix: str, last: Iterable[str] = ()) -> None:
        """Rename the fully written, fsynced ``src`` (made under `staging_dir`) to ``prefix``: readers see
        all of it or nothing; an existing, non-empty ``prefix`` raises OSError."""
        publish_dir(Path(src), self.path(prefix))


def _local_etag(st: os.stat_result) -> str:
    return f"{st.st_mtime_ns}-{st.st_size}"


class S3Store:
    """Objects ``<prefix><key>`` in ``bucket`` (``client``: a boto3 S3 client); downloads for
    `materialise` go to ``cache_dir/<key>``."""

    def __init__(self, client, bucket: str, prefix: str, cache_dir: Path):
        self.client, self.bucket, self.prefix, self.cache_dir = client, bucket, prefix, Path(cache_dir)

    def _key(self, key: str) -> str:
        return self.prefix + check_key(key)

    def uri(self, key: str) -> str:
        return f"s3://{self.bucket}/{self._key(key)}"

    def put(self, key: str, data: bytes, sync: bool = True) -> None:  # a PUT is durable when it returns
        self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=data)

    def sync(self) -> None:
        pass

    def put_file(self, key: str, path: Path) -> None:
        self.client.upload_file(str(path), self.bucket, self._key(key))  # multipart above 8 MB, atomic at the end

    def get(self, key: str) -> bytes:
        return b"".join(self.iter_bytes(key))

    def iter_bytes(self, key: str, etag: str | None = None) -> Iterator[bytes]:
        extra = {"IfMatch": etag} if etag is not None else {}
        try:
            body = self.client.get_object(Bucket=self.bucket, Key=self._key(key), **extra)["Body"]
        except self.client.exceptions.NoSuchKey:
            raise FileNotFoundError(self.uri(key)) from None
        except self.client.exceptions.ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("PreconditionFailed", "404", "NoSuchKey"):
                raise FileNotFoundError(f"{self.uri(key)}: {e}") from None
            raise
        try:
            yield from body.iter_chunks(CHUNK)
        finally:
            body.close()

    def stat(self, key: str) -> ObjectInfo | None:
        try:
            head = self.client.head_object(Bucket=self.bucket, Key=self._key(key))
        except self.client.exceptions.ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return None
            raise
        return ObjectInfo(key, int(head["ContentLength"]), head["LastModified"].timestamp(), head["ETag"])

    def exists(self, key: str) -> bool:
        return self.stat(key) is not None

    def delete(self, key: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self._key(key))

    def move(self, src: str, dst: str) -> None:
        """Server-side copy, then delete of ``src`` (S3 has no rename); FileNotFoundError when it is missing."""
        try:
            self.client.copy_object(Bucket=self.bucket, Key=self._key(dst),
                                    CopySource={"Bucket": self.bucket, "Key": self._key(src)})
        except self.client.exceptions.ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                raise FileNotFoundError(self.uri(src)) from None
            raise
        self.delete(src)

    def delete_prefix(self, prefix: str) -> None:
        keys = [info.key for info in self.list(prefix.rstrip("/") + "/")]
        for i in range(0, len(keys), 1000):
            self.client.delete_objects(Bucket=self.bucket, Delete={
                "Objects": [{"Key": self._key(k)} for k in keys[i:i + 1000]], "Quiet": True})

    def list(self, prefix: str = "") -> Iterator[ObjectInfo]:
        pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=self.prefix + prefix)
        for page in pages:
            for obj in page.get("Contents", []):
                yield ObjectInfo(obj["Key"][len(self.prefix):], int(obj["Size"]), obj["LastModified"].timestamp(),
                                 obj["ETag"])

    def children(self, prefix: str) -> set[str]:
        start = self.prefix + check_key(prefix).rstrip("/") + "/"
        pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=start,
                                                                      Delimiter="/")
        names = set()
        for page in pages:
            names |= {p["Prefix"][len(start):].rstrip("/") for p in page.get("CommonPrefixes", [])}
            names |= {o["Key"][len(start):] for o in page.get("Contents", [])}
        return names

    def materialise(self, key: str) -> Path:
        """Download once into the cache (temporary file, fsync, rename); a cached file of the object's size
        is reused (blobs and published files never change under their key)."""
        dest = self.cache_dir / check_key(key)
        info = self.stat(key)
        if info is None:
            raise FileNotFoundError(self.uri(key))
        if dest.is_file() and dest.stat().st_size == info.size:
            return dest
        make_dirs(dest.parent)
        with atomic_open(dest) as out:
            for block in self.iter_bytes(key, etag=info.etag):
                out.write(block)
        return dest

    def local_path(self, key: str) -> Path | None:
        return None

    def staging_dir(self, prefix: str) -> Path:
        directory = self.cache_dir / ".staging" / check_key(prefix)
        directory.mkdir(parents=True, exist_ok=True)
        return directory

    def publish_dir(self, src: Path, prefix: str, last: Iterable[str] = ()) -> None:
        """Upload every file of ``src`` to ``prefix/``, the names in ``last`` last (in that order: a reader
        that finds the manifest finds every file it lists), then remove ``src``. A ``prefix`` that already
        holds objects raises FileExistsError (the registry's lock makes that a crashed earlier publish)."""
        if self.children(prefix):
            raise FileExistsError(f"{self.uri(prefix)}/ is not empty")
        last = list(last)
        files = sorted(p for p in Path(src).iterdir() if p.is_file() and p.name not in last)
        for path in files + [Path(src) / n for n in last if (Path(src) / n).is_file()]:
            self.put_file(f"{prefix}/{path.name}", path)
        shutil.rmtree(src, ignore_errors=True)


_clients: dict[tuple, object] = {}
_clients_lock = threading.Lock()


def s3_client(endpoint_url: str | None):
    """One boto3 client per endpoint and process (creating one costs tens of ms; clients are thread-safe)."""
    key = (endpoint_url, os.environ.get("AWS_ACCESS_KEY_ID"), os.environ.get("AWS_DEFAULT_REGION"))
    with _clients_lock:
        if key not in _clients:
            try:
                import boto3
            except ImportError as e:
                raise RuntimeError("CONDO_STORE=s3 needs boto3: pip install 'condo[s3]'") from e
            _clients[key] = boto3.client("s3", endpoint_url=endpoint_url or None)
        return _clients[key]


def open_store(settings, area: str) -> ObjectStore:
    """The store of ``area`` ("blobs" or "models") for ``settings`` (`server.core.config.Settings`)."""
    if settings.store == "local":
        return LocalStore(settings.data_dir / area)
    if not settings.s3_bucket:
        raise ValueError("CONDO_STORE=s3 needs CONDO_S3_BUCKET")
    return S3Store(s3_client(settings.s3_endpoint_url), settings.s3_bucket, f"{settings.s3_prefix}{area}/",
                   settings.store_cache / area)


def blob_store(settings) -> ObjectStore:
    return open_store(settings, "blobs")


def model_store(settings) -> ObjectStore:
    return open_store(settings, "models")


def as_store(where: ObjectStore | Path | str) -> ObjectStore:
    """A store given one, or the `LocalStore` of a directory (callers that pass a path keep working)."""
    return LocalStore(Path(where)) if isinstance(where, (str, os.PathLike)) else where
