"""The README's snippets run as written: parsed from README.md itself (so a README that drifts
fails here) and run against a real `python -m service` on loopback. The curl request (its
answer against the one the README shows), the Python client block, and the command lines
`pose`, `status`, `bundles`, `layout` and `adapt`; the placeholder `pairs/` becomes a small
folder of pairs made here (crops of the STB pair). Covered by their own tests: the container
lines (tests/project/test_container.py) and `stream --video1 a.mp4` (tests/clients/test_client.py).
Quick: the boxes, curl and the read-only command lines. Slow: the two lines that start an
adaptation job (the Python block, `adapt --wait`), each a real job on 16 pairs."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.jobs import stb_pairs
from tests.support.server import ROOT, STB, start_server

README = ROOT / "README.md"
DEFAULT_BUNDLE = (ROOT / "models" / "bundles" / "DEFAULT").read_text().strip()
BOXES = json.loads((STB / "boxes.json").read_text())
COVERED_ELSEWHERE = {"stream": "tests/clients/test_client.py (test_cli_stream_*)"}
PAIRS_PLACEHOLDER = "pairs/"
TERMINAL_OK = ("done", "rejected")  # a job that ran; failed would be a job accepted that could not run


# --------------------------------------------------------------------------- parsing README.md
def fenced_blocks(lang: str) -> list[str]:
    """The README's fenced code blocks of one language, in order."""
    return re.findall(rf"^```{lang}\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def one_block(lang: str, marker: str) -> str:
    blocks = [b for b in fenced_blocks(lang) if marker in b]
    assert len(blocks) == 1, f"README.md: expected one ```{lang} block with {marker!r}, found {len(blocks)}"
    return blocks[0]


def shell_commands(block: str) -> list[list[str]]:
    """A bash block's commands: continuation lines joined, comments dropped, split as the shell
    would (shlex), one list per command (`a; b` gives two)."""
    joined = re.sub(r"\\\n", " ", block)
    out = []
    for line in joined.splitlines():
        words = shlex.split(line, comments=True)
        while words:
            cut = words.index(";") if ";" in words else len(words)
            if words[:cut]:
                out.append(words[:cut])
            words = words[cut + 1:]
    return out


def curl_command() -> list[str]:
    (cmd,) = [c for c in shell_commands(one_block("bash", "curl ")) if c[0] == "curl"]
    return cmd


def cli_commands() -> list[list[str]]:
    """The `.venv/bin/python -m clients ...` lines of the README's command-line block."""
    block = one_block("bash", ".venv/bin/python -m clients pose")
    cmds = [c for c in shell_commands(block) if c[:3] == [".venv/bin/python", "-m", "clients"]]
    assert cmds, "README.md: no `.venv/bin/python -m clients` lines"
    return cmds


def shown_answer() -> dict:
    """The answer the README shows for the curl request, its elisions (`...`) dropped: a dict
    or list shown in part stands for the first items of the real one."""
    text = one_block("json", '"bundle_id"')
    text = re.sub(r"\{\.\.\.\}", "{}", text)
    text = re.sub(r"\[\.\.\.\]", "[]", text)
    text = re.sub(r",\s*\.\.\.\s*\]", "]", text)
    return json.loads(text)


def flag_value(cmd: list[str], flag: str) -> str:
    for i, w in enumerate(cmd):
        if w == flag:
            return cmd[i + 1]
        if w.startswith(flag + "="):
            return w.split("=", 1)[1]
    raise AssertionError(f"{flag} not in {cmd}")


def numbers(text: str) -> list[float]:
    return [float(v) for v in re.split(r"[,\s]+", text.strip(" ()[]")) if v]


def assert_shown(shown, actual, path: str = "answer") -> None:
    """Every value the README shows is the real answer's, rounded as shown (one decimal)."""
    if isinstance(shown, dict):
        for k, v in shown.items():
            assert k in actual, f"README shows {path}.{k}, the service does not answer it"
            assert_shown(v, actual[k], f"{path}.{k}")
    elif isinstance(shown, list):
        assert len(shown) <= len(actual), f"{path}: README shows {len(shown)} items, the answer has {len(actual)}"
        for i, v in enumerate(shown):
            assert_shown(v, actual[i], f"{path}[{i}]")
    elif isinstance(shown, float) or (isinstance(shown, int) and not isinstance(shown, bool)):
        assert abs(shown - actual) <= 0.05 + 1e-6, f"{path}: README shows {shown}, the service answers {actual}"
    else:
        assert shown == actual, f"{path}: README shows {shown!r}, the service answers {actual!r}"


# --------------------------------------------------------------------------- the setting
@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = start_server(tmp_path_factory.mktemp("readme") / "data", max_batch=2, cancel_deadline_s=5)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    return stb_pairs(tmp_path_factory.mktemp("readme_pairs") / "pairs")


def env_for(server) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("S2DHAND_")}
    env.update({"PYTHONPATH": str(ROOT), "S2DHAND_URL": server.url, "S2DHAND_ADMIN_TOKEN": server.token})
    return env


