"""schemathesis over the service's OpenAPI schema with every check (`-c all`, 40 examples per
operation, the admin token given so the admin routes are exercised too): no 5xx, no answer
outside its documented status, content type and schema, every request the schema calls valid
accepted and every invalid one refused, a 405's Allow naming all the path's methods. A server of
its own, so what it uploads or deletes touches no other test; jobs are queued for a worker that
never comes (runner=queue), since the contract is the intake, not a torch run per example. The
generators for the schema's custom formats and media types: tests/support/schemathesis_hooks.py,
loaded by the repository's schemathesis.toml, as a run by hand from the root loads them."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.server import ADMIN_TOKEN, ROOT, start_server

HOOKS = Path(__file__).resolve().parents[1] / "support" / "schemathesis_hooks.py"


@pytest.mark.slow
def test_schemathesis_every_check_passes(tmp_path):
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or shutil.which("st")
    if st is None:
        pytest.fail("schemathesis is not installed (pip install -e '.[dev]')")
    # The repository's schemathesis.toml, its hooks named by an absolute path: st runs in tmp_path
    # (its caches land there) and reads the schemathesis.toml it finds there.
    config = (ROOT / "schemathesis.toml").read_text()
    assert f'hooks = "tests/support/{HOOKS.name}"' in config
    (tmp_path / "schemathesis.toml").write_text(config.replace(f'"tests/support/{HOOKS.name}"', f'"{HOOKS}"'))
    # Batches of at most 4 pairs: the contract is the same, each batch call a quarter of the work.
    server = start_server(tmp_path / "data", runner="queue", max_batch_pairs=4, max_batch=4)
    try:
        out = subprocess.run([st, "run", f"{server.url}/openapi.json", "--checks", "all", "--max-examples", "40",
                              "--seed", "7", "--request-timeout", "60", "-H", f"Authorization: Bearer {ADMIN_TOKEN}",
                              "--report-dir", str(tmp_path / "report")],
                             capture_output=True, text=True, timeout=900, cwd=tmp_path)
    finally:
        server.stop()
    assert out.returncode == 0, out.stdout[-8000:] + out.stderr[-2000:]
    print(out.stdout[-2500:])  # the phases' times and counts, for `pytest -rP`
    assert "Traceback" not in server.log_text(), server.log_text()[-4000:]
