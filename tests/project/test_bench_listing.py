"""`make bench` (`python -m bench`) lists every benchmark with its whole first sentence(s) and
the command lines that start it, all as `.venv/bin/python -m ...` (a newcomer copies them)."""

import re
import subprocess
import sys

from bench.__main__ import benchmarks
from tests.support.server import ROOT


def test_the_listing_has_whole_descriptions_and_a_usage_line_for_every_benchmark():
    out = subprocess.run([sys.executable, "-m", "bench"], cwd=ROOT, capture_output=True, text=True, check=True,
                         env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)}).stdout
    entries = re.split(r"\n(?=bench_\w+: )", out.split("\n", 1)[1].rsplit("\nrun one:", 1)[0])
    assert [e.split(":", 1)[0] for e in entries] == benchmarks()
    for entry in entries:
        name = entry.split(":", 1)[0]
        text = " ".join(ln.strip() for ln in entry.splitlines() if not ln.startswith("    "))
        assert text.rstrip().endswith((".", "?", ")")), f"{name}: description cut mid-sentence: {text!r}"
        usage = [ln.strip() for ln in entry.splitlines() if ln.startswith("    ") and not ln.startswith("    needs:")]
        assert any(u.startswith(f".venv/bin/python -m bench.{name}") for u in usage), f"{name}: no usage line"
    commands = [ln for ln in out.splitlines() if "python -m" in ln and not ln.startswith("bench_")]
    assert all(".venv/bin/python -m" in ln for ln in commands), [ln for ln in commands if ".venv/bin" not in ln]
