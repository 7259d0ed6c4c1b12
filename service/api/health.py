"""/healthz (process up), /readyz (an active bundle loaded and warmed), /metrics."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response

from service.api.deps import registry
from service.errors import ServiceError
from service.registry import Registry
from service.schemas import ErrorBody, Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="the process is up")
def healthz() -> Health:
    return Health(status="ok")


@router.get("/readyz", response_model=Ready, responses={503: {"model": ErrorBody}},
            summary="an active bundle is loaded and answered its warm-up")
def readyz(reg: Registry = Depends(registry)) -> Ready:
    engine = reg.engine
    if engine is None:
        raise ServiceError(503, "no_active_bundle", "no bundle is loaded; upload and activate one")
    return Ready(status="ready", bundle_id=engine.bundle_id, layout=engine.manifest.layout)


@router.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}},
            summary="Prometheus metrics")
def metrics(request: Request) -> Response:
    body, content_type = request.app.state.metrics.render()
    return Response(body, media_type=content_type)
