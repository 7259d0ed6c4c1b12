"""The Python client: `Client` (sync) and `AsyncClient` (asyncio), the same methods on both.

    from clients import Client
    with Client("http://127.0.0.1:8000") as c:
        r = c.pose("left.png", "right.png", box1=(x0, y0, x1, y1), box2=(...))
        r.fused.view1_mm      # (21, 3) mm, wrist-aligned, view 1's frame

Every call has a timeout (connect, read); a 503 that carries Retry-After (overloaded, a bundle
still loading) is retried up to `retries` times after the wait it names (capped at
`max_retry_wait_s`); any other error answer raises the exception of its code (clients.errors).
Each method is written once, as a `_Call` (method, path, request parts, a parser of the
answer), and the two clients only differ in how they send it."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import os
import tarfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence, Union

import httpx

from clients import models as M
from clients.errors import (ClientError, InvalidArgument, LocalFileNotFound, LocalFileUnreadable, NotAFolderOfPairs,
                            ServiceError, Unreachable, error_for)

ImageLike = Union[str, os.PathLike, bytes]
Box = Union[Sequence[float], None]
DEFAULT_URL = "http://127.0.0.1:8000"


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
class _Call:
    method: str
    path: str
    parse: Callable[[httpx.Response], Any]
    admin: bool = False
    kwargs: dict[str, Any] = field(default_factory=dict)


def read_file(path: str | os.PathLike, what: str = "file") -> bytes:
    """The bytes of a local file; LocalFileNotFound / LocalFileUnreadable naming it and `what`
    it was meant to be (the client's errors, not the built-in ones)."""
    p = Path(path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise LocalFileNotFound(f"{p}: no such {what}", str(p)) from None
    except IsADirectoryError:
        raise LocalFileUnreadable(f"{p}: is a folder, not a {what}", str(p)) from None
    except OSError as exc:
        raise LocalFileUnreadable(f"{p}: cannot read this {what} ({exc.strerror or exc})", str(p)) from None


def _read(data: ImageLike, what: str = "image file") -> bytes:
    """Bytes as given, or a local file's (read_file's errors naming `what` it was meant to be)."""
    return bytes(data) if isinstance(data, (bytes, bytearray)) else read_file(data, what)


def _box_values(box: Sequence[float]) -> list[float]:
    try:
        values = [float(v) for v in box]
    except (TypeError, ValueError):
        raise InvalidArgument(f"a box is 4 numbers (x0, y0, x1, y1) px, got {box!r}") from None
    if len(values) != 4:
        raise InvalidArgument(f"a box is 4 numbers (x0, y0, x1, y1) px, got {len(values)}")
    return values


def _box_text(box: Box) -> str | None:
    return None if box is None else ",".join(repr(v) for v in _box_values(box))


def _b64(image: ImageLike) -> str:
    return base64.b64encode(_read(image)).decode("ascii")


def _json(cls):
    return lambda r: M.from_json(cls, r.json())


def check_pairs_folder(folder: str | os.PathLike) -> Path:
    """`folder` when it is a folder of pairs: view1/ and view2/ beside each other, holding images
    (PNG, JPEG) of the same name in both (view1/0001.png with view2/0001.png; how many pair up,
    the service counts: too_few_pairs). LocalFileNotFound when nothing is there,
    NotAFolderOfPairs when it is a file or view1/ or view2/ is missing."""
    folder = Path(folder)
    if not folder.exists():
        raise LocalFileNotFound(f"{folder}: no such folder of pairs", str(folder))
    if not folder.is_dir():
        raise NotAFolderOfPairs(f"{folder}: not a folder (a folder of pairs holds view1/ and view2/)", str(folder))
    missing = [v for v in ("view1", "view2") if not (folder / v).is_dir()]
    if missing:
        raise NotAFolderOfPairs(f"{folder}: no {' or '.join(m + '/' for m in missing)}; a folder of pairs holds "
                                "view1/ and view2/, images of the same name in both (view1/0001.png, view2/0001.png)",
                                str(folder))
    return folder


def pack_pairs(folder: str | os.PathLike) -> bytes:
    """A folder of pairs (view1/, view2/, optional crops.json) as .tar.gz bytes, members under
    'pairs/'. The folder is checked first (check_pairs_folder: NotAFolderOfPairs naming it)."""
    folder = Path(folder)
    check_pairs_folder(folder)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                tar.add(p, f"pairs/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


class _Api:
    """The calls, built once for both clients."""

    # ----- health ------------------------------------------------------------------------
    def _health(self) -> _Call:
        return _Call("GET", "/healthz", _json(M.Health))

    def _ready(self) -> _Call:
        return _Call("GET", "/readyz", _json(M.Ready))

    # ----- pose --------------------------------------------------------------------------
    def _pose(self, view1: ImageLike, view2: ImageLike, box1: Box = None, box2: Box = None, hand: str = "right",
              hand_scale_mm: float | None = None, stream: str | None = None) -> _Call:
        data = {"box1": _box_text(box1), "box2": _box_text(box2), "hand": hand,
                "hand_scale_mm": None if hand_scale_mm is None else repr(float(hand_scale_mm)), "stream": stream}
        files = {"view1": ("view1", _read(view1), "application/octet-stream"),
                 "view2": ("view2", _read(view2), "application/octet-stream")}
        return _Call("POST", "/v1/pose", _json(M.PoseResult),
                     kwargs={"files": files, "data": {k: v for k, v in data.items() if v is not None}})

    def _pose_many(self, pairs: Iterable[Pair]) -> _Call:
        body = {"pairs": [{"view1": _b64(p.view1), "view2": _b64(p.view2),
                           "box1": None if p.box1 is None else _box_values(p.box1),
                           "box2": None if p.box2 is None else _box_values(p.box2),
                           "hand": p.hand, "hand_scale_mm": p.hand_scale_mm} for p in pairs]}
        return _Call("POST", "/v1/pose/batch", _json(M.PoseBatch), kwargs={"json": body})

    # ----- bundles -----------------------------------------------------------------------
    def _bundles(self) -> _Call:
        return _Call("GET", "/v1/bundles", _json(M.BundleList))

    def _bundle(self, bundle_id: str) -> _Call:
        return _Call("GET", f"/v1/bundles/{bundle_id}", _json(M.BundleInfo))

    def _download_bundle(self, bundle_id: str, out: str | os.PathLike | None = None) -> _Call:
        def parse(r: httpx.Response) -> bytes | Path:
            if out is None:
                return r.content
            path = Path(out)
            path = path / f"{bundle_id}.tar.gz" if path.is_dir() else path
            path.write_bytes(r.content)
            return path
        return _Call("GET", f"/v1/bundles/{bundle_id}/archive", parse)

    def _upload_bundle(self, archive: str | os.PathLike | bytes, activate: bool = False) -> _Call:
        content = _read(archive, "bundle archive")
        return _Call("POST", "/v1/bundles", _json(M.BundleInfo), admin=True,
                     kwargs={"content": content, "params": {"activate": str(bool(activate)).lower()},
                             "headers": {"Content-Type": "application/gzip"}})

    def _activate_bundle(self, bundle_id: str) -> _Call:
        return _Call("POST", f"/v1/bundles/{bundle_id}/activate", _json(M.ActiveBundle), admin=True)

    def _rollback(self) -> _Call:
        return _Call("POST", "/v1/bundles/rollback", _json(M.ActiveBundle), admin=True)

    def _delete_bundle(self, bundle_id: str) -> _Call:
        return _Call("DELETE", f"/v1/bundles/{bundle_id}", lambda r: None, admin=True)

    # ----- adaptations -------------------------------------------------------------------
    def _adapt(self, layout: str | None = None, pairs: str | os.PathLike | bytes | None = None,
               source: str | None = None, dataset: str | None = None, settings: dict | None = None,
               activate: bool = True) -> _Call:
        if settings is not None and not isinstance(settings, dict):
            raise InvalidArgument(f"settings: a dict of adapt options by name, e.g. {{'epochs': 1}}; got {settings!r}")
        if pairs is not None:
            if isinstance(pairs, (bytes, bytearray)):
                archive = bytes(pairs)
            elif Path(pairs).is_dir():
                archive = pack_pairs(pairs)
            elif not Path(pairs).exists():
                raise LocalFileNotFound(f"{pairs}: no such folder or archive of pairs (a folder holds view1/ and "
                                        "view2/, images of the same name in both; or a .tar / .tar.gz / .zip of one)",
                                        str(pairs))
            else:
                archive = read_file(pairs, "archive of pairs")
            data = {"settings": json.dumps(settings or {}), "activate": str(bool(activate)).lower()}
            if layout is not None:
                data["layout"] = layout
            return _Call("POST", "/v1/adaptations", _json(M.Job), admin=True,
                         kwargs={"files": {"pairs": ("pairs.tar.gz", archive, "application/octet-stream")}, "data": data})
        body = {"layout": layout, "source": source or ("dataset" if dataset else "recent"),
                "settings": settings or {}, "activate": activate}
        if dataset is not None:
            body["name"] = dataset
        return _Call("POST", "/v1/adaptations", _json(M.Job), admin=True, kwargs={"json": body})

    def _jobs(self, layout: str | None = None, limit: int = 50) -> _Call:
        params = {"limit": limit, **({"layout": layout} if layout else {})}
        return _Call("GET", "/v1/adaptations", _json(M.JobList), admin=True, kwargs={"params": params})

    def _job(self, job_id: str) -> _Call:
        return _Call("GET", f"/v1/adaptations/{job_id}", _json(M.Job), admin=True)

    def _cancel(self, job_id: str) -> _Call:
        return _Call("DELETE", f"/v1/adaptations/{job_id}", _json(M.Job), admin=True)

    def _job_logs(self, job_id: str, tail: int = 200) -> _Call:
        return _Call("GET", f"/v1/adaptations/{job_id}/logs", lambda r: r.text, admin=True,
                     kwargs={"params": {"tail": tail}})

    # ----- layout ------------------------------------------------------------------------
    def _layout(self) -> _Call:
        return _Call("GET", "/v1/layout", _json(M.Layout))

    def _set_layout(self, name: str, intrinsics: dict | None = None) -> _Call:
        return _Call("PUT", "/v1/layout", _json(M.Layout), admin=True, kwargs={"json": {"name": name, "intrinsics": intrinsics}})


# The public methods: name -> the _Api builder. Both clients get exactly these.
METHODS = {"health": "_health", "ready": "_ready", "pose": "_pose", "pose_many": "_pose_many",
           "bundles": "_bundles", "bundle": "_bundle", "download_bundle": "_download_bundle",
           "upload_bundle": "_upload_bundle", "activate_bundle": "_activate_bundle", "rollback": "_rollback",
           "delete_bundle": "_delete_bundle", "adapt": "_adapt", "jobs": "_jobs", "job": "_job",
           "cancel": "_cancel", "job_logs": "_job_logs", "layout": "_layout", "set_layout": "_set_layout"}
DOCS = {"health": "GET /healthz: the process is up.",
        "ready": "GET /readyz: an active bundle is loaded (NoActiveBundle otherwise).",
        "pose": "POST /v1/pose: the pose of one pair (paths or bytes; boxes (x0, y0, x1, y1) px; hand 'right'|'left').",
        "pose_many": "POST /v1/pose/batch: several Pair objects in one call, answers in their order.",
        "bundles": "GET /v1/bundles: the stored bundles, active and previous ids.",
        "bundle": "GET /v1/bundles/ID: one bundle's manifest and check.",
        "download_bundle": "GET /v1/bundles/ID/archive: the .tar.gz bytes, or written to `out` (a file or folder).",
        "upload_bundle": "POST /v1/bundles: a .tar.gz (path or bytes) stored after verification; activate it if asked.",
        "activate_bundle": "POST /v1/bundles/ID/activate: load, warm, then serve it.",
        "rollback": "POST /v1/bundles/rollback: serve the previous bundle again.",
        "delete_bundle": "DELETE /v1/bundles/ID: delete a stored bundle (never the active one).",
        "adapt": "POST /v1/adaptations: a re-adaptation job from a folder or archive of pairs (`pairs`), "
                 "the recently kept pairs (source='recent') or a data set (dataset=NAME).",
        "jobs": "GET /v1/adaptations: jobs, newest first.",
        "job": "GET /v1/adaptations/ID: one job's state and progress.",
        "cancel": "DELETE /v1/adaptations/ID: cancel a job (its worker is stopped).",
        "job_logs": "GET /v1/adaptations/ID/logs: the worker's last lines.",
        "layout": "GET /v1/layout: the registered layout and its alarm.",
        "set_layout": "PUT /v1/layout: register the layout's name and, where known, its intrinsics."}


def _still(job: M.Job) -> str:
    return "done, its bundle not yet activated" if job.activation == "pending" else job.state


def _retry_after(r: httpx.Response) -> float | None:
    try:
        return max(0.0, float(r.headers["retry-after"]))
    except (KeyError, ValueError):
        return None


class _Base(_Api):
    def __init__(self, base_url: str = DEFAULT_URL, token: str | None = None, timeout: float = 30.0,
                 connect_timeout: float = 5.0, retries: int = 3, max_retry_wait_s: float = 10.0):
        """base_url: the service; token: the admin token (env S2DHAND_ADMIN_TOKEN when None);
        timeout: seconds to wait for an answer; retries: 503 + Retry-After retries."""
        if timeout is None or timeout <= 0 or connect_timeout is None or connect_timeout <= 0:
            raise InvalidArgument("timeouts must be positive seconds (a call never waits forever)")
        self.base_url = base_url.rstrip("/")
        self.token = token if token is not None else os.environ.get("S2DHAND_ADMIN_TOKEN")
        self.timeout = httpx.Timeout(timeout, connect=connect_timeout)
        self.retries, self.max_retry_wait_s = retries, max_retry_wait_s

    def _unreachable(self, exc: httpx.TransportError) -> Unreachable:
        if isinstance(exc, httpx.TimeoutException):
            return Unreachable(self.base_url, f"no answer within the timeout ({type(exc).__name__}; "
                                              f"read {self.timeout.read:g} s, connect {self.timeout.connect:g} s)")
        return Unreachable(self.base_url, f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)

    def _request_args(self, call: _Call) -> dict[str, Any]:
        kwargs = dict(call.kwargs)
        if call.admin and self.token:
            kwargs["headers"] = {**kwargs.get("headers", {}), "Authorization": f"Bearer {self.token}"}
        return kwargs

    def _outcome(self, r: httpx.Response, attempt: int) -> float | None:
        """None: the answer is final; else the seconds to wait before the retry."""
        wait = _retry_after(r) if r.status_code == 503 else None
        return min(wait, self.max_retry_wait_s) if wait is not None and attempt < self.retries else None

    @staticmethod
    def _finish(call: _Call, r: httpx.Response) -> Any:
        if r.status_code >= 400:
            try:
                body = r.json()
            except ValueError:
                body = r.text
            raise error_for(r.status_code, body, _retry_after(r))
        return call.parse(r)


class Client(_Base):
    """The synchronous client (one httpx.Client, kept alive; use it as a context manager)."""

    def __init__(self, base_url: str = DEFAULT_URL, token: str | None = None, **kw):
        super().__init__(base_url, token, **kw)
        self._http = httpx.Client(base_url=self.base_url, timeout=self.timeout)

    def _send(self, call: _Call) -> Any:
        kwargs = self._request_args(call)
        for attempt in range(self.retries + 1):
            try:
                r = self._http.request(call.method, call.path, **kwargs)
            except httpx.TransportError as exc:
                raise self._unreachable(exc) from None
            wait = self._outcome(r, attempt)
            if wait is None:
                return self._finish(call, r)
            time.sleep(wait)

    def wait(self, job_id: str, timeout_s: float = 3600.0, poll_s: float = 1.0,
             on_progress: Callable[[M.Job], None] | None = None) -> M.Job:
        """Poll a job until it is settled and return it: finished (done, rejected, failed,
        cancelled) and, when done with activate asked for, its bundle activated or its
        activation failed (job.activation); on_progress(job) after every poll. TimeoutError
        after timeout_s."""
        end = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if on_progress:
                on_progress(job)
            if job.settled:
                return job
            if time.monotonic() > end:
                raise TimeoutError(f"job {job_id} still {_still(job)} after {timeout_s:g} s")
            time.sleep(poll_s)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncClient(_Base):
    """The asyncio client: the same methods as Client, each a coroutine."""

    def __init__(self, base_url: str = DEFAULT_URL, token: str | None = None, **kw):
        super().__init__(base_url, token, **kw)
        self._http = httpx.AsyncClient(base_url=self.base_url, timeout=self.timeout)

    async def _send(self, call: _Call) -> Any:
        kwargs = self._request_args(call)
        for attempt in range(self.retries + 1):
            try:
                r = await self._http.request(call.method, call.path, **kwargs)
            except httpx.TransportError as exc:
                raise self._unreachable(exc) from None
            wait = self._outcome(r, attempt)
            if wait is None:
                return self._finish(call, r)
            await asyncio.sleep(wait)

    async def wait(self, job_id: str, timeout_s: float = 3600.0, poll_s: float = 1.0,
                   on_progress: Callable[[M.Job], None] | None = None) -> M.Job:
        """As Client.wait."""
        end = time.monotonic() + timeout_s
        while True:
            job = await self.job(job_id)
            if on_progress:
                on_progress(job)
            if job.settled:
                return job
            if time.monotonic() > end:
                raise TimeoutError(f"job {job_id} still {_still(job)} after {timeout_s:g} s")
            await asyncio.sleep(poll_s)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()


def _install() -> None:
    """Give both clients each public method, built from its _Api call (same name, signature, doc)."""
    import functools
    import inspect

    for name, builder in METHODS.items():
        spec = getattr(_Api, builder)

        def sync(self, *a, _b=builder, **kw):
            return self._send(getattr(self, _b)(*a, **kw))

        async def async_(self, *a, _b=builder, **kw):
            return await self._send(getattr(self, _b)(*a, **kw))

        for cls, fn in ((Client, sync), (AsyncClient, async_)):
            fn = functools.wraps(spec)(fn)
            fn.__name__ = fn.__qualname__ = name
            fn.__doc__ = DOCS[name]
            fn.__signature__ = inspect.signature(spec).replace(return_annotation=inspect.Signature.empty)
            del fn.__wrapped__
            setattr(cls, name, fn)


_install()
__all__ = ["Client", "AsyncClient", "Pair", "pack_pairs", "check_pairs_folder", "read_file", "ClientError", "ServiceError", "Unreachable", "DEFAULT_URL"]
