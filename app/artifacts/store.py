"""Where artifacts' bytes live: an object store behind one small interface, with two backends.

`FileStore` keeps objects as files under `$COGRL_DATA_DIR/artifacts` (the embedded default: one
host, or a volume every process mounts); `S3Store` keeps them in a bucket of any S3-compatible
service (AWS S3, MinIO, Ceph, ...), configured by `COGRL_ARTIFACT_STORE=s3://bucket/prefix` and
the `COGRL_S3_*` settings. PostgreSQL keeps each object's key, size and sha256 (app.models.Artifact);
the store only keeps bytes, under keys that are never reused (app.artifacts.service makes them).

Both backends answer the same six calls: `put` (whole, atomic: a reader sees the old object or
the new one, never a part), `get`, `open_range` (chunks of a byte range, half-open
`[start, end)`, opened before it returns so a missing object fails before any byte is sent),
`size`, `delete` (idempotent) and `exists`. A missing object raises `ObjectMissing`; any other
failure of the backend (unreachable, refused, disk full) raises `StoreError`.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

from app.settings import Settings, get_settings

CHUNK = 1024 * 1024  # bytes per chunk of a ranged read
# Keys are made by app.artifacts.service (kind/owner/uuid.ext); refusing anything else keeps a
# key from naming a path outside the store's folder.
KEY_FORM = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*(/[A-Za-z0-9][A-Za-z0-9._-]*)*")
# A PUT above this goes up in parts (boto3's managed transfer); S3 refuses single PUTs over 5 GiB
# and parts under 5 MiB, and a checkpoint stays under 512 MiB (learn.common).
MULTIPART_THRESHOLD = 64 * 1024 * 1024


class StoreError(Exception):
    """The store failed: unreachable, refused, out of space."""


class ObjectMissing(StoreError):
    """No object under this key."""

    def __init__(self, key: str) -> None:
        super().__init__(f"no object {key!r} in the artifact store")
        self.key = key


class ArtifactStore(Protocol):
    """What every backend answers (module docstring)."""

    def put(self, key: str, data: bytes) -> None: ...

    def get(self, key: str) -> bytes: ...

    def open_range(self, key: str, start: int, end: int) -> Iterator[bytes]: ...

    def size(self, key: str) -> int: ...

    def delete(self, key: str) -> None: ...

    def exists(self, key: str) -> bool: ...


def check_key(key: str) -> str:
    if len(key) > 1024 or not KEY_FORM.fullmatch(key) or ".." in key.split("/"):
        raise ValueError(f"not an artifact key: {key[:80]!r}")
    return key


def _check_range(start: int, end: int) -> None:
    if start < 0 or end < start:
        raise ValueError(f"not a byte range: [{start}, {end})")


class FileStore:
    """Objects as files under `root`; a put writes a temporary file beside the target, syncs it
    and renames it over the target, so a reader (or a crash) never meets half a file."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"FileStore({str(self.root)!r})"

    def path(self, key: str) -> Path:
        return self.root / check_key(key)

    def put(self, key: str, data: bytes) -> None:
        target = self.path(key)
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, target)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            # The rename itself survives a power cut only once the folder is synced.
            dir_fd = os.open(target.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError as exc:
            raise StoreError(f"writing {key!r} under {self.root}: {exc}") from exc

    def get(self, key: str) -> bytes:
        try:
            return self.path(key).read_bytes()
        except FileNotFoundError:
            raise ObjectMissing(key) from None
        except OSError as exc:
            raise StoreError(f"reading {key!r} under {self.root}: {exc}") from exc

    def open_range(self, key: str, start: int, end: int) -> Iterator[bytes]:
        _check_range(start, end)
        try:
            f = self.path(key).open("rb")
        except FileNotFoundError:
            raise ObjectMissing(key) from None
        except OSError as exc:
            raise StoreError(f"reading {key!r} under {self.root}: {exc}") from exc
        return self._chunks(f, start, end)

    @staticmethod
    def _chunks(f: Any, start: int, end: int) -> Iterator[bytes]:
        with f:
            f.seek(start)
            left = end - start
            while left > 0:
                chunk = f.read(min(CHUNK, left))
                if not chunk:  # the file is shorter than the range asked
                    break
                left -= len(chunk)
                yield chunk

    def size(self, key: str) -> int:
        try:
            return self.path(key).stat().st_size
        except FileNotFoundError:
            raise ObjectMissing(key) from None
        except OSError as exc:
            raise StoreError(f"reading {key!r} under {self.root}: {exc}") from exc

    def delete(self, key: str) -> None:
        try:
            self.path(key).unlink(missing_ok=True)
        except OSError as exc:
            raise StoreError(f"deleting {key!r} under {self.root}: {exc}") from exc

    def exists(self, key: str) -> bool:
        return self.path(key).is_file()


class S3Store:
    """Objects in an S3-compatible bucket, under `prefix`. Path-style addressing (MinIO and most
    self-hosted services need it), signature v4, boto3's standard retries. One client per
    process (boto3's clients are thread-safe, and a Celery pool child makes its own)."""

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        *,
        endpoint_url: str | None = None,
        access_key_id: str | None = None,
        secret_access_key: str | None = None,
        region: str | None = None,
        multipart_threshold: int = MULTIPART_THRESHOLD,
        attempts: int = 5,
    ) -> None:
        self.bucket, self.prefix = bucket, prefix.strip("/")
        self._options: dict[str, Any] = {
            "endpoint_url": endpoint_url,
            "aws_access_key_id": access_key_id,
            "aws_secret_access_key": secret_access_key,
            "region_name": region or "us-east-1",
        }
        self.multipart_threshold, self.attempts = multipart_threshold, attempts
        self._client: Any = None
        self._pid = 0
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        endpoint = self._options["endpoint_url"] or "aws"
        return f"S3Store('s3://{self.bucket}/{self.prefix}', endpoint={endpoint!r})"

    @property
    def client(self) -> Any:
        with self._lock:
            if self._client is None or self._pid != os.getpid():
                import boto3  # lazily: the API starts without it on the file store
                from botocore.config import Config

                self._client = boto3.session.Session().client(
                    "s3",
                    config=Config(
                        signature_version="s3v4",
                        s3={"addressing_style": "path"},
                        retries={"max_attempts": self.attempts, "mode": "standard"},
                        connect_timeout=5,
                        read_timeout=60,
                    ),
                    **self._options,
                )
                self._pid = os.getpid()
            return self._client

    def object_key(self, key: str) -> str:
        check_key(key)
        return f"{self.prefix}/{key}" if self.prefix else key

    def _call(self, key: str, what: str, fn: Any, **kwargs: Any) -> Any:
        from boto3.exceptions import Boto3Error
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            return fn(Bucket=self.bucket, Key=self.object_key(key), **kwargs)
        except ClientError as exc:
            code = str(exc.response.get("Error", {}).get("Code", ""))
            if code in ("404", "NoSuchKey", "NotFound"):
                raise ObjectMissing(key) from None
            raise StoreError(f"{what} {key!r} in s3://{self.bucket}: {exc}") from exc
        except (BotoCoreError, Boto3Error) as exc:  # Boto3Error: a failed upload in parts
            raise StoreError(f"{what} {key!r} in s3://{self.bucket}: {exc}") from exc

    def put(self, key: str, data: bytes) -> None:
        if len(data) <= self.multipart_threshold:
            self._call(key, "writing", self.client.put_object, Body=data)
            return
        import io

        from boto3.s3.transfer import TransferConfig

        config = TransferConfig(
            multipart_threshold=self.multipart_threshold,
            multipart_chunksize=max(self.multipart_threshold, 5 * 1024 * 1024),
            use_threads=False,
        )
        # An upload in parts appears only once it is completed: as atomic as one PUT.
        self._call(
            key,
            "writing",
            lambda Bucket, Key: self.client.upload_fileobj(
                io.BytesIO(data), Bucket, Key, Config=config
            ),
        )

    def get(self, key: str) -> bytes:
        answer = self._call(key, "reading", self.client.get_object)
        return self._read(key, answer["Body"].read)

    def open_range(self, key: str, start: int, end: int) -> Iterator[bytes]:
        _check_range(start, end)
        if start == end:
            return iter(())  # S3 has no empty range
        answer = self._call(
            key, "reading", self.client.get_object, Range=f"bytes={start}-{end - 1}"
        )
        return self._chunks(key, answer["Body"])

    def _chunks(self, key: str, body: Any) -> Iterator[bytes]:
        with body:
            chunks = body.iter_chunks(CHUNK)
            while True:
                chunk = self._read(key, lambda: next(chunks, b""))
                if not chunk:
                    return
                yield chunk

    def _read(self, key: str, fn: Any) -> bytes:
        from botocore.exceptions import BotoCoreError

        try:
            return bytes(fn())
        except BotoCoreError as exc:
            raise StoreError(f"reading {key!r} in s3://{self.bucket}: {exc}") from exc

    def size(self, key: str) -> int:
        return int(self._call(key, "reading", self.client.head_object)["ContentLength"])

    def delete(self, key: str) -> None:
        self._call(key, "deleting", self.client.delete_object)

    def exists(self, key: str) -> bool:
        try:
            self.size(key)
        except ObjectMissing:
            return False
        return True


def store_from(settings: Settings) -> ArtifactStore:
    """The store the settings name."""
    if settings.artifact_store == "file":
        return FileStore(settings.artifact_dir)
    return S3Store(
        settings.s3_bucket,
        settings.s3_prefix,
        endpoint_url=settings.s3_endpoint_url,
        access_key_id=settings.s3_access_key_id,
        secret_access_key=(
            settings.s3_secret_access_key.get_secret_value()
            if settings.s3_secret_access_key is not None
            else None
        ),
        region=settings.s3_region,
    )


_stores: dict[tuple[Any, ...], ArtifactStore] = {}
_stores_lock = threading.Lock()


def get_store() -> ArtifactStore:
    """This process's store, as the current settings name it (one per configuration)."""
    settings = get_settings()
    secret = settings.s3_secret_access_key
    ident = (
        settings.artifact_store,
        str(settings.artifact_dir),
        settings.s3_endpoint_url,
        settings.s3_access_key_id,
        secret.get_secret_value() if secret is not None else None,
        settings.s3_region,
    )
    with _stores_lock:
        if ident not in _stores:
            _stores[ident] = store_from(settings)
        return _stores[ident]
