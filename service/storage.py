"""The object store of record for raw data, uploads and results (``[storage] url``), beside the data directory.

Without ``[storage] url`` (the default) the data directory is the only copy, as it always was: nothing here runs
and nothing more is imported. With ``url = "s3://BUCKET/PREFIX"`` (S3 or an S3-compatible store, through fsspec
and s3fs) or ``"file:///DIR"`` (a directory, e.g. a mount other machines share), the data directory stays the
working copy (acquisition and processing write there first, atomically) and the store is the copy of record that
other instances and the workers of a cluster read. Objects have the data directory's layout under the prefix::

    PREFIX/jobs/ID/job.json, raw/frame_0000.tiff ..., results/depth.tiff ...   (published when the job ends)
    PREFIX/jobs/ID/manifest.json                                               (written last)
    PREFIX/uploads/ID/stack.EXT, manifest.json                                 (before the upload's record)
    PREFIX/partial/...                                                         (uploads under way)

Atomicity: each object is uploaded under a key of its own below ``partial/``, its size checked there, and only then
moved (a server-side copy, then the temporary key deleted) to its final key. S3 makes an object visible only once
its PUT (or its multipart upload's completion) has succeeded, and a copy likewise, so an interrupted upload leaves
at most an object or an unfinished multipart upload under ``partial/`` and nothing under a final key; on a
``file://`` store the move is a rename. A set's ``manifest.json`` (each file's size and SHA-256) goes last: a job
or upload whose manifest is missing is not (completely) in the store, and every read checks the bytes it got
against the manifest or the results index, so a corrupted or replaced object is refused naming it
(:class:`ChecksumMismatch`), never passed on.

Credentials are never in the configuration (``GET /api/v1/config`` shows it): s3fs (botocore) takes them from the
environment of the process that reads or writes, ``AWS_ACCESS_KEY_ID`` and ``AWS_SECRET_ACCESS_KEY``, or a
credentials file (``AWS_SHARED_CREDENTIALS_FILE``, ``[storage] profile``). A Dask worker reads a stack with the
``[storage]`` section the task carries (URL, endpoint, region: no secrets) and the credentials of its own
environment.
"""

from __future__ import annotations

import hashlib
import json
import logging
import tempfile
import threading
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import Callable, Iterable, Iterator, TypeVar

from drivers.config import StorageConfig
from service.files import DataDir, atomic_path, sha256_of

log = logging.getLogger("omm3d.storage")
T = TypeVar("T")

MANIFEST = "manifest.json"
PARTIAL = "partial"
"""Where objects are uploaded before they are moved to their final keys (a bucket lifecycle rule may expire it)."""
_CHUNK = 1 << 20
PARALLEL_OBJECTS = 8
"""Objects of a set uploaded or downloaded at once: each costs a few requests that mostly wait on the store."""
PART_BYTES = 16 << 20
"""Part size of a multipart upload (S3's minimum is 5 MiB): stacks and results of tens of MB go in a few parts."""
# A store that does not answer must fail the job within seconds, not after botocore's default 60 s x retries.
_S3_CLIENT = {"connect_timeout": 5, "read_timeout": 60, "retries": {"max_attempts": 2, "mode": "standard"}}


class StorageError(ValueError):
    """The object store could not be reached, or refused or lost an object; the message names the store or the
    object. A ``ValueError``, so a job reports it as its failure."""


class NotStored(StorageError):
    """An object, or a set's manifest, is not in the store."""


class ChecksumMismatch(StorageError):
    """An object's bytes are not those recorded for it: it is refused."""


