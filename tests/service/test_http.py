"""The HTTP surface around the routes, against a real uvicorn: who may read what (the jobs
need the admin token, reads included; pose, bundles, layout and health are open) and that the
schema, docs/service.md and the README say the same; the API docs served by the service;
every error body alike (the 413s included); a 405's Allow; the metrics naming every route."""

from __future__ import annotations

import json
import re

import pytest

from tests.support.server import LIMITS, ROOT, stb_request

JOB_READS = ("/v1/adaptations", "/v1/adaptations/{id}", "/v1/adaptations/{id}/events", "/v1/adaptations/{id}/logs")
OPEN_READS = ("/healthz", "/readyz", "/metrics", "/v1/bundles", "/v1/layout", "/openapi.json", "/docs")


@pytest.fixture(scope="module")
def client(service_server):
    with service_server.client() as c:
        yield c


def _error(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    body = r.json()
    assert (set(body) == {"error"} and set(body["error"]) == {"code", "message", "field"}
            and body["error"]["code"] == code)
    return body


# ----- who may read what -----------------------------------------------------------------

def test_the_jobs_reads_need_the_admin_token(client, service_server):
    admin = service_server.admin()
    for path in JOB_READS:
        url = path.replace("{id}", "0123456789ab")
        assert client.get(url, headers=admin).status_code in (200, 404), url  # 404: no such job
        r = client.get(url)
        _error(r, 401, "unauthorized")
        assert r.headers["www-authenticate"] == "Bearer"
        _error(client.get(url, headers={"Authorization": "Bearer wrong"}), 403, "forbidden")
    assert client.get("/v1/adaptations", headers=admin).json() == {"jobs": []}


def test_pose_bundles_layout_and_health_stay_open(client):
    for path in OPEN_READS:
        assert client.get(path).status_code == 200, path
    files, data = stb_request()
    assert client.post("/v1/pose", files=files, data=data).status_code == 200


def _documented_auth() -> dict[tuple[str, str], str]:
    """docs/service.md's API table: (method, path with {} for each parameter) -> open | admin."""
    rows = {}
    for line in (ROOT / "docs" / "service.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or cells[-1] not in ("open", "admin"):
            continue
        for method, path in re.findall(r"`(GET|POST|PUT|DELETE) (/[^`\[ ]*)", cells[0]):
            rows[(method, re.sub(r"\{[^}]*\}", "{}", path))] = cells[-1]
    return rows


def test_docs_table_the_schema_and_the_readme_say_the_same(client):
    schema = client.get("/openapi.json").json()
    documented = _documented_auth()
    in_schema = {(m.upper(), re.sub(r"\{[^}]*\}", "{}", p)): ("admin" if op.get("security") else "open")
                 for p, item in schema["paths"].items() for m, op in item.items()}
    assert {k: v for k, v in documented.items() if k in in_schema} == in_schema  # every operation, as documented
    for path in JOB_READS:
        assert in_schema[("GET", re.sub(r"\{[^}]*\}", "{}", path))] == "admin"
        assert 401 in map(int, schema["paths"][path.replace("{id}", "{job_id}")]["get"]["responses"])
    readme = (ROOT / "README.md").read_text()
    api = readme[readme.index("## The API"):]
    assert "every route of the\nadaptation jobs, reads included" in api
    assert "Reads and pose requests are open" not in readme


def test_the_viewer_asks_for_the_token_to_show_the_jobs():
    script = (ROOT / "service" / "static" / "viewer.js").read_text()
    assert "enter the admin token to see the jobs" in script
    assert 'fetch("/v1/adaptations?limit=20", { headers: { Authorization: `Bearer ${token}` } })' in script


# ----- the docs, served by the service ---------------------------------------------------

def test_the_docs_page_loads_nothing_from_elsewhere(client):
    page = client.get("/docs")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    refs = re.findall(r"""(?:src|href)=["']([^"']+)["']""", page.text) + re.findall(r"url: '([^']+)'", page.text)
    assert refs and all(ref.startswith("/") for ref in refs), refs
    for ref in refs:
        assert client.get(ref).status_code == 200, ref
    assert "validatorUrl" in page.text  # the schema is never sent to validator.swagger.io
    _error(client.get("/static/docs/../../pyproject.toml"), 404, "not_found")
    _error(client.get("/static/docs/index.html"), 404, "not_found")


# ----- one error body; a 405's Allow; metrics ----------------------------------------------

def test_every_413_has_the_one_error_body_byte_for_byte(service_server, client):
    files, data = stb_request()
    files["view1"] = ("big.png", b"\0" * (LIMITS["request_bytes"] + 1), "image/png")
    too_big = client.post("/v1/pose", files=files, data=data)  # refused from Content-Length
    other = client.post("/v1/pose/json", json={"view1": "x"})  # refused by the app (422)
    for r, code in ((too_big, "payload_too_large"), (other, "field_missing")):
        body = _error(r, 413 if r is too_big else 422, code)
        assert r.content == json.dumps(body, separators=(",", ":"), ensure_ascii=False).encode()
        assert r.headers["content-type"] == "application/json"
    assert too_big.headers["connection"] == "close"  # the unread body is still on the connection


@pytest.mark.parametrize("path, allow", [
    ("/v1/bundles", "GET, POST"), ("/v1/bundles/some-id", "GET, DELETE"), ("/v1/bundles/rollback", "POST"),
    ("/v1/adaptations", "GET, POST"), ("/v1/adaptations/0123456789ab", "GET, DELETE"), ("/v1/layout", "GET, PUT"),
    ("/v1/pose", "POST"), ("/docs", "GET")])
def test_a_405_allows_every_method_of_its_path(client, path, allow):
    r = client.options(path)
    _error(r, 405, "method_not_allowed")
    assert r.headers["allow"] == allow


def test_the_metrics_name_the_docs_and_the_schema(client):
    for path in ("/docs", "/openapi.json", "/static/docs/swagger-ui.css"):
        assert client.get(path).status_code == 200
    text = client.get("/metrics").text
    for route in ("/docs", "/openapi.json", "/static/docs/{name}"):
        assert f's2dhand_requests_total{{method="GET",route="{route}",status="200"}}' in text, route
    assert not re.search(r'route="unmatched",status="200"', text)


# ----- what the schema states, the service enforces ----------------------------------------

@pytest.mark.parametrize("k", [
    [[500, 0, 320], [0, 500, 240], [0, 0, 0]],      # singular: the alarm's epipolar check inverts K
    [[500, 0, 320], [1, 500, 240], [0, 0, 1]],      # not a pinhole matrix
    [[500, 0, 320], [0, 500, 240], [0, 0, True]],   # a JSON boolean is no number
    [[500, 0, 320], [0, 500, 240], [0, 0, "1"]],
    [[5e-324, 0, 320], [0, 500, 240], [0, 0, 1]],  # no camera's focal length: the check's numbers overflow
    [[500, 0, 1e300], [0, 500, 240], [0, 0, 1]],
])
def test_layout_intrinsics_are_pinhole_matrices_of_numbers(client, service_server, k):
    good = [[500, 0, 320], [0, 500, 240], [0, 0, 1]]
    body = {"name": "rig-http", "intrinsics": {"K1": good, "K2": k}}
    _error(client.put("/v1/layout", json=body, headers=service_server.admin()), 422, "invalid_intrinsics")


@pytest.mark.parametrize("scale", ["5e-324", "9.99"])
def test_a_hand_scale_under_10_mm_is_refused(client, scale):
    files, data = stb_request()
    _error(client.post("/v1/pose", files=files, data={**data, "hand_scale_mm": scale}), 422, "invalid_request")


def test_the_jobs_settings_schema_is_the_intake_key_for_key():
    from jobstore import SETTINGS, SettingsError, validate_settings
    from service.schemas import JOB_SETTINGS

    props = JOB_SETTINGS["properties"]
    assert set(props) == set(SETTINGS) and JOB_SETTINGS["additionalProperties"] is False
    for key, rule in props.items():
        rules = rule.get("anyOf", [rule])
        for r in rules:  # every bound the schema states, the intake takes; one step past it, refuses
            if "enum" in r or "const" in r:
                for value in r.get("enum", [r.get("const")]):
                    validate_settings({key: value})
            elif r.get("type") == "boolean":
                validate_settings({key: True})
                with pytest.raises(SettingsError):
                    validate_settings({key: 1})
            else:
                if "minimum" in r:
                    validate_settings({key: r["minimum"]})
                    with pytest.raises(SettingsError):
                        validate_settings({key: r["minimum"] - (1 if r["type"] == "integer" else 1e-9)})
                if "exclusiveMinimum" in r:
                    with pytest.raises(SettingsError):
                        validate_settings({key: r["exclusiveMinimum"]})
                if "maximum" in r:
                    validate_settings({key: r["maximum"]})
                    with pytest.raises(SettingsError):
                        validate_settings({key: r["maximum"] + 1e-9})
