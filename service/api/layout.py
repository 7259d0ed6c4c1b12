"""/v1/layout: the active camera layout (name, intrinsics) and the layout-change alarm."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request

from service.adaptation import Adaptations
from service.api.deps import adaptations, json_object, require_admin
from service.schemas import LAYOUT_BODY, ErrorBody

router = APIRouter(prefix="/v1/layout", tags=["layout"])
ERRORS = {s: {"model": ErrorBody} for s in (400, 401, 403, 415, 422)}


@router.get("", summary="the registered layout and whether it looks changed (and since when)")
def get_layout(svc: Adaptations = Depends(adaptations)) -> dict:
    return {**svc.layout(), "alarm": svc.alarm_status()}


@router.put("", responses=ERRORS, dependencies=[Depends(require_admin)], openapi_extra={"requestBody": LAYOUT_BODY},
            summary="register the active layout's name and, where known, its intrinsics",
            description='{"name": "rig2", "intrinsics": {"K1": 3x3, "K2": 3x3, "image_size1": [w, h], '
                        '"image_size2": [w, h]} | null}; the alarm starts over.')
async def put_layout(request: Request, svc: Adaptations = Depends(adaptations)) -> dict:
    body = await json_object(request)
    return {**svc.set_layout(body), "alarm": svc.alarm_status()}
