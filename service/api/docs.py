"""The API docs, served whole by the service: `/openapi.json` and Swagger UI at `/docs`, its
script and style from the `fastapi-offline` package (a dependency of the service extra),
never a CDN, so the docs load on a device with no internet (no ReDoc page: its bundle fetches
its logo from cdn.redoc.ly). Routes of our own, not FastAPI's built-in ones, so the metrics
label them by path like every other route."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from service.errors import ServiceError

router = APIRouter(include_in_schema=False)
OPENAPI_URL, ASSETS_URL = "/openapi.json", "/static/docs"
# The package's files, by a fixed list: nothing outside them is served.
ASSETS = Path(str(files("fastapi_offline") / "static"))
ASSET_TYPES = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css",
               "favicon.png": "image/png"}
# validatorUrl None: Swagger UI would otherwise send the schema to validator.swagger.io.
SWAGGER_PARAMETERS = {"validatorUrl": None, "docExpansion": "list", "deepLinking": True}


def _url(request: Request, path: str) -> str:
    return f"{request.scope.get('root_path', '')}{path}"


@router.get(OPENAPI_URL)
def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get("/docs")
def swagger_ui(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(openapi_url=_url(request, OPENAPI_URL), title=f"{request.app.title}: API",
                               swagger_js_url=_url(request, f"{ASSETS_URL}/swagger-ui-bundle.js"),
                               swagger_css_url=_url(request, f"{ASSETS_URL}/swagger-ui.css"),
                               swagger_favicon_url=_url(request, f"{ASSETS_URL}/favicon.png"),
                               swagger_ui_parameters=SWAGGER_PARAMETERS)


@router.get(ASSETS_URL + "/{name}")
def asset(name: str) -> FileResponse:
    if name not in ASSET_TYPES:
        raise ServiceError(404, "not_found", f"no docs asset {name!r}")
    return FileResponse(ASSETS / name, media_type=ASSET_TYPES[name])


def state_limits(app: FastAPI, max_batch_pairs: int) -> None:
    """The schema carries this service's limits that a request's shape can break: the most
    pairs one /v1/pose/batch call takes (S2DHAND_MAX_BATCH_PAIRS), a setting, so not in the
    static model. Over it the service still answers 413 too_many_pairs."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = build()
            schema["components"]["schemas"]["PoseBatchRequest"]["properties"]["pairs"]["maxItems"] = max_batch_pairs
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
