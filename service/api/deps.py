"""Dependencies shared by the routes: the app's parts (from app.state, set by the factory),
the admin check, and content-type checks that run before the body is parsed."""

from __future__ import annotations

import hmac

from fastapi import Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.adaptation import Adaptations
from service.config import Settings
from service.errors import ServiceError
from service.pose import PoseService
from service.registry import Registry


def settings(request: Request) -> Settings:
    return request.app.state.settings


def registry(request: Request) -> Registry:
    return request.app.state.registry


def pose_service(request: Request) -> PoseService:
    return request.app.state.pose


def adaptations(request: Request) -> Adaptations:
    return request.app.state.adaptations


# Declared as a security scheme, so the OpenAPI schema says which operations need the token;
# auto_error off: a missing or wrong token gets the one error body from require_admin.
ADMIN_BEARER = HTTPBearer(scheme_name="admin", auto_error=False,
                          description="S2DHAND_ADMIN_TOKEN: every change, and every route of the adaptation jobs")


def require_admin(request: Request, credentials: HTTPAuthorizationCredentials | None = Security(ADMIN_BEARER)) -> None:
    """Every change, and every read of the jobs (their records and worker logs name files and
    data sets), needs `Authorization: Bearer <S2DHAND_ADMIN_TOKEN>`; with no token set those
    routes are closed (403 admin_disabled), never open."""
    token = request.app.state.settings.admin_token
    if token is None or not token.get_secret_value():
        raise ServiceError(403, "admin_disabled", "admin routes are disabled: the service has no S2DHAND_ADMIN_TOKEN")
    given = credentials.credentials.strip() if credentials is not None else ""
    if not given:
        raise ServiceError(401, "unauthorized", "this route needs 'Authorization: Bearer <admin token>'",
                           headers={"WWW-Authenticate": "Bearer"})
    # Constant time: the comparison must not tell an attacker how much of the token matched.
    if not hmac.compare_digest(given.encode(), token.get_secret_value().encode()):
        raise ServiceError(403, "forbidden", "wrong admin token")


def media_type(content_type: str | None) -> str:
    """A Content-Type's media type, lower case, without its parameters ('' when none is sent):
    a request's header or an uploaded part's."""
    return (content_type or "").split(";")[0].strip().lower()


def require_multipart(request: Request) -> None:
    media = media_type(request.headers.get("content-type"))
    if media != "multipart/form-data":
        raise ServiceError(415, "unsupported_media_type",
                           f"expected multipart/form-data (files view1, view2), got {media or 'none'!r}")


def require_json(request: Request) -> None:
    media = media_type(request.headers.get("content-type"))
    if media != "application/json":
        raise ServiceError(415, "unsupported_media_type", f"expected application/json, got {media or 'none'!r}")


async def json_object(request: Request) -> dict:
    """The request body as a JSON object, or the one error body (400 invalid_json, 422
    invalid_request) for what is not one."""
    try:
        body = await request.json()
    except ValueError:
        raise ServiceError(400, "invalid_json", "the body is not JSON") from None
    if not isinstance(body, dict):
        raise ServiceError(422, "invalid_request", "the body must be a JSON object")
    return body
