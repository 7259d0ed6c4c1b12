"""`python -m bench`: the benchmarks, one module each, all started the same way:

    .venv/bin/python -m bench.NAME [options]      # e.g. python -m bench.bench_detnet

This lists them (each one's first docstring line and its usage lines); `python -m bench
all` runs, one after the other, those that need nothing but the repository (no generated
data set under data/, no ../shared). Each prints a table and writes bench/results/*.json.
"""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# what a benchmark needs beyond the repository, where it needs anything: it is left out of `all`
NEEDS = {"bench_precision": "a generated source set (--data data/source)",
         "bench_rotation": "../shared/data/multiview_real (or a PATH.npz)",
         "bench_real": "../shared/data/real_pairs and multiview_real",
         "bench_real_sets": "the real sets' data (../shared for the capture), .venv-mediapipe (scripts/mediapipe-env)",
         "bench_inference": "a generated headset set (--data data/h1)",
         "bench_check": "a generated headset set (--data data/h2_tiny: .venv/bin/python -m adapter.data synth "
                        "--domain headset --rig rigs/headset2.json --frames 60 --out data/h2_tiny)"}


def benchmarks() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules([str(HERE)]) if m.name.startswith("bench_"))


def summary(doc: str) -> str:
    """A docstring's first paragraph (up to its first blank line) as one line: the whole first
    sentence, never cut at the end of the docstring's first line."""
    first = doc.strip().split("\n\n", 1)[0]
    return " ".join(first.split())


def describe(name: str, width: int = 100) -> str:
    """The module's first paragraph (wrapped) and its usage lines, the ones that start a
    program (read from the source, not imported)."""
    import ast
    import textwrap

    doc = ast.get_docstring(ast.parse((HERE / f"{name}.py").read_text())) or ""
    usage = [ln.strip() for ln in doc.splitlines() if ln.strip().startswith((".venv/bin/python", "python"))]
    need = f"\n    needs: {NEEDS[name]}" if name in NEEDS else ""
    text = textwrap.fill(f"{name}: {summary(doc)}", width, subsequent_indent="  ")
    return text + "".join(f"\n    {u}" for u in usage) + need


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
    print("The benchmarks (bench/), one module each; each prints a table and writes bench/results/*.json.")
    for name in names:
        print(describe(name))
    print("run one: .venv/bin/python -m bench.NAME [options]; the ones that need nothing more: "
          ".venv/bin/python -m bench all (make bench-all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
