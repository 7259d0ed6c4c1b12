"""The viewer page at `/` (service/static: plain HTML + JavaScript, no build step) and the STB
pair it preloads (assets/stb). Kept out of the OpenAPI schema: it is a page, not the API."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from service.errors import ServiceError

router = APIRouter(include_in_schema=False)
STATIC = Path(__file__).resolve().parent.parent / "static"
STB = Path(__file__).resolve().parents[2] / "assets" / "stb"
PAGE_FILES = {"viewer.js": "text/javascript", "viewer.css": "text/css"}
STB_FILES = {"BB_left_0.png": "image/png", "BB_right_0.png": "image/png", "boxes.json": "application/json"}


@router.get("/")
def page() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/static/{name}")
def static(name: str) -> FileResponse:
    # A fixed list, never a path from the request: nothing outside these files is served.
    if name not in PAGE_FILES:
        raise ServiceError(404, "not_found", f"no static file {name!r}")
    return FileResponse(STATIC / name, media_type=PAGE_FILES[name])


@router.get("/static/stb/{name}")
def stb(name: str) -> FileResponse:
    if name not in STB_FILES or not (STB / name).is_file():
        raise ServiceError(404, "not_found", f"no STB example file {name!r} (assets/stb is not in this install)")
    return FileResponse(STB / name, media_type=STB_FILES[name])