class ObjectStore:
    """The store at ``config.url``: objects by key (a path relative to the data directory, ``/``-separated)."""

    def __init__(self, config: StorageConfig) -> None:
        self.config = config
        self.base = config.url.rstrip("/")
        scheme, _, rest = self.base.partition("://")
        self._root = rest.rstrip("/")  # the fsspec path of the prefix: BUCKET/PREFIX, or /DIR
        if scheme == "s3":
            import s3fs  # only with an s3:// store: the default path needs no S3 client

            options = {"profile": config.profile} if config.profile else {}
            self.fs = s3fs.S3FileSystem(endpoint_url=config.endpoint_url, use_listings_cache=False,
                                        client_kwargs={"region_name": config.region} if config.region else {},
                                        config_kwargs=_S3_CLIENT, skip_instance_cache=True, **options)
            self.where = f"the object store at {config.endpoint_url or 'AWS S3'} ({self.base})"
            self._put = {"chunksize": PART_BYTES}
        else:
            from fsspec.implementations.local import LocalFileSystem

            self.fs = LocalFileSystem(auto_mkdir=True)
            self.where = f"the object store {self.base}"
            self._put = {}

    # -- objects ---------------------------------------------------------------------------------------------
    def url(self, key: str) -> str:
        """The object's URL (``s3://BUCKET/PREFIX/KEY``)."""
        return f"{self.base}/{_checked(key)}"

    def _path(self, key: str) -> str:
        return f"{self._root}/{_checked(key)}"

    def _failed(self, exc: Exception, key: str, doing: str) -> StorageError:
        """``exc`` of an fsspec call on ``key`` as a :class:`StorageError` naming the object and the store."""
        if isinstance(exc, StorageError):
            return exc
        if isinstance(exc, FileNotFoundError) and doing == "reading":
            return NotStored(f"{self.url(key)} is not in {self.where}")
        return StorageError(f"{doing} {self.url(key)}: {self.where} failed: {type(exc).__name__}: {exc}")

    def put(self, key: str, source: Path) -> None:
        """Upload the file ``source`` as ``key``: under a temporary key first, moved once complete."""
        size = source.stat().st_size
        partial = f"{PARTIAL}/{uuid.uuid4().hex}-{PurePosixPath(key).name}"
        try:
            self.fs.put_file(str(source), self._path(partial), **self._put)
        except Exception as exc:  # nothing under the temporary key (s3fs aborts a multipart upload that fails)
            raise self._failed(exc, key, "uploading") from None
        try:
            stored = self.fs.info(self._path(partial))["size"]
            if stored != size:
                raise StorageError(f"uploading {self.url(key)}: {self.where} holds {stored} of its {size} bytes")
            self.fs.mv(self._path(partial), self._path(key))
        except Exception as exc:
            self._discard(partial)
            raise self._failed(exc, key, "uploading") from None

    def _discard(self, key: str) -> None:
        try:
            self.fs.rm_file(self._path(key))
        except Exception:  # already gone, or the store is away: a lifecycle rule on partial/ removes it
            pass

    def get(self, key: str, target: Path, sha256: str) -> None:
        """Download ``key`` to the file ``target`` (atomically), streaming, checked against ``sha256``."""
        digest = hashlib.sha256()
        try:
            with atomic_path(target) as tmp, self.fs.open(self._path(key), "rb") as source, tmp.open("wb") as out:
                while chunk := source.read(_CHUNK):
                    digest.update(chunk)
                    out.write(chunk)
                out.flush()
                _verify(self.url(key), digest.hexdigest(), sha256)
        except Exception as exc:
            raise self._failed(exc, key, "reading") from None

    def read(self, key: str, sha256: str | None = None) -> bytes:
        """The bytes of a small object, checked against ``sha256`` when given."""
        try:
            data = self.fs.cat_file(self._path(key))
        except Exception as exc:
            raise self._failed(exc, key, "reading") from None
        if sha256 is not None:
            _verify(self.url(key), hashlib.sha256(data).hexdigest(), sha256)
        return data

    def write(self, key: str, data: bytes) -> None:
        """Store ``data`` as ``key`` (through a temporary file and :meth:`put`)."""
        with tempfile.TemporaryDirectory(prefix="omm3d-store-") as tmp:
            path = Path(tmp) / "object"
            path.write_bytes(data)
            self.put(key, path)

    def exists(self, key: str) -> bool:
        try:
            return self.fs.exists(self._path(key))
        except Exception as exc:
            raise self._failed(exc, key, "looking for") from None

    def list(self, prefix: str) -> dict[str, int]:
        """Key -> size of the objects under ``prefix`` (a directory of keys)."""
        base = self._path(prefix).rstrip("/")
        try:
            found = self.fs.find(base, detail=True)
        except FileNotFoundError:
            return {}
        except Exception as exc:
            raise self._failed(exc, prefix, "listing") from None
        return {name[len(self._root) + 1:]: info["size"] for name, info in found.items()}

    def delete(self, prefix: str) -> int:
        """Delete the objects under ``prefix``; returns how many there were."""
        keys = list(self.list(prefix))
        if keys:
            try:
                self.fs.rm([self._path(key) for key in keys])
            except Exception as exc:
                raise self._failed(exc, prefix, f"deleting {len(keys)} objects under") from None
        return len(keys)

    # -- sets: a job's or an upload's directory, with its manifest -------------------------------------------
    def publish(self, root: Path, prefix: str) -> dict[str, dict]:
        """Upload every file under ``root / prefix`` (temporary files of atomic writes excepted), then its
        ``manifest.json`` (name -> size and SHA-256); returns the manifest."""
        directory = root / prefix
        files = {path.relative_to(directory).as_posix(): path for path in sorted(directory.rglob("*"))
                 if path.is_file() and not any(part.startswith(".") for part in path.relative_to(directory).parts)}
        # (atomic_path's .tmp-* files and an upload's .stack.part are not, or not yet, data.)

        def one(name: str) -> dict:
            path = files[name]
            entry = {"size": path.stat().st_size, "sha256": sha256_of(path)}
            self.put(f"{prefix}/{name}", path)
            return entry

        manifest = dict(zip(files, _each(one, files)))
        self.write_manifest(prefix, manifest)
        return manifest

    def write_manifest(self, prefix: str, files: dict[str, dict]) -> None:
        self.write(f"{prefix}/{MANIFEST}", json.dumps({"files": files}, indent=1).encode("utf-8"))

    def manifest(self, prefix: str) -> dict[str, dict]:
        """The manifest of the set ``prefix``; :class:`NotStored` if the set is not completely in the store."""
        try:
            data = self.read(f"{prefix}/{MANIFEST}")
        except NotStored:
            raise NotStored(f"{self.url(prefix)} is not (completely) in {self.where}: it has no {MANIFEST}") from None
        try:
            return json.loads(data)["files"]
        except (ValueError, KeyError, TypeError) as exc:
            raise StorageError(f"{self.url(f'{prefix}/{MANIFEST}')} is not a manifest: {exc}") from None

    def restore(self, prefix: str, target: Path, under: str = "") -> Path:
        """Download the files of set ``prefix`` that are ``under`` (a file or directory of the set; all without)
        into ``target`` (the set's layout), each checked against the manifest; returns ``target``."""
        wanted = {name: entry for name, entry in self.manifest(prefix).items() if _within(name, under)}
        _each(lambda name: self.get(f"{prefix}/{name}", target / name, wanted[name]["sha256"]), wanted)
        return target


