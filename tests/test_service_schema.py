"""schemathesis over the service's OpenAPI schema (bounded examples, admin token given so the
change routes are exercised too): no 5xx, no answer outside its documented status, content
type and schema. A server of its own, so what it uploads or deletes touches no other test."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service_harness import ADMIN_TOKEN, start_server

CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance"


@pytest.mark.slow
def test_schemathesis_finds_no_5xx(tmp_path):
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or shutil.which("st")
    if st is None:
        pytest.fail("schemathesis is not installed (pip install -e '.[dev]')")
    server = start_server(tmp_path / "data")
    try:
        out = subprocess.run([st, "run", f"{server.url}/openapi.json", "--checks", CHECKS, "--max-examples", "12",
                              "--seed", "7", "--no-shrink", "--phases", "examples,coverage,fuzzing",
                              "--request-timeout", "60", "-H", f"Authorization: Bearer {ADMIN_TOKEN}",
                              "--report-dir", str(tmp_path / "report")],
                             capture_output=True, text=True, timeout=900, cwd=tmp_path)  # its cache lands there
    finally:
        server.stop()
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert "Traceback" not in server.log_text(), server.log_text()[-4000:]
