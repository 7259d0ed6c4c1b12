"""The Python client: `Client` (sync) and `AsyncClient` (asyncio), the same methods on both.

    from clients import Client
    with Client("http://127.0.0.1:8000") as c:
        r = c.pose("left.png", "right.png", box1=(x0, y0, x1, y1), box2=(...))
        r.fused.view1_mm      # (21, 3) mm, wrist-aligned, view 1's frame

Every call has a timeout (connect, read); a 503 that carries Retry-After (overloaded, a bundle
still loading) is retried up to `retries` times after the wait it names (capped at
`max_retry_wait_s`); any other error answer raises the exception of its code (clients.errors).
Each method builds its request once, in clients/calls.py (a `Call`), and the two clients only
differ in how they send it (`_send`)."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import httpx

from clients import calls
from clients import models as M
from clients.calls import Call, Pair
from clients.errors import InvalidArgument, Unreachable, error_for
from clients.inputs import Box, ImageLike

DEFAULT_URL = "http://127.0.0.1:8000"

# The public methods of both clients (each the operation of the same name in clients/calls.py).
METHODS = ("health", "ready", "pose", "pose_many", "bundles", "bundle", "download_bundle", "upload_bundle",
           "activate_bundle", "rollback", "delete_bundle", "adapt", "jobs", "job", "cancel", "job_logs", "layout",
           "set_layout")


def _retry_after(r: httpx.Response) -> float | None:
    try:
        return max(0.0, float(r.headers["retry-after"]))
    except (KeyError, ValueError):
        return None


def _settled(job: M.Job, job_id: str, timeout_s: float, end: float,
             on_progress: Callable[[M.Job], None] | None) -> bool:
    """One poll of `wait`, for both clients: on_progress(job), then True once the job is settled;
    TimeoutError past `end` (time.monotonic())."""
    if on_progress:
        on_progress(job)
    if job.settled:
        return True
    if time.monotonic() > end:
        still = "done, its bundle not yet activated" if job.activation == "pending" else job.state
        raise TimeoutError(f"job {job_id} still {still} after {timeout_s:g} s")
    return False


class _Base:
    """What both clients share: settings, the admin header, retries, answers to results."""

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

    def _request_args(self, call: Call) -> dict[str, Any]:
        kwargs = dict(call.kwargs)
        if call.admin and self.token:
            kwargs["headers"] = {**kwargs.get("headers", {}), "Authorization": f"Bearer {self.token}"}
        return kwargs

    def _outcome(self, r: httpx.Response, attempt: int) -> float | None:
        """None: the answer is final; else the seconds to wait before the retry."""
        wait = _retry_after(r) if r.status_code == 503 else None
        return min(wait, self.max_retry_wait_s) if wait is not None and attempt < self.retries else None

    @staticmethod
    def _finish(call: Call, r: httpx.Response) -> Any:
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

    def _send(self, call: Call) -> Any:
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

    def health(self) -> M.Health:
        """GET /healthz: the process is up."""
        return self._send(calls.health())

    def ready(self) -> M.Ready:
        """GET /readyz: an active bundle is loaded (NoActiveBundle otherwise)."""
        return self._send(calls.ready())

    def pose(self, view1: ImageLike, view2: ImageLike, box1: Box = None, box2: Box = None, hand: str = "right",
             hand_scale_mm: float | None = None, stream: str | None = None) -> M.PoseResult:
        """POST /v1/pose: the pose of one pair (paths or bytes; boxes (x0, y0, x1, y1) px; hand 'right'|'left')."""
        return self._send(calls.pose(view1, view2, box1, box2, hand, hand_scale_mm, stream))

    def pose_many(self, pairs: Iterable[Pair]) -> M.PoseBatch:
        """POST /v1/pose/batch: several Pair objects in one call, answers in their order."""
        return self._send(calls.pose_many(pairs))

    def bundles(self) -> M.BundleList:
        """GET /v1/bundles: the stored bundles, active and previous ids."""
        return self._send(calls.bundles())

    def bundle(self, bundle_id: str) -> M.BundleInfo:
        """GET /v1/bundles/ID: one bundle's manifest and check."""
        return self._send(calls.bundle(bundle_id))

    def download_bundle(self, bundle_id: str, out: str | os.PathLike | None = None) -> bytes | Path:
        """GET /v1/bundles/ID/archive: the .tar.gz bytes, or written to `out` (a file or folder)."""
        return self._send(calls.download_bundle(bundle_id, out))

    def upload_bundle(self, archive: str | os.PathLike | bytes, activate: bool = False) -> M.BundleInfo:
        """POST /v1/bundles: a .tar.gz (path or bytes) stored after verification; activate it if asked."""
        return self._send(calls.upload_bundle(archive, activate))

    def activate_bundle(self, bundle_id: str) -> M.ActiveBundle:
        """POST /v1/bundles/ID/activate: load, warm, then serve it."""
        return self._send(calls.activate_bundle(bundle_id))

    def rollback(self) -> M.ActiveBundle:
        """POST /v1/bundles/rollback: serve the previous bundle again."""
        return self._send(calls.rollback())

    def delete_bundle(self, bundle_id: str) -> None:
        """DELETE /v1/bundles/ID: delete a stored bundle (never the active one)."""
        return self._send(calls.delete_bundle(bundle_id))

    def adapt(self, layout: str | None = None, pairs: str | os.PathLike | bytes | None = None,
              source: str | None = None, dataset: str | None = None, settings: dict | None = None,
              activate: bool = True) -> M.Job:
        """POST /v1/adaptations: a re-adaptation job from a folder or archive of pairs (`pairs`),
        the recently kept pairs (source='recent') or a data set (dataset=NAME)."""
        return self._send(calls.adapt(layout, pairs, source, dataset, settings, activate))

    def jobs(self, layout: str | None = None, limit: int = 50) -> M.JobList:
        """GET /v1/adaptations: jobs, newest first."""
        return self._send(calls.jobs(layout, limit))

    def job(self, job_id: str) -> M.Job:
        """GET /v1/adaptations/ID: one job's state and progress."""
        return self._send(calls.job(job_id))

    def cancel(self, job_id: str) -> M.Job:
        """DELETE /v1/adaptations/ID: cancel a job (its worker is stopped)."""
        return self._send(calls.cancel(job_id))

    def job_logs(self, job_id: str, tail: int = 200) -> str:
        """GET /v1/adaptations/ID/logs: the worker's last lines."""
        return self._send(calls.job_logs(job_id, tail))

    def layout(self) -> M.Layout:
        """GET /v1/layout: the registered layout and its alarm."""
        return self._send(calls.layout())

    def set_layout(self, name: str, intrinsics: dict | None = None) -> M.Layout:
        """PUT /v1/layout: register the layout's name and, where known, its intrinsics."""
        return self._send(calls.set_layout(name, intrinsics))

    def wait(self, job_id: str, timeout_s: float = 3600.0, poll_s: float = 1.0,
             on_progress: Callable[[M.Job], None] | None = None) -> M.Job:
        """Poll a job until it is settled and return it: finished (done, rejected, failed,
        cancelled) and, when done with activate asked for, its bundle activated or its
        activation failed (job.activation); on_progress(job) after every poll. TimeoutError
        after timeout_s."""
        end = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if _settled(job, job_id, timeout_s, end, on_progress):
                return job
            time.sleep(poll_s)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncClient(_Base):
    """The asyncio client: the same methods as Client, each a coroutine."""

    def __init__(self, base_url: str = DEFAULT_URL, token: str | None = None, **kw):
        super().__init__(base_url, token, **kw)
        self._http = httpx.AsyncClient(base_url=self.base_url, timeout=self.timeout)

    async def _send(self, call: Call) -> Any:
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

    async def health(self) -> M.Health:
        """GET /healthz: the process is up."""
        return await self._send(calls.health())

    async def ready(self) -> M.Ready:
        """GET /readyz: an active bundle is loaded (NoActiveBundle otherwise)."""
        return await self._send(calls.ready())

    async def pose(self, view1: ImageLike, view2: ImageLike, box1: Box = None, box2: Box = None, hand: str = "right",
                   hand_scale_mm: float | None = None, stream: str | None = None) -> M.PoseResult:
        """POST /v1/pose: the pose of one pair (paths or bytes; boxes (x0, y0, x1, y1) px; hand 'right'|'left')."""
        return await self._send(calls.pose(view1, view2, box1, box2, hand, hand_scale_mm, stream))

    async def pose_many(self, pairs: Iterable[Pair]) -> M.PoseBatch:
        """POST /v1/pose/batch: several Pair objects in one call, answers in their order."""
        return await self._send(calls.pose_many(pairs))

    async def bundles(self) -> M.BundleList:
        """GET /v1/bundles: the stored bundles, active and previous ids."""
        return await self._send(calls.bundles())

    async def bundle(self, bundle_id: str) -> M.BundleInfo:
        """GET /v1/bundles/ID: one bundle's manifest and check."""
        return await self._send(calls.bundle(bundle_id))

    async def download_bundle(self, bundle_id: str, out: str | os.PathLike | None = None) -> bytes | Path:
        """GET /v1/bundles/ID/archive: the .tar.gz bytes, or written to `out` (a file or folder)."""
        return await self._send(calls.download_bundle(bundle_id, out))

    async def upload_bundle(self, archive: str | os.PathLike | bytes, activate: bool = False) -> M.BundleInfo:
        """POST /v1/bundles: a .tar.gz (path or bytes) stored after verification; activate it if asked."""
        return await self._send(calls.upload_bundle(archive, activate))

    async def activate_bundle(self, bundle_id: str) -> M.ActiveBundle:
        """POST /v1/bundles/ID/activate: load, warm, then serve it."""
        return await self._send(calls.activate_bundle(bundle_id))

    async def rollback(self) -> M.ActiveBundle:
        """POST /v1/bundles/rollback: serve the previous bundle again."""
        return await self._send(calls.rollback())

    async def delete_bundle(self, bundle_id: str) -> None:
        """DELETE /v1/bundles/ID: delete a stored bundle (never the active one)."""
        return await self._send(calls.delete_bundle(bundle_id))

    async def adapt(self, layout: str | None = None, pairs: str | os.PathLike | bytes | None = None,
                    source: str | None = None, dataset: str | None = None, settings: dict | None = None,
                    activate: bool = True) -> M.Job:
        """POST /v1/adaptations: a re-adaptation job from a folder or archive of pairs (`pairs`),
        the recently kept pairs (source='recent') or a data set (dataset=NAME)."""
        return await self._send(calls.adapt(layout, pairs, source, dataset, settings, activate))

    async def jobs(self, layout: str | None = None, limit: int = 50) -> M.JobList:
        """GET /v1/adaptations: jobs, newest first."""
        return await self._send(calls.jobs(layout, limit))

    async def job(self, job_id: str) -> M.Job:
        """GET /v1/adaptations/ID: one job's state and progress."""
        return await self._send(calls.job(job_id))

    async def cancel(self, job_id: str) -> M.Job:
        """DELETE /v1/adaptations/ID: cancel a job (its worker is stopped)."""
        return await self._send(calls.cancel(job_id))

    async def job_logs(self, job_id: str, tail: int = 200) -> str:
        """GET /v1/adaptations/ID/logs: the worker's last lines."""
        return await self._send(calls.job_logs(job_id, tail))

    async def layout(self) -> M.Layout:
        """GET /v1/layout: the registered layout and its alarm."""
        return await self._send(calls.layout())

    async def set_layout(self, name: str, intrinsics: dict | None = None) -> M.Layout:
        """PUT /v1/layout: register the layout's name and, where known, its intrinsics."""
        return await self._send(calls.set_layout(name, intrinsics))

    async def wait(self, job_id: str, timeout_s: float = 3600.0, poll_s: float = 1.0,
                   on_progress: Callable[[M.Job], None] | None = None) -> M.Job:
        """As Client.wait."""
        end = time.monotonic() + timeout_s
        while True:
            job = await self.job(job_id)
            if _settled(job, job_id, timeout_s, end, on_progress):
                return job
            await asyncio.sleep(poll_s)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()


__all__ = ["Client", "AsyncClient", "METHODS", "DEFAULT_URL"]