def run_cli(server, cmd: list[str], pairs: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """A README command line as written, with this interpreter for .venv/bin/python, the
    service's URL and token from the environment (as the README says), pairs/ replaced."""
    args = [str(pairs) if pairs is not None and w == PAIRS_PLACEHOLDER else w for w in cmd[1:]]
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env_for(server), capture_output=True,
                          text=True, timeout=timeout)


# --------------------------------------------------------------------------- tests
def test_the_readme_boxes_are_the_demo_boxes():
    """curl, the Python block and the CLI send assets/stb/boxes.json's boxes to the last digit
    (the offline demo's, from STB's labels): 0.1 px of rounding moved the disagreement 0.2°."""
    want1, want2 = BOXES["BB_left_0.png"], BOXES["BB_right_0.png"]
    curl = curl_command()
    fields = dict(curl[i + 1].split("=", 1) for i, w in enumerate(curl) if w == "-F")
    assert numbers(fields["box1"]) == want1 and numbers(fields["box2"]) == want2
    assert fields["hand"] == BOXES["hand"]
    py = one_block("python", "from clients import")
    assert numbers(re.search(r"box1=(\([^)]*\))", py).group(1)) == want1
    assert numbers(re.search(r"box2=(\([^)]*\))", py).group(1)) == want2
    (pose,) = [c for c in cli_commands() if c[3] == "pose"]
    assert numbers(flag_value(pose, "--box1")) == want1 and numbers(flag_value(pose, "--box2")) == want2


def test_the_readme_curl_request_answers_what_the_readme_shows(server):
    cmd = [w.replace("http://127.0.0.1:8000", server.url) for w in curl_command()]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    answer = json.loads(r.stdout)
    assert answer["bundle_id"] == DEFAULT_BUNDLE
    shown = shown_answer()
    shown.pop("timings")  # this machine's, not the answer's
    assert_shown(shown, answer)


def test_the_readme_command_lines_run(server):
    cmds = cli_commands()
    assert {c[3] for c in cmds} == {"pose", "stream", "adapt", "bundles", "layout", "status"}
    for cmd in cmds:
        if cmd[3] in COVERED_ELSEWHERE or cmd[3] == "adapt":  # adapt: the slow test below
            continue
        r = run_cli(server, cmd)
        assert r.returncode == 0, (cmd, r.stdout, r.stderr)
        if cmd[3] == "pose":
            first = r.stdout.splitlines()[0]
            assert first.startswith(f"bundle {DEFAULT_BUNDLE}  layout stb  hand left"), first
            shown = shown_answer()["disagreement_deg"]
            assert abs(float(re.search(r"disagreement ([\d.]+) deg", first).group(1)) - shown) <= 0.05 + 1e-6
        elif cmd[3] == "bundles":
            assert any(line.split()[:2] == ["*", DEFAULT_BUNDLE] for line in r.stdout.splitlines()), r.stdout
        elif cmd[3] == "layout":
            assert r.stdout.startswith("layout stb"), r.stdout
        elif cmd[3] == "status":
            assert f"ready: bundle {DEFAULT_BUNDLE}" in r.stdout, r.stdout


def test_a_placeholder_pairs_folder_is_a_local_input_error(server, tmp_path):
    """The Python block as written, where no pairs/ is: the client's own error, exit 2 from the CLI."""
    code = one_block("python", "from clients import").replace("http://127.0.0.1:8000", server.url)
    code = code.replace('"pairs/"', repr(str(tmp_path / "pairs")))
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env_for(server), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1 and "clients.errors.LocalFileNotFound: local_file_not_found:" in r.stderr, r.stderr
    (adapt,) = [c for c in cli_commands() if c[3] == "adapt"]
    (tmp_path / "not_pairs").mkdir()
    r = run_cli(server, adapt, tmp_path / "not_pairs")
    assert r.returncode == 2 and "local_not_pairs" in r.stderr and "view1/" in r.stderr, r.stderr


@pytest.mark.slow
def test_the_readme_python_block_and_adapt_line_run_their_jobs(server, pairs):
    code = one_block("python", "from clients import").replace("http://127.0.0.1:8000", server.url)
    assert code.count('"pairs/"') == 1, "README.md: the Python block's placeholder folder is no longer \"pairs/\""
    code = code.replace('"pairs/"', repr(str(pairs)))
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env_for(server), capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    first, second, last = r.stdout.strip().splitlines()
    assert first.endswith(DEFAULT_BUNDLE) and second.split()[0] == DEFAULT_BUNDLE
    state, bundle, activated = last.split()
    assert state in TERMINAL_OK, r.stdout
    assert activated == str(state == "done"), r.stdout  # wait returned after the activation outcome

    (adapt,) = [c for c in cli_commands() if c[3] == "adapt"]
    r = run_cli(server, adapt, pairs, timeout=900)
    last = r.stdout.strip().splitlines()[-1]
    assert r.returncode in (0, 6), (r.returncode, r.stdout, r.stderr)
    if r.returncode == 0:
        assert re.fullmatch(r"job \w+ done: bundle \S+ \(active\)", last), last
    else:
        assert " rejected: bundle " in last and "check:" in last, last