def _each(fn: Callable[[str], T], names: Iterable[str]) -> list[T]:
    """``fn`` of each name, :data:`PARALLEL_OBJECTS` at a time (an object's requests mostly wait for the store);
    the first failure is raised once those under way have ended, and the rest are not started (a store that is
    away fails the set within one object's retries)."""
    with ThreadPoolExecutor(PARALLEL_OBJECTS, thread_name_prefix="omm3d-storage") as pool:
        futures = [pool.submit(fn, name) for name in names]
        try:
            return [future.result() for future in futures]
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def _within(name: str, under: str) -> bool:
    """Whether the set's file ``name`` is the file or in the directory ``under`` (every file when it is empty)."""
    return not under or name == under.rstrip("/") or name.startswith(f"{under.rstrip('/')}/")


def _checked(key: str) -> str:
    parts = PurePosixPath(key).parts
    if not parts or key.startswith("/") or any(part in (".", "..") for part in parts):
        raise ValueError(f"key: {key!r} is not a relative object key")
    return key


def _verify(url: str, found: str, recorded: str) -> None:
    if found != recorded:
        raise ChecksumMismatch(f"{url} does not match its recorded SHA-256 (recorded {recorded}, stored object "
                               f"{found}): refused")


_stores: dict[str, ObjectStore] = {}
_stores_lock = threading.Lock()


def store_for(config: StorageConfig) -> ObjectStore | None:
    """The store of ``config`` (one per configuration in this process), or ``None`` without ``url``."""
    if config.url is None:
        return None
    key = config.model_dump_json()
    with _stores_lock:
        if key not in _stores:
            _stores[key] = ObjectStore(config)
        return _stores[key]


def job_prefix(job_id: str) -> str:
    return f"jobs/{job_id}"


def upload_prefix(upload_id: str) -> str:
    return f"uploads/{upload_id}"


