"""The app factory: settings in, a FastAPI app out, its parts (registry, batcher, streams,
metrics) built here and handed to the routes through app.state (no module-level state)."""

from __future__ import annotations

import contextlib
import logging

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from service.adaptation import Adaptations
from service.api import adaptations, bundles, docs, health, layout, pose, viewer
from service.batching import MicroBatcher
from service.config import Settings
from service.engine import EngineOptions
from service.errors import install_handlers
from service.metrics import Metrics
from service.middleware import BodyLimit, RequestMetrics
from service.pose import PoseService
from service.registry import Registry
from service.streams import StreamTracker

log = logging.getLogger("service")


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service. The bundle store is opened (seeded, active bundle loaded and
    warmed) at startup, before uvicorn accepts a connection."""
    settings = settings or Settings()
    metrics = Metrics()
    registry = Registry(settings.data_dir, settings.shipped_bundles_dir, keep=settings.keep_bundles,
                        engine_options=EngineOptions(intra_op_threads=settings.intra_op_threads),
                        max_unpacked_bytes=settings.max_unpacked_bytes,
                        max_archive_members=settings.max_archive_members, warmup_batch=settings.max_batch)
    registry.on_activate = lambda bundle_id: (metrics.set_active(bundle_id), metrics.swaps.inc())
    batcher = MicroBatcher(settings.max_batch, settings.max_wait_ms, settings.max_queue,
                           on_batch=metrics.batch_size.observe, on_depth=metrics.queue_depth.set,
                           adaptive=settings.adaptive_batching)
    streams = StreamTracker(settings.stream_margin, settings.stream_ttl_s, settings.max_streams)
    jobs = Adaptations(settings.data_dir, registry, settings.jobs, settings.alarm)
    jobs.attach_metrics(metrics.registry)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        await run_in_threadpool(registry.open)
        await batcher.start()
        await run_in_threadpool(jobs.start)
        log.info("serving bundle %s", registry.engine.bundle_id if registry.engine else None)
        try:
            yield
        finally:
            # uvicorn has already waited for the requests in flight; finish anything queued.
            await batcher.stop()
            await run_in_threadpool(jobs.stop)

    # FastAPI's own docs routes load Swagger UI from a CDN: service/api/docs.py serves them instead.
    app = FastAPI(title="S2DHand hand-pose service", version="1", lifespan=lifespan,
                  docs_url=None, redoc_url=None, openapi_url=None,
                  description="Two images of one moment in, the hand's 21 joints out (per view and fused, "
                              "wrist-aligned, mm). Bundles listed, swapped and rolled back without dropping a request.")
    app.state.settings, app.state.metrics, app.state.registry = settings, metrics, registry
    app.state.pose = PoseService(registry, batcher, streams, settings.max_image_bytes, settings.max_image_pixels,
                                 settings.retry_after_s)
    app.state.pose.observers.append(jobs.observe)  # the layout alarm and the kept recent pairs
    app.state.adaptations = jobs
    install_handlers(app)
    app.include_router(health.router)
    app.include_router(pose.router)
    app.include_router(bundles.router)
    app.include_router(adaptations.router)
    app.include_router(layout.router)
    app.include_router(viewer.router)
    app.include_router(docs.router)
    docs.state_limits(app, settings.max_batch_pairs)

    def limit_for(method: str, path: str) -> int:
        if method == "POST" and path.rstrip("/") == "/v1/bundles":
            return settings.max_bundle_bytes
        if method == "POST" and path.rstrip("/") == "/v1/adaptations":
            return settings.jobs.max_pairs_bytes
        return settings.max_request_bytes

    app.add_middleware(BodyLimit, limit_for=limit_for)
    app.add_middleware(RequestMetrics, metrics=metrics)
    return app
