"""Uploads: a focus stack that `process` jobs name, or a height map (X3P) to evaluate."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import shutil
import time
from pathlib import Path

from fastapi import APIRouter, Depends, Response, UploadFile

from api_schemas import Upload
from api_schemas.common import error_responses
from service import retention, storage
from service.deps import Service, admin, operator, service, viewer
from service.errors import ApiError
from service.files import write_json
from service.stacks import HEIGHT_MAP_FORMATS, StackTooLarge, inspect_isolated
from service.routers.jobs import STORE_FAILED, deleted
from service.store import KeyRecord, UploadRecord, new_id, utc

router = APIRouter(prefix="/uploads", tags=["uploads"])
_CHUNK = 1 << 20
_SPACING = "spacing.json"  # a height map's pixel spacing, which the upload record has no column for


def _spacing(svc: Service, upload_id: str) -> bytes:
    """The height map's ``spacing.json``: the local copy, or the store's (an upload made on another instance)."""
    local = svc.data.upload(upload_id) / _SPACING
    store = storage.store_for(svc.data.storage)
    if store is None or local.exists():
        return local.read_bytes()
    prefix = storage.upload_prefix(upload_id)
    try:
        return store.read(f"{prefix}/{_SPACING}", store.manifest(prefix)[_SPACING]["sha256"])
    except (storage.StorageError, KeyError) as exc:
        raise ApiError(502, f"the spacing of height map {upload_id}: {exc}", field="upload_id") from None


def _resource(record: UploadRecord, svc: Service) -> Upload:
    px_um = py_um = None
    if record.format in HEIGHT_MAP_FORMATS:
        spacing = json.loads(_spacing(svc, record.id))
        px_um, py_um = spacing["px_um"], spacing["py_um"]
    return Upload(id=record.id, filename=record.filename, format=record.format, size_bytes=record.size_bytes,
                  sha256=record.sha256, shape=record.shape, dtype=record.dtype, px_um=px_um, py_um=py_um,
                  created_at=utc(record.created_at))


@router.post("", status_code=201, response_model=Upload, summary="Upload a focus stack or a height map",
             responses={**error_responses(400, 401, 403, 411, 413, 422), **STORE_FAILED})
async def upload(file: UploadFile, _: KeyRecord = Depends(operator),
                 svc: Service = Depends(service)) -> Upload:
    """Multipart with one part `file`: a focus stack — a multi-page TIFF or a `.npy` array, (K, H, W) of uint8,
    uint16, float32 or float64, K between 3 and 1000 — or a height map as an X3P file (ISO 25178-72, a surface on
    a regular grid, both MD5 checksums verified). The request may be at most the configured limit (default 1 GiB)
    and must declare its Content-Length; a stack may decode to at most the configured number of pixels (413
    otherwise) and every slice is decoded once to check it (truncated files, NaN or infinity: 422). Then submit
    `{"kind": "process", "upload": ID, "z_um": [...]}` for a stack; a height map is evaluated, not processed."""
    upload_id = new_id("u")
    target_dir = svc.data.upload(upload_id)
    target_dir.mkdir(parents=True)
    tmp = target_dir / ".stack.part"
    try:
        size, sha256 = await _receive(file, tmp)
        try:
            # In a child process: off the event loop and its interpreter lock, so health and stop answer meanwhile.
            fmt, shape, dtype, spacing = await inspect_isolated(tmp, svc.max_stack_pixels)
        except ValueError as exc:
            raise ApiError(413 if isinstance(exc, StackTooLarge) else 422, str(exc), field="file") from None
        if spacing is not None:
            write_json(target_dir / _SPACING, {"px_um": spacing[0], "py_um": spacing[1]})
        os.replace(tmp, svc.data.upload_stack(upload_id, fmt))
        await asyncio.to_thread(_publish, svc, upload_id)
    except BaseException:
        shutil.rmtree(target_dir, ignore_errors=True)
        raise
    record = UploadRecord(id=upload_id, filename=file.filename or "", format=fmt, size_bytes=size, sha256=sha256,
                          shape=shape, dtype=dtype, created_at=time.time())
    svc.store.add_upload(record)
    return _resource(record, svc)


def _publish(svc: Service, upload_id: str) -> None:
    """The upload to the ``[storage]`` object store before its record exists: a record never names an upload that
    other instances cannot read. 502 naming the store when it fails (the upload is refused)."""
    store = storage.store_for(svc.data.storage)
    if store is None:
        return
    try:
        store.publish(svc.data.root, storage.upload_prefix(upload_id))
    except storage.StorageError as exc:
        raise ApiError(502, str(exc), field="file") from None


async def _receive(file: UploadFile, path: Path) -> tuple[int, str]:
    """Copy the part to ``path`` (fsynced); the body's size was limited by :class:`service.limits.RequestGate`."""
    digest, size = hashlib.sha256(), 0
    with path.open("wb") as out:
        while chunk := await file.read(_CHUNK):
            size += len(chunk)
            digest.update(chunk)
            out.write(chunk)
        out.flush()
        os.fsync(out.fileno())
    return size, digest.hexdigest()


@router.get("/{upload_id}", response_model=Upload, summary="One upload",
            responses={**error_responses(401, 404), **STORE_FAILED})
def get_upload(upload_id: str, _: KeyRecord = Depends(viewer), svc: Service = Depends(service)) -> Upload:
    record = svc.store.upload(upload_id)
    if record is None:
        raise ApiError(404, f"no upload {upload_id!r}", field="upload_id")
    return _resource(record, svc)


@router.delete("/{upload_id}", status_code=204, summary="Delete an upload",
               responses=error_responses(401, 403, 404, 409))
def delete_upload(upload_id: str, key: KeyRecord = Depends(admin), svc: Service = Depends(service)) -> Response:
    """The record and the file go; the audit trail keeps an `upload.deleted` line. While a queued or running job
    reads it: 409. Finished jobs that read it keep their results and name it still."""
    return deleted(retention.delete_upload, svc, upload_id, key, "upload")
