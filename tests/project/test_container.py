"""The container: the Dockerfile's build context, and the podman smoke test (slow).

The smoke test runs scripts/container-smoke: it builds the service image with podman (its
base image bootstrapped with debootstrap, no registry needed), runs it on 127.0.0.1, POSTs
the STB pair and checks 21 joints per view. It needs root; it skips, saying why, where it
cannot run (no root, podman neither present nor installable).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "container-smoke"


def _dockerignore_allows(path: str, patterns: list[str]) -> bool:
    """Whether a context path survives .dockerignore (last matching pattern wins; the
    patterns used here are `*`, `!dir/` and `**/name` only)."""
    allowed = True
    for pattern in patterns:
        negate = pattern.startswith("!")
        body = pattern[1:] if negate else pattern
        body = body.rstrip("/")
        if body == "*" or path == body or path.startswith(body + "/"):
            allowed = negate
    return allowed


def test_every_copied_path_is_in_the_build_context() -> None:
    """A COPY of a path .dockerignore leaves out fails only at build time; catch it here."""
    patterns = [line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
                if line.strip() and not line.startswith("#")]
    sources = []
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        match = re.match(r"COPY\s+(?!--from)(\S+)\s+\S+$", line.strip())
        if match:
            sources.append(match.group(1))
    assert "pyproject.toml" in sources and "service" in sources
    left_out = [src for src in sources if not _dockerignore_allows(src.rstrip("/"), patterns)]
    assert not left_out, f".dockerignore leaves out what the Dockerfile copies: {left_out}"
    assert not _dockerignore_allows("data", patterns), "local data must stay out of the image"
    assert not _dockerignore_allows(".venv", patterns)


def test_images_run_exec_form_commands_as_a_non_root_user() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert 'CMD ["python", "-m", "service"]' in text
    assert 'CMD ["python", "-m", "adapter", "worker"]' in text
    stages = re.split(r"^FROM ", text, flags=re.M)
    for target in ("service", "worker"):
        stage = next(s for s in stages if re.match(rf"\S+ AS {target}\s", s))
        assert "USER s2dhand" in stage, f"the {target} image runs as root"
    service_deps = next(s for s in stages if s.split("\n")[0].endswith(" AS service-deps"))
    instructions = [line for line in service_deps.splitlines() if not line.lstrip().startswith("#")]
    assert not any("torch" in line.lower() for line in instructions), "torch in the service image"


@pytest.mark.slow
def test_container_smoke(tmp_path: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("the container smoke test needs root (podman as root, debootstrap)")
    if shutil.which("podman") is None and shutil.which("apt-get") is None:
        pytest.skip("podman is not installed and cannot be (no apt-get)")
    summary_path = tmp_path / "smoke.json"
    result = subprocess.run([str(SCRIPT), "--json", str(summary_path)], cwd=ROOT,
                            capture_output=True, text=True, timeout=1800)
    if result.returncode == 2:  # the script's "cannot run here"
        pytest.skip(result.stderr.strip().splitlines()[-1])
    assert result.returncode == 0, result.stderr[-6000:]
    summary = json.loads(summary_path.read_text())
    assert summary["ready_s"] is not None
    assert summary["service_image_mb"] < 500, f"service image {summary['service_image_mb']} MB"
