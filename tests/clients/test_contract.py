"""The client's typed results against the service, so the two cannot drift: every dataclass of
clients/models.py that has an OpenAPI schema has exactly its fields, required-ness and types;
every route the client calls is in the schema with that method; the untyped answers (jobs,
layout, alarm) have exactly the keys the service's own serialisers write."""

from __future__ import annotations

import dataclasses
import re
import types
import typing

import numpy as np
import pytest

from clients import Pair, calls
from clients import models as M
from clients.client import METHODS

# client dataclass -> the service's schema component
SCHEMAS = {M.Health: "Health", M.Ready: "Ready", M.ViewPose: "ViewPose", M.FusedPose: "FusedPose",
           M.Timings: "Timings", M.PoseResult: "PoseResponse", M.PoseBatch: "PoseBatchResponse",
           M.BundleInfo: "BundleInfo", M.BundleList: "BundleList", M.ActiveBundle: "ActiveBundle"}
COMPONENT_OF = {cls: name for cls, name in SCHEMAS.items()}


@pytest.fixture(scope="module")
def openapi(tmp_path_factory) -> dict:
    from service.app import create_app
    from service.config import Settings

    return create_app(Settings(data_dir=tmp_path_factory.mktemp("contract") / "data")).openapi()


def _schema_type(prop: dict) -> str:
    """A JSON schema property as a type string: 'str', 'list[list[float]]', 'opt[ViewPose]'."""
    if "$ref" in prop:
        return prop["$ref"].rsplit("/", 1)[-1]
    if "anyOf" in prop:
        kinds = [p for p in prop["anyOf"] if p.get("type") != "null"]
        inner = _schema_type(kinds[0]) if len(kinds) == 1 else "any"
        return f"opt[{inner}]" if len(kinds) < len(prop["anyOf"]) else inner
    t = prop.get("type")
    if t == "array":
        return f"list[{_schema_type(prop.get('items', {}))}]"
    if "enum" in prop or "const" in prop:  # a Literal: the client keeps it a str
        return "str"
    return {"string": "str", "number": "float", "integer": "int", "boolean": "bool", "object": "dict"}.get(t, "any")


def _hint_type(tp) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return f"opt[{_hint_type(inner[0])}]"
    if origin is list:
        return f"list[{_hint_type(typing.get_args(tp)[0])}]"
    if dataclasses.is_dataclass(tp):
        return COMPONENT_OF[tp]
    return {str: "str", float: "float", int: "int", bool: "bool", dict: "dict"}.get(tp, "any")


@pytest.mark.parametrize("cls", list(SCHEMAS), ids=lambda c: c.__name__)
def test_dataclass_matches_the_openapi_schema(openapi, cls):
    schema = openapi["components"]["schemas"][SCHEMAS[cls]]
    props, required = schema["properties"], set(schema.get("required", []))
    fields = {f.name: f for f in dataclasses.fields(cls)}
    assert set(fields) == set(props), f"{cls.__name__} vs {SCHEMAS[cls]}: {set(fields) ^ set(props)}"
    hints = typing.get_type_hints(cls)
    for name, f in fields.items():
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        assert has_default == (name not in required), f"{cls.__name__}.{name}: required-ness differs"
        assert _hint_type(hints[name]) == _schema_type(props[name]), f"{cls.__name__}.{name}"


def test_every_route_the_client_calls_is_in_the_schema(openapi, tmp_path):
    png = tmp_path / "a.png"
    png.write_bytes(b"x")
    pairs = tmp_path / "pairs"
    for v in ("view1", "view2"):
        (pairs / v).mkdir(parents=True)
    args = {"pose": (png, png), "pose_many": ([Pair(png, png)],), "bundle": ("b",), "download_bundle": ("b",),
            "upload_bundle": (b"x",), "activate_bundle": ("b",), "delete_bundle": ("b",),
            "adapt": ("rig", pairs), "job": ("j",), "cancel": ("j",), "job_logs": ("j",), "set_layout": ("rig",)}
    templates = {(m.upper(), re.compile("^" + re.sub(r"\{[^}]+\}", "[^/]+", p) + "$"))
                 for p, ops in openapi["paths"].items() for m in ops}
    for name in METHODS:
        call = getattr(calls, name)(*args.get(name, ()))
        assert any(m == call.method and t.match(call.path) for m, t in templates), f"{name}: {call.method} {call.path}"


def test_job_layout_and_alarm_fields_match_the_service_serialisers(tmp_path):
    from jobstore import Job
    from service.alarm import LayoutAlarm

    job = Job(id="j1", layout="rig", state="queued", created="t", updated="t",
              spec={"source": {"kind": "recent"}}).to_dict()
    assert set(job) == {f.name for f in dataclasses.fields(M.Job)}
    assert M.from_json(M.Job, job).state == "queued"
    alarm = {**LayoutAlarm(np.eye(3)).status(), "bundle_id": None}  # what Adaptations.alarm_status answers
    assert set(alarm) == {f.name for f in dataclasses.fields(M.Alarm)}
    parsed = M.from_json(M.Alarm, alarm)
    assert parsed.changed is False and parsed.window == alarm["window"]
    assert {f.name for f in dataclasses.fields(M.Layout)} == {"name", "intrinsics", "alarm"}
