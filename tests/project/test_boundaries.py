"""The import boundaries (DESIGN.md "Layout", docs/jobs.md "Who imports whom"): the on-device
service never imports torch, the job store neither side, the adapter nothing of the service."""

import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _modules(package: str) -> list[str]:
    names = [package]
    for info in pkgutil.walk_packages([str(ROOT / package)], prefix=package + "."):
        names.append(info.name)
    return names


def test_service_clients_and_handpose_import_without_torch():
    modules = _modules("handpose") + _modules("service") + _modules("clients") + _modules("jobstore")
    code = ("import importlib, sys\n"
            f"for name in {modules!r}:\n"
            "    importlib.import_module(name)\n"
            "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
            "print(len(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "0", f"torch imported by one of {modules}"


def test_the_engine_loads_and_runs_the_shipped_bundle_without_torch():
    """Not only importable: loading, verifying and predicting a pair pulls in no torch either."""
    code = ("import sys\n"
            "from pathlib import Path\n"
            "from service.engine import Engine, PairInput, decode_image\n"
            "d = Path('models/bundles')\n"
            "e = Engine.load(d / (d / 'DEFAULT').read_text().strip())\n"
            "e.warmup(2)\n"
            "im = [decode_image(Path('assets/stb', n).read_bytes()) for n in ('BB_left_0.png', 'BB_right_0.png')]\n"
            "[o] = e.predict([PairInput(im[0], im[1], left=True)])\n"
            "assert o.fused1.shape == (21, 3)\n"
            "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
            "print(len(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "0", "torch imported while the engine ran"


def test_the_job_store_imports_neither_side():
    """jobstore/ is shared by the service and the worker: standard library only, so importing
    it pulls in no torch, no FastAPI (nor pydantic, numpy)."""
    code = ("import importlib, sys\n"
            f"for name in {_modules('jobstore')!r}:\n"
            "    importlib.import_module(name)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'fastapi', 'starlette', 'pydantic',\n"
            "                                                            'numpy', 'service', 'adapter'))\n"
            "print(bad)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", f"jobstore imported {out.stdout.strip()}"


def test_the_adapter_imports_nothing_from_the_service():
    """The worker image holds adapter/, handpose/ and jobstore/, not service/: no module of
    adapter/ may import it (at the top or inside a function)."""
    import ast

    offenders = []
    for path in sorted((ROOT / "adapter").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            offenders += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                          if n == "service" or n.startswith("service.")]
    assert not offenders, offenders
