"""The on-device service must never import torch (DESIGN.md "Layout")."""

import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _modules(package: str) -> list[str]:
    names = [package]
    for info in pkgutil.walk_packages([str(ROOT / package)], prefix=package + "."):
        names.append(info.name)
    return names


def test_service_clients_and_handpose_import_without_torch():
    modules = _modules("handpose") + _modules("service") + _modules("clients")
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