def publish_job(data: DataDir, job_id: str) -> str | None:
    """Publish a job that has ended (its raw data, results and ``job.json``) to the store; the error, or
    ``None`` (also without a store, or when the job wrote nothing)."""
    store = store_for(data.storage)
    if store is None or not data.job(job_id).is_dir():
        return None
    try:
        store.publish(data.root, job_prefix(job_id))
    except StorageError as exc:
        log.error("job %s: %s", job_id, exc)
        return str(exc)
    return None


def stack_url(data: DataDir, relative: str, *, local: bool) -> str:
    """Where a processing step reads a stack (a job's ``raw`` directory or an upload's file, ``relative`` to the
    data directory): its local path when ``local`` (the step runs in this process) and the file is here, else its
    URL in the store (a worker elsewhere reads it from there); the local path without a store."""
    store = store_for(data.storage)
    path = data.root / relative
    if store is None or (local and path.exists()):
        return str(path)
    return store.url(relative)


@contextmanager
def fetched(config: StorageConfig | None, location: str) -> Iterator[Path]:
    """A local path of the stack at ``location`` (:func:`stack_url`): the path itself, or for a URL in the store a
    temporary copy, each file checked against its set's manifest, removed afterwards."""
    if config is None or config.url is None or not location.startswith(f"{config.url.rstrip('/')}/"):
        yield Path(location)
        return
    store = store_for(config)
    key = location[len(store.base) + 1:]
    parts = PurePosixPath(key).parts  # jobs/ID/raw or uploads/ID/stack.EXT
    prefix, under = "/".join(parts[:2]), "/".join(parts[2:])
    with tempfile.TemporaryDirectory(prefix="omm3d-stack-") as tmp:
        store.restore(prefix, Path(tmp), under)
        yield Path(tmp) / under


@contextmanager
def job_files(data: DataDir, job_id: str, *names: str) -> Iterator[Path]:
    """A directory with the job's files ``names`` (e.g. ``job.json``, ``raw/slices.jsonl``): the job's own in the
    data directory when all are there, else a temporary one with them read from the store (checked); raises
    :class:`NotStored` when the store has not got them either, and ``FileNotFoundError`` without a store."""
    local = data.job(job_id)
    store = store_for(data.storage)
    if store is None or all((local / name).exists() for name in names):
        yield local
        return
    manifest = store.manifest(job_prefix(job_id))
    with tempfile.TemporaryDirectory(prefix="omm3d-job-") as tmp:
        for name in names:
            if name not in manifest:
                raise NotStored(f"{store.url(f'{job_prefix(job_id)}/{name}')} is not in {store.where}")
            store.get(f"{job_prefix(job_id)}/{name}", Path(tmp) / name, manifest[name]["sha256"])
        yield Path(tmp)


def delete_set(data: DataDir, prefix: str, under: str = "") -> None:
    """Delete a set's objects, or those under ``under`` (the manifest written anew without them first, so that it
    never names a deleted object). A store that fails is logged, not raised: the record is already gone, and what
    remains in the store is then an orphan that no record names."""
    store = store_for(data.storage)
    if store is None:
        return
    try:
        if under:
            kept = {name: entry for name, entry in store.manifest(prefix).items() if not _within(name, under)}
            store.write_manifest(prefix, kept)
        store.delete(f"{prefix}/{under}")
    except NotStored:
        pass  # never published (a job that wrote nothing): nothing to delete
    except StorageError as exc:
        log.error("deleting %s: %s; its objects stay in the store", store.url(prefix), exc)


def local_copy(data: DataDir, key: str, sha256: str) -> Path:
    """The data directory's file ``key`` (e.g. ``jobs/ID/results/depth.tiff``), checked against ``sha256``; when
    it is missing or does not match, downloaded anew from the store (checked) first. :class:`ChecksumMismatch` for
    a local copy that does not match without a store, or a stored object that does not match either;
    :class:`NotStored` when neither has the file."""
    path = data.root / key
    if path.exists():
        found = sha256_of(path)
        if found == sha256:
            return path
        log.error("%s does not match its recorded SHA-256 (recorded %s, file %s)", path, sha256, found)
    store = store_for(data.storage)
    if store is None:
        if path.exists():
            _verify(str(path), found, sha256)
        raise NotStored(f"{path} is not in the data directory (and no [storage] url is configured)")
    store.get(key, path, sha256)
    return path
