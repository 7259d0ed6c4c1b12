"""/v1/adaptations: start a re-adaptation job (an uploaded archive of pairs, the recently kept
request pairs, or a data set under the data folder), follow it, cancel it. Admin token on
every route, reads included: a job's record names its data set and error, its log the
device's files. Thin: parse, call service.adaptation.Adaptations; its refusals become the one
error body in service/errors.py."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool

from service.adaptation import Adaptations
from service.api.deps import adaptations, json_object, media_type, require_admin
from service.errors import ServiceError
from service.schemas import ADAPTATION_BODY, ErrorBody

router = APIRouter(prefix="/v1/adaptations", tags=["adaptations"], dependencies=[Depends(require_admin)])
ERRORS = {s: {"model": ErrorBody} for s in (400, 401, 403, 404, 409, 413, 415, 422, 503)}
LIST_ERRORS = {s: {"model": ErrorBody} for s in (401, 403, 422)}


def _bool(value: Any, field: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
        return value.lower() in ("true", "1", "yes")
    raise ServiceError(422, "invalid_request", f"{field}: true or false", field)


@router.post("", status_code=202, responses=ERRORS, summary="start a re-adaptation job",
             description="multipart: `layout` (text), `pairs` (a .tar or .zip holding view1/ and view2/), `settings` "
                         "(JSON text of adapt options, optional), `activate` (default true); or JSON: "
                         '{"layout": ..., "source": "recent" | "dataset", "name": ..., "settings": {...}}. '
                         "Answers 202 with the job; one live job per layout.",
             openapi_extra={"requestBody": ADAPTATION_BODY})
async def create_job(request: Request, svc: Adaptations = Depends(adaptations)) -> JSONResponse:
    media = media_type(request.headers.get("content-type"))
    if media == "application/json":
        body = await json_object(request)
        kind = body.get("source")
        if kind not in ("recent", "dataset"):
            raise ServiceError(422, "invalid_source", "source: 'recent' or 'dataset' (an archive is sent as multipart)",
                               "source")
        source = {"kind": kind, **({"name": body.get("name")} if kind == "dataset" else {})}
        job = await run_in_threadpool(svc.create, body.get("layout"), source, body.get("settings"), None,
                                      _bool(body.get("activate", True), "activate"))
        return JSONResponse(job.to_dict(), status_code=202)
    if media != "multipart/form-data":
        raise ServiceError(415, "unsupported_media_type",
                           f"expected multipart/form-data or application/json, got {media or 'none'!r}")
    form = await request.form(max_files=1, max_fields=16)
    try:
        upload = form.get("pairs")
        if upload is None or isinstance(upload, str):
            raise ServiceError(422, "field_missing", "pairs: the archive of pairs (a file field) is missing", "pairs")
        raw = form.get("settings")
        try:
            settings = json.loads(raw) if isinstance(raw, str) and raw.strip() else {}
        except ValueError:
            raise ServiceError(422, "invalid_settings", "settings: not JSON text", "settings") from None
        fd, name = tempfile.mkstemp(dir=svc.data_dir, prefix=".pairs-upload.")
        path = Path(name)
        try:
            with os.fdopen(fd, "wb") as out:
                while chunk := await upload.read(1 << 20):
                    out.write(chunk)
            job = await run_in_threadpool(svc.create, form.get("layout"), {"kind": "upload"}, settings, path,
                                          _bool(form.get("activate", "true"), "activate"))
        finally:
            path.unlink(missing_ok=True)
    finally:
        await form.close()
    return JSONResponse(job.to_dict(), status_code=202)


@router.get("", responses=LIST_ERRORS, summary="jobs, newest first")
def list_jobs(limit: int = Query(50, ge=1, le=1000), layout: str | None = None,
              svc: Adaptations = Depends(adaptations)) -> dict:
    return {"jobs": [j.to_dict() for j in svc.store.list(limit=limit, layout=layout)]}


@router.get("/{job_id}", responses=ERRORS, summary="one job: state, progress, bundle, check figures, error")
def get_job(job_id: str, svc: Adaptations = Depends(adaptations)) -> dict:
    return svc.store.get(job_id).to_dict()


@router.get("/{job_id}/events", responses=ERRORS, summary="the job's event log (after a sequence number)")
def job_events(job_id: str, after: int = Query(0, ge=0), svc: Adaptations = Depends(adaptations)) -> dict:
    svc.store.get(job_id)
    return {"events": svc.store.events(job_id, after=after)}


# The answer is plain text but its errors are the one JSON error body: declared per status, so
# the schema says which is which (response_class=PlainTextResponse would document both as text).
LOG_RESPONSES = {200: {"description": "the worker's output, its last `tail` lines",
                       "content": {"text/plain": {"schema": {"type": "string"}}}}, **ERRORS}


@router.get("/{job_id}/logs", responses=LOG_RESPONSES, summary="the worker's output")
def job_logs(job_id: str, tail: int = Query(200, ge=1, le=10000),
             svc: Adaptations = Depends(adaptations)) -> PlainTextResponse:
    return PlainTextResponse(svc.runner.logs(svc.store.get(job_id), tail))


@router.delete("/{job_id}", status_code=202, responses=ERRORS, summary="cancel a job (its worker is stopped)")
def cancel_job(job_id: str, svc: Adaptations = Depends(adaptations)) -> dict:
    return svc.cancel(job_id).to_dict()
