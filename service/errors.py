"""One error body for every 4xx/5xx answer: {"error": {"code", "message", "field"}}.

Routes and dependencies raise ServiceError (an HTTP answer: status, code, message, field).
The domain raises its own errors, each with a code and a field and no status: the engine's
ImageError, the registry's RegistryError, service.archives' ArchiveError, the intake's
IntakeError, the job store's JobError (jobstore.errors), the bundle's BundleError. The
tables below are the one place a code gets its status, and install_handlers the one place a
domain error becomes the error body, so routes never catch or convert them.
"""

from __future__ import annotations

import logging
import re

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from handpose.bundle import BundleError
from jobstore import JobError
from service.domain import DomainError

log = logging.getLogger("service")

# The engine's image/box codes and their statuses (INTERFACES.md, service/engine.py).
IMAGE_STATUS = {"image_undecodable": 400, "image_empty": 400, "image_too_large": 413,
                "box_invalid": 422, "box_outside_image": 422, "image_too_small": 422, "box_too_small": 422}
# The registry's refusals and their statuses.
REGISTRY_STATUS = {"bundle_not_found": 404, "bundle_exists": 409, "bundle_active": 409, "no_previous_bundle": 409,
                   "archive_unsafe": 400, "bundle_invalid": 422}
# An uploaded archive refused (a bundle's, a job's pairs: service/archives.py).
ARCHIVE_STATUS = {"archive_invalid": 400, "archive_unsafe": 400, "archive_too_large": 413}
# A job or layout request refused (service/intake.py, service/layout.py, service/adaptation.py).
INTAKE_STATUS = {"invalid_layout": 422, "invalid_intrinsics": 422, "pairs_layout": 422, "field_missing": 422,
                 "invalid_source": 422, "invalid_dataset": 422, "path_outside_data": 400, "dataset_not_found": 404,
                 "no_recent_pairs": 409, "too_few_pairs": 422, "no_active_bundle": 503}
# The job store's errors (jobstore/errors.py) a request can meet; the intake answers with the
# same codes (invalid_settings, layout_busy) where it refuses the same thing first.
JOB_STATUS = {"job_not_found": 404, "job_state_conflict": 409, "layout_busy": 409, "invalid_settings": 422}
# Every domain code and its status: one code, one status, whoever raises it.
STATUS = {**IMAGE_STATUS, **REGISTRY_STATUS, **ARCHIVE_STATUS, **INTAKE_STATUS, **JOB_STATUS}
# The domain's error types (service/domain.py's shape, and the job store's); each carries
# `code` and `field` (None: about no one field).
DOMAIN_ERRORS = (DomainError, JobError)
# Statuses Starlette raises by itself (unknown route, wrong method), with our codes.
HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
              405: "method_not_allowed", 406: "not_acceptable", 413: "payload_too_large",
              415: "unsupported_media_type", 422: "invalid_request", 503: "unavailable"}


class ServiceError(Exception):
    """An answer other than 2xx: HTTP status, machine-readable code, one-line message, and
    the request field it is about (None when it is about no one field)."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None,
                 headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.field = status, code, message, field
        self.headers = headers or {}


def error_body(code: str, message: str, field: str | None = None) -> dict:
    return {"error": {"code": code, "message": message, "field": field}}


def error_response(status: int, code: str, message: str, field: str | None = None,
                   headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(error_body(code, message, field), status_code=status, headers=headers)


def _field_of(loc: tuple | list) -> str | None:
    """FastAPI's error location ('body', 'view1') / ('query', 'x') -> 'view1' / 'x'."""
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header", "form", "cookie")]
    return ".".join(parts) or None


# The methods a 405's Allow header may name (OPTIONS and TRACE are answered by no route).
PROBED_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def _schema_methods(request: Request) -> list[str] | None:
    """The methods the OpenAPI schema gives this path, matched as OpenAPI matches: a concrete
    path before a template (POST /v1/bundles/rollback is not /v1/bundles/{bundle_id}); None
    for a path the schema does not hold (the viewer, the docs)."""
    paths = request.app.openapi().get("paths", {})
    path = request.url.path
    item = paths.get(path)
    if item is None:
        for template, candidate in paths.items():
            if "{" in template and re.fullmatch(re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template)), path):
                item = candidate
                break
    if item is None:
        return None
    return [m for m in PROBED_METHODS if m.lower() in item]


def allowed_methods(request: Request) -> str:
    """Every method the app answers at this path, for a 405's Allow header. Starlette's own 405
    names only the first route whose path matched, so a path served by two routes (GET and
    DELETE /v1/bundles/{id}) advertised half its methods. Paths outside the schema are probed
    through each route's public `matches`, since included routers nest their routes."""
    methods = _schema_methods(request)
    if methods is None:
        routes = request.app.router.routes
        methods = [m for m in PROBED_METHODS
                   if any(r.matches({**request.scope, "method": m})[0] == Match.FULL for r in routes)]
    return ", ".join(methods)


def install_handlers(app: FastAPI) -> None:
    """Map every exception a request can raise to the one error body."""

    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc.status, exc.code, exc.message, exc.field, exc.headers)

    async def _domain(request: Request, exc: Exception) -> JSONResponse:
        status = STATUS.get(exc.code)
        if status is None:  # a code without a status is a bug: answered as one
            return await _crash(request, exc)
        return error_response(status, exc.code, str(exc), getattr(exc, "field", None))

    for kind in DOMAIN_ERRORS:
        app.add_exception_handler(kind, _domain)

    @app.exception_handler(BundleError)
    async def _bundle(_: Request, exc: BundleError) -> JSONResponse:
        return error_response(422, "bundle_invalid", str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {"loc": (), "msg": "invalid request", "type": ""}
        field = _field_of(first.get("loc", ()))
        code = "field_missing" if first.get("type") == "missing" else "invalid_request"
        message = f"{field or 'request'}: {first.get('msg', 'invalid')}"
        if code == "field_missing":
            message = f"{field}: required field missing"
        return error_response(422, code, message, field)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = HTTP_CODES.get(exc.status_code, "error")
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            headers["Allow"] = allowed_methods(request)
        return error_response(exc.status_code, code, str(exc.detail), None, headers or None)

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "internal", f"internal error ({type(exc).__name__}); see the service log")
