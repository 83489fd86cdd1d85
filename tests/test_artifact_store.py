"""Artifacts in an object store: both backends through the same tests (the S3 one against moto's
server over HTTP), the rows that point at them, and the writes that keep the two in step."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.artifacts import service as artifacts
from app.artifacts import store as store_module
from app.artifacts.service import ArtifactCorrupt, ArtifactKind
from app.artifacts.store import ArtifactStore, FileStore, ObjectMissing, S3Store, StoreError
from app.models import Artifact
from app.settings import Settings, get_settings
from tests.conftest import free_port

BUCKET = "cogrl-test"
KEYS = {"access_key_id": "testing", "secret_access_key": "testing", "region": "us-east-1"}


# --- the backends -------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def moto_url() -> Iterator[str]:
    """moto's S3 in server mode, on a free port, speaking HTTP like a real service; one bucket."""
    from moto.server import ThreadedMotoServer

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    url = f"http://127.0.0.1:{port}"
    S3Store(BUCKET, endpoint_url=url, **KEYS).client.create_bucket(Bucket=BUCKET)
    yield url
    server.stop()


def s3_store(url: str, prefix: str | None = None, **options: Any) -> S3Store:
    return S3Store(
        BUCKET, prefix or f"t-{uuid.uuid4().hex[:8]}", endpoint_url=url, **KEYS, **options
    )


@pytest.fixture(params=["file", "s3"])
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> ArtifactStore:
    if request.param == "file":
        return FileStore(tmp_path / "artifacts")
    return s3_store(request.getfixturevalue("moto_url"))


def settings_env(kind: str, tmp_path: Path, url: str | None) -> dict[str, str]:
    """The variables that point a process at a store of this kind."""
    if kind == "file":
        return {"COGRL_ARTIFACT_STORE": "file", "COGRL_DATA_DIR": str(tmp_path)}
    assert url is not None
    return {
        "COGRL_ARTIFACT_STORE": f"s3://{BUCKET}/t-{uuid.uuid4().hex[:8]}",
        "COGRL_S3_ENDPOINT_URL": url,
        "COGRL_S3_ACCESS_KEY_ID": KEYS["access_key_id"],
        "COGRL_S3_SECRET_ACCESS_KEY": KEYS["secret_access_key"],
        "COGRL_S3_REGION": KEYS["region"],
    }


