"""One function per operation of the HTTP API, building its request as a `Call` (method, path,
request parts, a parser of the answer); `Client` and `AsyncClient` (clients/client.py) only
differ in how they send it. Local input is checked here, before anything is sent."""

from __future__ import annotations

import base64
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from clients import models as M
from clients.errors import InvalidArgument
from clients.inputs import Box, ImageLike, box_values, pairs_archive, read_data


@dataclass(frozen=True)
class Pair:
    """One pair for `pose_many`: images as paths or PNG/JPEG bytes, boxes (x0, y0, x1, y1) px."""

    view1: ImageLike
    view2: ImageLike
    box1: Box = None
    box2: Box = None
    hand: str = "right"
    hand_scale_mm: float | None = None


@dataclass
class Call:
    """One request: `kwargs` go to httpx's request(); `parse` turns a 2xx answer into the result;
    `admin` calls carry the admin token."""

    method: str
    path: str
    parse: Callable[[httpx.Response], Any]
    admin: bool = False
    kwargs: dict[str, Any] = field(default_factory=dict)


def _json(cls):
    return lambda r: M.from_json(cls, r.json())


def _box_text(box: Box) -> str | None:
    return None if box is None else ",".join(repr(v) for v in box_values(box))


def _b64(image: ImageLike) -> str:
    return base64.b64encode(read_data(image)).decode("ascii")


# ----- health ----------------------------------------------------------------------------
def health() -> Call:
    return Call("GET", "/healthz", _json(M.Health))


def ready() -> Call:
    return Call("GET", "/readyz", _json(M.Ready))


# ----- pose ------------------------------------------------------------------------------
def pose(view1: ImageLike, view2: ImageLike, box1: Box = None, box2: Box = None, hand: str = "right",
         hand_scale_mm: float | None = None, stream: str | None = None) -> Call:
    data = {"box1": _box_text(box1), "box2": _box_text(box2), "hand": hand,
            "hand_scale_mm": None if hand_scale_mm is None else repr(float(hand_scale_mm)), "stream": stream}
    files = {"view1": ("view1", read_data(view1), "application/octet-stream"),
             "view2": ("view2", read_data(view2), "application/octet-stream")}
    return Call("POST", "/v1/pose", _json(M.PoseResult),
                kwargs={"files": files, "data": {k: v for k, v in data.items() if v is not None}})


def pose_many(pairs: Iterable[Pair]) -> Call:
    body = {"pairs": [{"view1": _b64(p.view1), "view2": _b64(p.view2),
                       "box1": None if p.box1 is None else box_values(p.box1),
                       "box2": None if p.box2 is None else box_values(p.box2),
                       "hand": p.hand, "hand_scale_mm": p.hand_scale_mm} for p in pairs]}
    return Call("POST", "/v1/pose/batch", _json(M.PoseBatch), kwargs={"json": body})


# ----- bundles ---------------------------------------------------------------------------
def bundles() -> Call:
    return Call("GET", "/v1/bundles", _json(M.BundleList))


def bundle(bundle_id: str) -> Call:
    return Call("GET", f"/v1/bundles/{bundle_id}", _json(M.BundleInfo))


def download_bundle(bundle_id: str, out: str | os.PathLike | None = None) -> Call:
    def parse(r: httpx.Response) -> bytes | Path:
        if out is None:
            return r.content
        path = Path(out)
        path = path / f"{bundle_id}.tar.gz" if path.is_dir() else path
        path.write_bytes(r.content)
        return path
    return Call("GET", f"/v1/bundles/{bundle_id}/archive", parse)


def upload_bundle(archive: str | os.PathLike | bytes, activate: bool = False) -> Call:
    content = read_data(archive, "bundle archive")
    return Call("POST", "/v1/bundles", _json(M.BundleInfo), admin=True,
                kwargs={"content": content, "params": {"activate": str(bool(activate)).lower()},
                        "headers": {"Content-Type": "application/gzip"}})


def activate_bundle(bundle_id: str) -> Call:
    return Call("POST", f"/v1/bundles/{bundle_id}/activate", _json(M.ActiveBundle), admin=True)


def rollback() -> Call:
    return Call("POST", "/v1/bundles/rollback", _json(M.ActiveBundle), admin=True)


def delete_bundle(bundle_id: str) -> Call:
    return Call("DELETE", f"/v1/bundles/{bundle_id}", lambda r: None, admin=True)


# ----- adaptations -----------------------------------------------------------------------
def adapt(layout: str | None = None, pairs: str | os.PathLike | bytes | None = None, source: str | None = None,
          dataset: str | None = None, settings: dict | None = None, activate: bool = True) -> Call:
    if settings is not None and not isinstance(settings, dict):
        raise InvalidArgument(f"settings: a dict of adapt options by name, e.g. {{'epochs': 1}}; got {settings!r}")
    if pairs is not None:
        archive = pairs_archive(pairs)
        data = {"settings": json.dumps(settings or {}), "activate": str(bool(activate)).lower()}
        if layout is not None:
            data["layout"] = layout
        return Call("POST", "/v1/adaptations", _json(M.Job), admin=True,
                    kwargs={"files": {"pairs": ("pairs.tar.gz", archive, "application/octet-stream")}, "data": data})
    body = {"layout": layout, "source": source or ("dataset" if dataset else "recent"),
            "settings": settings or {}, "activate": activate}
    if dataset is not None:
        body["name"] = dataset
    return Call("POST", "/v1/adaptations", _json(M.Job), admin=True, kwargs={"json": body})


def jobs(layout: str | None = None, limit: int = 50) -> Call:
    params = {"limit": limit, **({"layout": layout} if layout else {})}
    return Call("GET", "/v1/adaptations", _json(M.JobList), admin=True, kwargs={"params": params})


def job(job_id: str) -> Call:
    return Call("GET", f"/v1/adaptations/{job_id}", _json(M.Job), admin=True)


def cancel(job_id: str) -> Call:
    return Call("DELETE", f"/v1/adaptations/{job_id}", _json(M.Job), admin=True)


def job_logs(job_id: str, tail: int = 200) -> Call:
    return Call("GET", f"/v1/adaptations/{job_id}/logs", lambda r: r.text, admin=True,
                kwargs={"params": {"tail": tail}})


# ----- layout ----------------------------------------------------------------------------
def layout() -> Call:
    return Call("GET", "/v1/layout", _json(M.Layout))


def set_layout(name: str, intrinsics: dict | None = None) -> Call:
    return Call("PUT", "/v1/layout", _json(M.Layout), admin=True,
                kwargs={"json": {"name": name, "intrinsics": intrinsics}})
