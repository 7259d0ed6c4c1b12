"""`python -m bench`: the benchmarks, one module each, all started the same way:

    .venv/bin/python -m bench.NAME [options]      # e.g. python -m bench.bench_detnet

This lists them (each one's first docstring line and its usage lines); `python -m bench
all` runs, one after the other, those that need nothing but the repository (no generated
data set under data/, no ../shared). Each prints a table and writes bench/results/*.json.
"""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# what a benchmark needs beyond the repository, where it needs anything: it is left out of `all`
NEEDS = {"bench_precision": "a generated source set (--data data/source)",
         "bench_rotation": "../shared/data/multiview_real (or a PATH.npz)",
         "bench_real": "../shared/data/real_pairs and multiview_real",
         "bench_inference": "a generated headset set (--data data/h1)",
         "bench_check": "a generated headset set (--data data/h2_tiny: python -m adapter.data synth --domain headset "
                        "--rig rigs/headset2.json --frames 60 --out data/h2_tiny)"}


def benchmarks() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules([str(HERE)]) if m.name.startswith("bench_"))


def describe(name: str) -> str:
    """The module's first docstring line and its usage lines (read from the source, not imported)."""
    import ast

    doc = ast.get_docstring(ast.parse((HERE / f"{name}.py").read_text())) or ""
    lines = doc.splitlines()
    usage = [ln.strip() for ln in lines if ln.strip().startswith((".venv/bin/python", "python"))]
    need = f"\n    needs: {NEEDS[name]}" if name in NEEDS else ""
    return f"{name}: {lines[0] if lines else ''}" + "".join(f"\n    {u}" for u in usage) + need


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    names = benchmarks()
    if argv[:1] == ["all"]:
        for name in names:
            if name in NEEDS:
                print(f"== {name}: skipped, needs {NEEDS[name]}")
                continue
            print(f"== python -m bench.{name}", flush=True)
            rc = subprocess.call([sys.executable, "-m", f"bench.{name}"], cwd=HERE.parent)
            if rc:
                return rc
        return 0
    print(__doc__.splitlines()[0].replace("`", ""))
    for name in names:
        print(describe(name))
    print("run one: python -m bench.NAME [options]; the ones that need nothing more: python -m bench all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
