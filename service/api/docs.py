"""The API docs, served whole by the service: `/openapi.json`, Swagger UI at `/docs` and ReDoc
at `/redoc`, their scripts and styles from the `fastapi-offline` package (a dependency of the
service extra), never a CDN, so the docs load on a device with no internet. Routes of our own
(not FastAPI's built-in ones) so the metrics label them by path like every other route."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from service.errors import ServiceError

router = APIRouter(include_in_schema=False)
OPENAPI_URL, ASSETS_URL = "/openapi.json", "/static/docs"
# The package's files, by a fixed list: nothing outside them is served.
ASSETS = Path(str(files("fastapi_offline") / "static"))
ASSET_TYPES = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css",
               "redoc.standalone.js": "text/javascript", "favicon.png": "image/png"}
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


@router.get("/redoc")
def redoc(request: Request) -> HTMLResponse:
    return get_redoc_html(openapi_url=_url(request, OPENAPI_URL), title=f"{request.app.title}: API",
                          redoc_js_url=_url(request, f"{ASSETS_URL}/redoc.standalone.js"),
                          redoc_favicon_url=_url(request, f"{ASSETS_URL}/favicon.png"), with_google_fonts=False)


@router.get(ASSETS_URL + "/{name}")
def asset(name: str) -> FileResponse:
    if name not in ASSET_TYPES:
        raise ServiceError(404, "not_found", f"no docs asset {name!r}")
    return FileResponse(ASSETS / name, media_type=ASSET_TYPES[name])
