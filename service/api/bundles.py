"""/v1/bundles: list, show, download, upload, activate, roll back, delete. Reads are open;
every change needs the admin token. Registry work (copy, verify, load) runs in a thread."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import FileResponse
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool

from service.api.deps import media_type, registry, require_admin, settings
from service.config import Settings
from service.errors import ServiceError
from service.registry import Registry
from service.schemas import BUNDLE_ARCHIVE_BODY, ActiveBundle, BundleInfo, BundleList, ErrorBody

router = APIRouter(prefix="/v1/bundles", tags=["bundles"])
READ_ERRORS = {404: {"model": ErrorBody}, 422: {"model": ErrorBody}}
CHANGE_ERRORS = {s: {"model": ErrorBody} for s in (400, 401, 403, 404, 409, 413, 415, 422, 503)}
ARCHIVE_TYPES = {"application/gzip", "application/x-gzip", "application/x-tar+gzip", "application/octet-stream"}


def _info(reg: Registry, bundle_id: str) -> BundleInfo:
    entry, pointer = reg.entry(bundle_id), reg.pointer()
    m = entry.manifest
    return BundleInfo(bundle_id=entry.bundle_id, active=bundle_id == pointer.active,
                      previous=bundle_id == pointer.previous, added=entry.added,
                      manifest_sha256=entry.manifest_sha256, created=m.created, layout=m.layout,
                      trunk=m.trunk, precision=m.precision, reference_bone_mm=float(m.reference_bone_mm),
                      rotation=[[float(v) for v in row] for row in m.rotation], provenance=dict(m.provenance),
                      parity=dict(m.parity), check=reg.check(bundle_id))


@router.get("", response_model=BundleList, summary="stored bundles, oldest first")
def list_bundles(reg: Registry = Depends(registry)) -> BundleList:
    pointer = reg.pointer()
    return BundleList(active=pointer.active, previous=pointer.previous, bundles=[_info(reg, i) for i in reg.ids()])


@router.post("", response_model=BundleInfo, status_code=201, responses=CHANGE_ERRORS,
             dependencies=[Depends(require_admin)],
             summary="upload a bundle (.tar.gz of its folder, the request body); verified before it is stored",
             description="The body is the archive itself, sent as application/gzip "
                         "(application/octet-stream is taken too).",
             openapi_extra={"requestBody": BUNDLE_ARCHIVE_BODY})
async def upload_bundle(request: Request, activate: bool = Query(False, description="activate it once stored"),
                        reg: Registry = Depends(registry), cfg: Settings = Depends(settings)) -> BundleInfo:
    media = media_type(request.headers.get("content-type"))
    if media not in ARCHIVE_TYPES:
        raise ServiceError(415, "unsupported_media_type",
                           f"expected the archive as an application/gzip body, got {media or 'none'!r}")
    fd, name = tempfile.mkstemp(dir=reg.tmp_dir, prefix="upload.", suffix=".tar.gz")
    path = Path(name)
    try:
        size = 0
        with os.fdopen(fd, "wb") as out:
            # Streamed to disk with a running count: an oversized upload stops at the limit.
            async for chunk in request.stream():
                size += len(chunk)
                if size > cfg.max_bundle_bytes:
                    raise ServiceError(413, "payload_too_large",
                                       f"bundle archive over the {cfg.max_bundle_bytes} byte limit")
                out.write(chunk)
        if size == 0:
            raise ServiceError(400, "archive_invalid", "empty body: send the bundle's .tar.gz as the request body")
        entry = await run_in_threadpool(reg.add_archive, path)
    finally:
        path.unlink(missing_ok=True)
    if activate:
        await run_in_threadpool(reg.activate, entry.bundle_id)
    return _info(reg, entry.bundle_id)


@router.post("/rollback", response_model=ActiveBundle, responses=CHANGE_ERRORS, dependencies=[Depends(require_admin)],
             summary="serve the previous bundle again")
async def rollback(reg: Registry = Depends(registry)) -> ActiveBundle:
    pointer = await run_in_threadpool(reg.rollback)
    return ActiveBundle(active=pointer.active, previous=pointer.previous)


@router.get("/{bundle_id}", response_model=BundleInfo, responses=READ_ERRORS, summary="one bundle's manifest and check")
def get_bundle(bundle_id: str, reg: Registry = Depends(registry)) -> BundleInfo:
    return _info(reg, bundle_id)


@router.get("/{bundle_id}/archive", responses={200: {"content": {"application/gzip": {}}}, **READ_ERRORS},
            response_class=FileResponse, summary="download the bundle as a .tar.gz of its folder")
async def download_bundle(bundle_id: str, reg: Registry = Depends(registry)) -> FileResponse:
    path = await run_in_threadpool(reg.archive, bundle_id)
    return FileResponse(path, media_type="application/gzip", filename=f"{bundle_id}.tar.gz",
                        background=BackgroundTask(path.unlink, missing_ok=True))


@router.post("/{bundle_id}/activate", response_model=ActiveBundle, responses=CHANGE_ERRORS,
             dependencies=[Depends(require_admin)], summary="load, warm, then serve this bundle")
async def activate_bundle(bundle_id: str, reg: Registry = Depends(registry)) -> ActiveBundle:
    pointer = await run_in_threadpool(reg.activate, bundle_id)
    return ActiveBundle(active=pointer.active, previous=pointer.previous)


@router.delete("/{bundle_id}", status_code=204, responses=CHANGE_ERRORS, dependencies=[Depends(require_admin)],
               summary="delete a stored bundle (never the active one)")
async def delete_bundle(bundle_id: str, reg: Registry = Depends(registry)) -> Response:
    await run_in_threadpool(reg.delete, bundle_id)
    return Response(status_code=204)