@pytest.fixture(params=["file", "s3"])
def configured(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[ArtifactStore]:
    """This process's settings pointed at a store of each kind; the store they name. The
    environment is put back before the settings' cache is cleared (not monkeypatch's order)."""
    url = request.getfixturevalue("moto_url") if request.param == "s3" else None
    env = settings_env(request.param, tmp_path, url)
    saved = {name: os.environ.get(name) for name in env}
    os.environ.update(env)
    get_settings.cache_clear()
    try:
        yield store_module.get_store()
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        get_settings.cache_clear()


def test_put_get_size_exists_delete(backend: ArtifactStore) -> None:
    data = os.urandom(3000)
    assert not backend.exists("episode/r1/a.npz")
    backend.put("episode/r1/a.npz", data)
    assert backend.exists("episode/r1/a.npz") and backend.size("episode/r1/a.npz") == 3000
    assert backend.get("episode/r1/a.npz") == data
    backend.put("episode/r1/a.npz", b"other")  # a put replaces the object whole
    assert backend.get("episode/r1/a.npz") == b"other"
    backend.delete("episode/r1/a.npz")
    backend.delete("episode/r1/a.npz")  # deleting what is gone is no error
    assert not backend.exists("episode/r1/a.npz")


def test_a_missing_object_fails_before_a_byte_is_read(backend: ArtifactStore) -> None:
    for call in (
        lambda: backend.get("policy/x/none"),
        lambda: backend.size("policy/x/none"),
        lambda: backend.open_range("policy/x/none", 0, 10),  # raises here, not when iterated
    ):
        with pytest.raises(ObjectMissing, match="policy/x/none"):
            call()


@pytest.mark.parametrize("start,end", [(0, 1000), (0, 1), (10, 20), (999, 1000), (500, 500)])
def test_open_range_reads_the_half_open_range_in_chunks(
    backend: ArtifactStore, monkeypatch: pytest.MonkeyPatch, start: int, end: int
) -> None:
    monkeypatch.setattr(store_module, "CHUNK", 64)
    data = os.urandom(1000)
    backend.put("picture/r/p.png", data)
    chunks = list(backend.open_range("picture/r/p.png", start, end))
    assert b"".join(chunks) == data[start:end]
    assert all(len(c) <= 64 for c in chunks) and len(chunks) == -(-(end - start) // 64)


def test_keys_outside_the_store_are_refused(backend: ArtifactStore) -> None:
    for key in ("../x", "a/../../x", "/etc/passwd", "a//b", "", "a/.hidden", "a b"):
        with pytest.raises(ValueError, match="not an artifact key"):
            backend.put(key, b"x")


def test_a_file_put_that_dies_before_its_rename_leaves_the_old_object(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = FileStore(tmp_path)
    store.put("checkpoint/r/c", b"whole")

    def crash(src: str, dst: str) -> None:
        raise OSError("killed")

    monkeypatch.setattr(store_module.os, "replace", crash)
    with pytest.raises(StoreError, match="killed"):
        store.put("checkpoint/r/c", b"half")
    assert store.get("checkpoint/r/c") == b"whole"
    assert [p.name for p in (tmp_path / "checkpoint" / "r").iterdir()] == ["c"]  # no temp left


def test_s3_puts_large_objects_in_parts(moto_url: str) -> None:
    store = s3_store(moto_url, multipart_threshold=5 * 1024 * 1024)
    data = os.urandom(11 * 1024 * 1024)  # three parts
    store.put("checkpoint/r/big", data)
    assert store.size("checkpoint/r/big") == len(data) and store.get("checkpoint/r/big") == data
    head = store.client.head_object(Bucket=BUCKET, Key=store.object_key("checkpoint/r/big"))
    assert head["ETag"].strip('"').endswith("-3")  # S3's mark of a multipart upload


def test_an_unreachable_s3_service_is_a_store_error() -> None:
    store = S3Store(BUCKET, endpoint_url=f"http://127.0.0.1:{free_port()}", attempts=1, **KEYS)
    for call in (
        lambda: store.put("a/b", b"x"),
        lambda: store.get("a/b"),
        lambda: store.size("a/b"),
    ):
        with pytest.raises(StoreError):
            call()


# --- settings -----------------------------------------------------------------------------------

PROD = dict(
    profile="production",
    database_url="postgresql+psycopg://db/cogrl",
    broker_url="redis://r:6379/0",
    secret_key="s" * 40,
)


def test_settings_name_the_store() -> None:
    assert Settings().artifact_store == "file"
    s = Settings(artifact_store="s3://my-bucket/cogrl/prod", s3_endpoint_url="http://minio:9000")
    assert (s.s3_bucket, s.s3_prefix) == ("my-bucket", "cogrl/prod")
    assert Settings(artifact_store="s3://my-bucket").s3_prefix == ""
    for bad in ("s3://", "s3://UPPER/x", "gs://bucket", "files", "s3://a"):
        with pytest.raises(ValueError, match="COGRL_ARTIFACT_STORE"):
            Settings(artifact_store=bad)
    store = store_module.store_from(s)
    assert isinstance(store, S3Store) and (store.bucket, store.prefix) == (
        "my-bucket",
        "cogrl/prod",
    )
    assert isinstance(store_module.store_from(Settings()), FileStore)


def test_production_refuses_an_s3_store_without_credentials() -> None:
    for missing in ({}, {"s3_access_key_id": "k"}, {"s3_secret_access_key": "s"}):
        with pytest.raises(ValueError, match="COGRL_S3_ACCESS_KEY_ID and COGRL_S3_SECRET"):
            Settings(**PROD, artifact_store="s3://bucket/p", **missing)  # type: ignore[arg-type]
    keyed = Settings(  # type: ignore[arg-type]
        **PROD, artifact_store="s3://bucket/p", s3_access_key_id="k", s3_secret_access_key="s"
    )
    assert keyed.s3_bucket == "bucket"
    assert Settings(**PROD).artifact_store == "file"  # type: ignore[arg-type]


# --- rows and objects ---------------------------------------------------------------------------


def save(session: Any, content: bytes, **more: Any) -> Artifact:
    return artifacts.save_artifact(
        session,
        kind=more.pop("kind", ArtifactKind.EPISODE),
        content=content,
        filename="episode-r.npz",
        media_type="application/x-npz",
        job_id=None,
        run_id=more.pop("run_id", "r" * 32),
        **more,
    )


def test_a_saved_artifact_is_an_object_and_a_row_without_bytes(
    configured: ArtifactStore, db: Any
) -> None:
    data = os.urandom(5000)
    art = save(db, data)
    db.commit()
    assert art.content is None and art.key and art.key.startswith("episode/" + "r" * 32 + "/")
    assert art.key.endswith(".npz") and art.size == 5000
    assert configured.get(art.key) == data and artifacts.artifact_bytes(art) == data
    blob = artifacts.Blob.of(art)
    assert b"".join(artifacts.artifact_stream(blob)) == data
    assert b"".join(artifacts.artifact_stream(blob, 100, 200)) == data[100:200]


def test_reads_check_the_sha256(configured: ArtifactStore, db: Any) -> None:
    art = save(db, b"the bytes written")
    db.commit()
    assert art.key is not None
    configured.put(art.key, b"the bytes altered")  # the store changed them behind the row's back
    with pytest.raises(ArtifactCorrupt, match="do not match the sha256"):
        artifacts.artifact_bytes(art)
    stream = artifacts.artifact_stream(artifacts.Blob.of(art))
    with pytest.raises(ArtifactCorrupt):
        list(stream)
    # A part cannot be checked against the whole file's hash: it is served as stored.
    assert b"".join(artifacts.artifact_stream(artifacts.Blob.of(art), 4, 9)) == b"bytes"
    configured.delete(art.key)
    with pytest.raises(ObjectMissing):
        artifacts.artifact_bytes(art)


def test_a_row_written_before_the_store_is_read_from_its_content(
    configured: ArtifactStore, db: Any
) -> None:
    import hashlib

    old = Artifact(
        kind="episode",
        media_type="application/x-npz",
        filename="e.npz",
        size=6,
        sha256=hashlib.sha256(b"before").hexdigest(),
        content=b"before",
        run_id="old",
    )
    db.add(old)
    db.flush()
    assert old.key is None and artifacts.artifact_bytes(old) == b"before"
    assert b"".join(artifacts.artifact_stream(artifacts.Blob.of(old), 1, 4)) == b"efo"


def test_a_checkpoint_moves_to_a_new_key_and_the_old_goes_after_the_commit(
    configured: ArtifactStore, db: Any
) -> None:
    first = save(db, b"checkpoint 1", kind=ArtifactKind.CHECKPOINT)
    db.commit()
    key1 = first.key
    assert key1 is not None
    second = save(db, b"checkpoint 2", kind=ArtifactKind.CHECKPOINT, artifact_id=first.id)
    key2 = second.key
    assert second.id == first.id and key2 != key1 and key2 is not None
    # Until the row's change commits, both objects are there: a reader of the committed row
    # still finds the first.
    assert configured.get(key1) == b"checkpoint 1" and configured.get(key2) == b"checkpoint 2"
    db.commit()
    assert not configured.exists(key1) and artifacts.artifact_bytes(second) == b"checkpoint 2"


def test_a_transaction_that_does_not_commit_leaves_no_object(
    configured: ArtifactStore, db: Any
) -> None:
    kept = save(db, b"kept", kind=ArtifactKind.CHECKPOINT)
    db.commit()
    again = save(db, b"never committed", kind=ArtifactKind.CHECKPOINT, artifact_id=kept.id)
    new_key = again.key
    assert new_key is not None
    db.rollback()
    assert not configured.exists(new_key)
    db.refresh(kept)
    assert artifacts.artifact_bytes(kept) == b"kept"  # the row and its object, as committed


def test_a_deleted_row_takes_its_object_once_the_deletion_commits(
    configured: ArtifactStore, db: Any
) -> None:
    art = save(db, b"doomed")
    db.commit()
    key = art.key
    assert key is not None
    artifacts.delete_artifacts(db, [art])
    assert configured.exists(key)
    db.commit()
    assert not configured.exists(key)


def test_a_checkpoint_that_fails_to_upload_leaves_the_run_on_the_previous_one(
    configured: ArtifactStore, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A worker that dies (or a store that fails) mid-write: the row still names the previous
    checkpoint, whole; nothing half-written is ever named."""
    art = save(db, b"previous", kind=ArtifactKind.CHECKPOINT)
    db.commit()

    def dies(key: str, data: bytes) -> None:
        raise StoreError("connection reset mid-upload")

    monkeypatch.setattr(configured, "put", dies)
    with pytest.raises(StoreError):
        save(db, b"next", kind=ArtifactKind.CHECKPOINT, artifact_id=art.id)
    db.rollback()
    db.refresh(art)
    assert artifacts.artifact_bytes(art) == b"previous"


# --- downloads stream, and answer byte ranges ---------------------------------------------------


@pytest.fixture
def served(configured: ArtifactStore, keyed: Any, db: Any) -> tuple[Any, dict[str, str], Any]:
    """The production app in process on the configured store, a policy trained for real (tiny)
    with its exports, an episode and a picture, and a key that may read them."""
    from tests.test_act import key, policy_of
    from worker.recording import EpisodeFiles, store_episode

    owner, auth = key(db, "submit")
    policy = policy_of(db, "crl_cbam", owner)
    pictures = {"png": b"\x89PNG\r\n\x1a\n" + os.urandom(3000), "svg": b"<svg>" + b" " * 900}
    store_episode(db, EpisodeFiles(os.urandom(20_000), pictures), policy.job_id, policy.run_id)
    db.commit()
    return keyed, auth, policy


def stored_bytes(db: Any, policy: Any, kind: str, media_type: str | None = None) -> bytes:
    art = (
        db.get(Artifact, policy.artifact_id)
        if kind == "policy"
        else artifacts.newest_run_artifact(db, policy.run_id, ArtifactKind(kind), media_type)
    )
    assert art is not None and art.key is not None and art.content is None  # in the store
    return artifacts.artifact_bytes(art)


ROUTES = [
    ("checkpoint", "policy", None),
    ("episode", "episode", None),
    ("trajectory.png", "picture", "image/png"),
    ("trajectory.svg", "picture", "image/svg+xml"),
    ("export?format=onnx", "onnx", None),
    ("export?format=torchscript", "torchscript", None),
]


def test_downloads_stream_whole_files_and_byte_ranges(served: Any, db: Any) -> None:
    client, auth, policy = served
    for path, kind, media in ROUTES:
        url = f"/v1/policies/{policy.id}/{path}"
        data = stored_bytes(db, policy, kind, media)
        size = len(data)
        whole = client.get(url, headers=auth)
        assert whole.status_code == 200 and whole.content == data, (path, whole.text[:200])
        assert whole.headers["accept-ranges"] == "bytes"
        assert whole.headers["content-length"] == str(size)
        etag = whole.headers["etag"]
        for asked, (start, end) in {
            "bytes=0-0": (0, 1),
            "bytes=10-99": (10, 100),
            f"bytes=100-{size + 500}": (100, size),  # a last byte past the end is cut to it
            "bytes=200-": (200, size),
            "bytes=-50": (size - 50, size),
            f"bytes=-{size * 2}": (0, size),
        }.items():
            part = client.get(url, headers={**auth, "Range": asked})
            assert part.status_code == 206, (path, asked, part.text[:200])
            assert part.content == data[start:end], (path, asked)
            assert part.headers["content-range"] == f"bytes {start}-{end - 1}/{size}"
            assert part.headers["content-length"] == str(end - start)
        # The range only while the file is the one the client has (If-Range), else all of it.
        same = client.get(url, headers={**auth, "Range": "bytes=0-9", "If-Range": f'"{etag}"'})
        assert same.status_code == 206 and same.content == data[:10]
        other = client.get(url, headers={**auth, "Range": "bytes=0-9", "If-Range": '"other"'})
        assert other.status_code == 200 and other.content == data


def test_a_range_past_the_end_is_a_416_problem(served: Any, db: Any) -> None:
    client, auth, policy = served
    size = len(stored_bytes(db, policy, "episode"))
    for asked in (f"bytes={size}-", f"bytes={size + 10}-{size + 20}", "bytes=-0"):
        resp = client.get(f"/v1/policies/{policy.id}/episode", headers={**auth, "Range": asked})
        assert resp.status_code == 416, (asked, resp.text)
        assert resp.headers["content-type"] == "application/problem+json"
        assert resp.headers["content-range"] == f"bytes */{size}"
        body = resp.json()
        assert body["status"] == 416 and body["title"].endswith("Range Not Satisfiable")
        assert str(size) in body["detail"] and body["instance"].endswith("/episode")


def test_a_range_header_that_is_not_one_byte_range_is_ignored(served: Any, db: Any) -> None:
    client, auth, policy = served
    data = stored_bytes(db, policy, "episode")
    for asked in ("bytes=9-3", "bytes=0-1,5-6", "items=0-1", "bytes=x-y", "bytes=-", "bytes"):
        resp = client.get(f"/v1/policies/{policy.id}/episode", headers={**auth, "Range": asked})
        assert resp.status_code == 200 and resp.content == data, asked


def test_parse_range() -> None:
    from app.downloads import Unsatisfiable, parse_range

    assert parse_range(None, 10) is None and parse_range("", 10) is None
    assert parse_range("bytes=2-5", 10) == (2, 6)
    assert parse_range(" bytes = 2 - ", 10) == (2, 10)
    assert parse_range("bytes=-3", 10) == (7, 10)
    for bad in ("bytes=10-", "bytes=-0", "bytes=0-0"):
        with pytest.raises(Unsatisfiable):
            parse_range(bad, 10 if bad != "bytes=0-0" else 0)


def test_a_store_that_is_away_answers_503_and_a_lost_object_500(
    served: Any, db: Any, configured: ArtifactStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    client, auth, policy = served
    url = f"/v1/policies/{policy.id}/checkpoint"
    art = db.get(Artifact, policy.artifact_id)

    def away(*args: Any) -> Any:
        raise StoreError("connection refused")

    with monkeypatch.context() as m:
        m.setattr(configured, "open_range", away)
        resp = client.get(url, headers=auth)
    assert resp.status_code == 503 and resp.headers["retry-after"] == "2"
    assert resp.json()["type"] == "urn:cogrl:problem:store-unavailable"
    configured.delete(art.key)
    resp = client.get(url, headers=auth)
    assert resp.status_code == 500 and resp.json()["type"] == "urn:cogrl:problem:internal"


# --- moving the bytes of rows written before the store ------------------------------------------


@pytest.fixture
def scratch() -> Iterator[str]:
    """A database of its own at head, for commands that commit."""
    from app.db import engine_for
    from app.migrate import migrate_database
    from tests.conftest import create_database, drop_database

    name = f"cogrl_store_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    migrate_database(url)
    yield url
    engine_for(url).dispose()
    drop_database(name)


def old_rows(url: str, contents: list[bytes]) -> list[str]:
    """Rows written the old way: bytes in `content`, no key."""
    import hashlib

    from sqlalchemy.orm import Session

    from app.db import engine_for

    with Session(engine_for(url)) as s, s.begin():
        rows = [
            Artifact(
                kind=("policy", "checkpoint", "episode", "picture")[i % 4],
                media_type="application/octet-stream",
                filename=f"file-{i}.bin",
                size=len(c),
                sha256=hashlib.sha256(c).hexdigest(),
                content=c,
                run_id=f"run{i}",
            )
            for i, c in enumerate(contents)
        ]
        s.add_all(rows)
        s.flush()
        return [r.id for r in rows]


def rows_of(url: str, ids: list[str]) -> dict[str, Artifact]:
    from sqlalchemy.orm import Session

    from app.db import engine_for

    with Session(engine_for(url), expire_on_commit=False) as s:
        return {i: a for i in ids if (a := s.get(Artifact, i)) is not None}


def cogrl(*args: str) -> Any:
    from typer.testing import CliRunner

    from worker.cli import cli

    return CliRunner().invoke(cli, list(args))


def test_migrate_moves_old_rows_into_the_store_and_back(
    configured: ArtifactStore, scratch: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from alembic import command
    from sqlalchemy import func, select
    from sqlalchemy.orm import Session

    from app.db import engine_for
    from app.migrate import alembic_config

    contents = [os.urandom(n) for n in (10, 2000, 70_000, 1, 333)]
    ids = old_rows(scratch, contents)
    before = {i: artifacts.artifact_bytes(a) for i, a in rows_of(scratch, ids).items()}
    assert list(before.values()) == contents

    # The store fails in the second batch: the first is committed, every row stays readable.
    real_put, puts = configured.put, []

    def flaky(key: str, data: bytes) -> None:
        puts.append(key)
        if len(puts) == 3:
            raise StoreError("connection reset")
        real_put(key, data)

    monkeypatch.setattr(configured, "put", flaky)
    res = cogrl("artifacts", "migrate", "--batch", "2", "--database-url", scratch)
    assert res.exit_code == 1 and "run the command again" in res.output, res.output
    rows = rows_of(scratch, ids)
    assert sorted(a.key is not None for a in rows.values()) == [False] * 3 + [True] * 2
    assert all(artifacts.artifact_bytes(a) == before[i] for i, a in rows.items())
    monkeypatch.setattr(configured, "put", real_put)

    # A re-run goes on; one row whose bytes are not its sha256 is refused and left as it is.
    (bad,) = old_rows(scratch, [b"x"])
    with Session(engine_for(scratch)) as s, s.begin():
        s.get(Artifact, bad).sha256 = "0" * 64
    res = cogrl("artifacts", "migrate", "--batch", "2", "--database-url", scratch)
    assert res.exit_code == 1 and f"artifact {bad}: its bytes do not match" in res.output
    assert "3 artifact(s)" in res.output, res.output
    rows = rows_of(scratch, ids)
    for i, art in rows.items():
        assert art.content is None and art.key is not None and art.key.endswith(f"{i}.bin")
        assert configured.get(art.key) == before[i] and artifacts.artifact_bytes(art) == before[i]
    with Session(engine_for(scratch)) as s, s.begin():
        s.delete(s.get(Artifact, bad))
    res = cogrl("artifacts", "migrate", "--database-url", scratch)
    assert res.exit_code == 0 and "done: 0 artifact(s)" in res.output, res.output
    with Session(engine_for(scratch)) as s:  # PostgreSQL holds no artifact bytes
        assert s.scalar(select(func.count()).where(Artifact.content.is_not(None))) == 0

    # Below 0014 the rows must hold their bytes: the downgrade refuses until --reverse.
    cfg = alembic_config(scratch)
    with pytest.raises(RuntimeError, match="cogrl artifacts migrate --reverse"):
        command.downgrade(cfg, "0013")
    keys = [a.key for a in rows.values()]
    res = cogrl("artifacts", "migrate", "--reverse", "--batch", "2", "--database-url", scratch)
    assert res.exit_code == 0 and "5 artifact(s)" in res.output, res.output
    rows = rows_of(scratch, ids)
    assert all(a.key is None and bytes(a.content or b"") == before[i] for i, a in rows.items())
    assert not any(configured.exists(k) for k in keys if k)  # the objects went after the commit
    command.downgrade(cfg, "0013")
    command.upgrade(cfg, "head")
    assert {i: artifacts.artifact_bytes(a) for i, a in rows_of(scratch, ids).items()} == before


def test_migrate_leaves_a_row_rewritten_meanwhile_as_it_is(
    configured: ArtifactStore, scratch: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A worker saves a new checkpoint into the store while the batch uploads the old bytes: its
    row keeps naming the new object, and the batch's upload is removed."""
    from sqlalchemy.orm import Session

    from app.artifacts.moving import to_store
    from app.artifacts.service import new_key
    from app.db import engine_for

    (art_id,) = old_rows(scratch, [b"old checkpoint"])
    engine = engine_for(scratch)
    real_put, saving = configured.put, []

    def worker_saves_meanwhile(key: str, data: bytes) -> None:
        real_put(key, data)
        if not saving:  # the batch's upload: the worker's save lands before its UPDATE
            saving.append(key)
            with Session(engine) as w, w.begin():
                save(w, b"new checkpoint", kind=ArtifactKind.CHECKPOINT, artifact_id=art_id)

    monkeypatch.setattr(configured, "put", worker_saves_meanwhile)
    with Session(engine) as s, s.begin():
        done = to_store(s, 10)
    assert done.moved == 0 and saving == [new_key("policy", "run0", "file-0.bin", art_id)]
    art = rows_of(scratch, [art_id])[art_id]
    assert art.content is None and art.key != saving[0] and not configured.exists(saving[0])
    assert artifacts.artifact_bytes(art) == b"new checkpoint"


# --- retention ----------------------------------------------------------------------------------


def finished_job(
    db: Any, *, restarts: int = 2, days_ago: float = 0, cancel: bool = False, owner: str = "o"
) -> Any:
    """A job through the state machine, each run with its recordings and a real (tiny) policy;
    `cancel`: its last run is cancelled, so the job is, and files no case result."""
    from datetime import timedelta

    from app.db import utcnow
    from app.jobs import runs as job_runs
    from app.jobs import service as jobs
    from app.jobs.schemas import JobIn
    from tests.test_act import METRICS
    from tests.test_export import tiny, trained
    from worker.recording import EpisodeFiles, store_episode

    job = jobs.create_job(
        db,
        JobIn(
            preset="formation-5",
            algorithm="crl_cbam",
            hyperparameters=tiny("crl_cbam"),
            budget={"env_steps": 200},
            restarts=restarts,
        ).submission(),
        owner=owner,
    )
    job.cancel_requested = cancel
    for i, run in enumerate(job.runs):
        assert job_runs.claim_run(db, run.id, "w") is not None
        files = EpisodeFiles(os.urandom(500), {"png": os.urandom(100), "svg": b"<svg/>"})
        store_episode(db, files, job.id, run.id)
        last = i == len(job.runs) - 1
        job_runs.finish_run(
            db,
            run,
            "cancelled" if cancel and last else "succeeded",
            metrics=METRICS,
            curve=[],
            policy_blob=trained("crl_cbam"),
            wall_s=1.0,
            env_steps=200,
            worker="w",
        )
    db.flush()
    db.refresh(job)
    job.created_at = utcnow() - timedelta(days=days_ago)
    db.flush()
    return job


def run_with_checkpoint(db: Any, status: str | None) -> tuple[Any, str]:
    """A run holding a checkpoint in the store, then finished with `status` (None: running)."""
    from app.jobs import runs as job_runs
    from app.jobs import service as jobs
    from app.jobs.schemas import JobIn
    from tests.test_export import tiny

    job = jobs.create_job(
        db,
        JobIn(
            preset="formation-5",
            algorithm="crl_cbam",
            hyperparameters=tiny("crl_cbam"),
            budget={"env_steps": 200},
            restarts=1,
        ).submission(),
        owner="o",
    )
    run = job.runs[0]
    assert job_runs.claim_run(db, run.id, "w") is not None
    art = save(db, b"resumable state", kind=ArtifactKind.CHECKPOINT, run_id=run.id)
    run.checkpoint_id = art.id
    db.flush()
    if status is not None:
        job_runs.finish_run(db, run, status, error="boom", worker="w")
    db.flush()
    assert art.key is not None
    return run, art.key


def kinds_left(db: Any, run_id: str) -> set[str]:
    return artifacts.artifact_kinds(db, run_id)


def test_retention_keeps_what_cases_and_results_point_to(
    configured: ArtifactStore, db: Any
) -> None:
    from app.artifacts.retention import prune
    from app.models import PolicyRecord

    old = finished_job(db, days_ago=40)  # a case's result: its best restart is shown there
    cancelled = finished_job(db, days_ago=40, cancel=True)  # no case points to it
    recent = finished_job(db, days_ago=1)
    failed, failed_key = run_with_checkpoint(db, "failed")
    running, running_key = run_with_checkpoint(db, None)
    db.commit()
    assert old.status == "succeeded" and cancelled.status == "cancelled"
    objects = {
        a.id: a.key
        for a in db.query(Artifact).filter(
            Artifact.job_id.in_([old.id, cancelled.id, recent.id, failed.job_id, running.job_id])
        )
    }
    policies = {p.artifact_id for p in db.query(PolicyRecord)}

    # No retention set: only the checkpoint of the run that is over goes.
    counts = prune(db)
    assert counts["checkpoint"] >= 1 and counts["episode"] == counts["picture"] == 0
    assert not configured.exists(failed_key) and configured.exists(running_key)
    db.refresh(failed)
    db.refresh(running)
    assert failed.checkpoint_id is None and running.checkpoint_id is not None

    counts = prune(db, retention_days=30)
    best = db.get(PolicyRecord, old.result["policy_id"]).run_id
    other = next(r.id for r in old.runs if r.id != best)
    recordings = {"episode", "picture"}
    assert recordings <= kinds_left(db, best)  # the case points to it
    assert not recordings & kinds_left(db, other)  # the same job's other restart: pruned
    assert all(not recordings & kinds_left(db, r.id) for r in cancelled.runs)
    assert all(recordings <= kinds_left(db, r.id) for r in recent.runs)  # not old enough
    assert counts["episode"] == 1 + 2 and counts["picture"] == 2 * (1 + 2)
    # Policies stay, every one, with their objects; so does every object a row still names.
    left = {a.id: a.key for a in db.query(Artifact)}
    assert policies <= set(left)
    for art_id, key in objects.items():
        assert configured.exists(key) == (art_id in left), art_id
    assert all(artifacts.artifact_bytes(db.get(Artifact, p)) for p in policies)


def test_beat_prunes_once_per_tick_and_the_command_prunes_now(
    configured: ArtifactStore, scratch: str
) -> None:
    from sqlalchemy.orm import Session

    from app.db import engine_for
    from app.queue import PRUNE_ARTIFACTS, celery_app
    from app.settings import get_settings
    from worker import tasks

    schedule = celery_app().conf.beat_schedule
    assert any(entry["task"] == PRUNE_ARTIFACTS for entry in schedule.values())
    routes = celery_app().conf.task_routes
    assert routes[PRUNE_ARTIFACTS]["queue"] == get_settings().housekeeping_queue

    # The task on the test database, committed (as beat's worker runs it).
    from sqlalchemy import delete

    from app.db import session_factory
    from app.models import ScheduleTick

    with session_factory()() as s, s.begin():
        s.execute(delete(ScheduleTick).where(ScheduleTick.name == "prune_artifacts"))
        run, key = run_with_checkpoint(s, "failed")
    counts = tasks.prune_artifacts()
    assert counts["checkpoint"] >= 1 and not configured.exists(key)
    assert tasks.prune_artifacts() == {}  # this hour's tick is claimed

    # The command, on a database of its own.
    with Session(engine_for(scratch)) as s, s.begin():
        _, key = run_with_checkpoint(s, "cancelled")
    res = cogrl("artifacts", "prune", "--days", "30", "--database-url", scratch)
    assert res.exit_code == 0 and "pruned" in res.output, res.output
    assert not configured.exists(key)


# --- a job through real processes, on each store ------------------------------------------------


def stack_env(kind: str, url: str | None) -> dict[str, str]:
    """A stack's store: the file store under its own data directory, or a prefix of moto's
    bucket (the API and the worker reach it over HTTP, as they would a real service)."""
    if kind == "file":
        return {"COGRL_ARTIFACT_STORE": "file"}
    return settings_env(kind, Path("."), url)


def store_of(kind: str, env: dict[str, str]) -> ArtifactStore:
    """The store a stack writes to, seen from the test."""
    if kind == "file":
        return FileStore(Path(env["COGRL_DATA_DIR"]).resolve() / "artifacts")
    bucket, _, prefix = env["COGRL_ARTIFACT_STORE"].removeprefix("s3://").partition("/")
    return S3Store(bucket, prefix, endpoint_url=env["COGRL_S3_ENDPOINT_URL"], **KEYS)


@pytest.mark.e2e
@pytest.mark.parametrize("kind", ["file", "s3"])
def test_a_job_keeps_its_files_in_the_store_and_they_download_whole_or_in_part(
    kind: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    import hashlib

    import httpx
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from app.db import engine_for
    from app.models import PolicyRecord, Run
    from tests.conftest import TINY_HP, new_stack, wait_for

    url = request.getfixturevalue("moto_url") if kind == "s3" else None
    with new_stack(tmp_path, **stack_env(kind, url)) as stack:
        stack.start_api()
        stack.start_worker()
        store = store_of(kind, stack.env)
        body = {
            "preset": "formation-5",
            "algorithm": "crl_cbam",  # named: no target, so it trains its whole budget
            "hyperparameters": TINY_HP,
            "budget": {"env_steps": 4000},
            "restarts": 1,
            "eval_episodes": 3,
        }
        resp = httpx.post(f"{stack.url}/v1/jobs", json=body, timeout=30)
        assert resp.status_code == 202, resp.text
        job_id = resp.json()["id"]
        engine = engine_for(stack.env["DATABASE_URL"])

        # While it trains, its checkpoints land in the store, each save under a key of its own.
        seen: dict[str, bool] = {}

        def watch() -> bool:
            with Session(engine) as s:
                run = s.scalar(select(Run).where(Run.job_id == job_id))
                art = s.get(Artifact, run.checkpoint_id) if run and run.checkpoint_id else None
                if art is not None and art.key is not None and art.key not in seen:
                    assert art.content is None and art.kind == "checkpoint"
                    seen[art.key] = store.exists(art.key)
                return run is not None and run.status in ("succeeded", "failed", "cancelled")

        wait_for(watch, 300, 0.05, "the run to finish")
        job = httpx.get(f"{stack.url}/v1/jobs/{job_id}", timeout=10).json()
        assert job["status"] == "succeeded", (job["error"], stack.log("worker")[-3000:])
        assert seen and any(seen.values()), seen  # saved into the store while it trained
        assert not any(store.exists(k) for k in seen)  # each replaced one went, and the last too

        policy_id = job["result"]["policy_id"]
        with Session(engine) as s:
            policy = s.get(PolicyRecord, policy_id)
            assert policy is not None
            rows = {
                "checkpoint": s.get(Artifact, policy.artifact_id),
                "episode": artifacts.newest_run_artifact(s, policy.run_id, ArtifactKind.EPISODE),
                "trajectory.png": artifacts.newest_run_artifact(
                    s, policy.run_id, ArtifactKind.PICTURE, "image/png"
                ),
                "export?format=onnx": artifacts.newest_run_artifact(
                    s, policy.run_id, ArtifactKind.ONNX
                ),
            }
            assert s.scalar(select(Artifact.id).where(Artifact.content.is_not(None))) is None
            kinds = {a.kind for a in s.scalars(select(Artifact).where(Artifact.job_id == job_id))}
        assert "checkpoint" not in kinds and {"policy", "episode", "picture", "onnx"} <= kinds
        for path, art in rows.items():
            assert art is not None and art.key is not None and art.content is None, path
            data = store.get(art.key)
            assert hashlib.sha256(data).hexdigest() == art.sha256 and len(data) == art.size
            got = httpx.get(f"{stack.url}/v1/policies/{policy_id}/{path}", timeout=30)
            assert got.status_code == 200 and got.content == data, path  # byte for byte
            assert got.headers["accept-ranges"] == "bytes" and got.headers["etag"] == art.sha256
            part = httpx.get(
                f"{stack.url}/v1/policies/{policy_id}/{path}",
                headers={"Range": "bytes=5-104"},
                timeout=30,
            )
            assert part.status_code == 206 and part.content == data[5:105], path
            assert part.headers["content-range"] == f"bytes 5-104/{len(data)}"
        engine.dispose()
