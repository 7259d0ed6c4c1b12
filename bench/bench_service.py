"""The service through HTTP against the bare engine, in one run: p50 / p99 latency and pairs/s
at concurrency 1, 4 and 16, and the engine's own pair latency (batch 1) and batch-16 throughput.

    .venv/bin/python -m bench.bench_service [--seconds 8]

The server is `python -m service` in its own process (a temp data dir seeded with the shipped
bundle); the load generator runs in another process (threads with keep-alive httpx clients
posting the STB pair's 128x128 hand crops as PNG), and reports its own CPU share: on a 2-core
machine it competes with the server. Writes bench/results/service.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from bench.common import machine, print_table, time_call, write_json

ROOT = Path(__file__).resolve().parent.parent
STB = ROOT / "assets" / "stb"


def stb_crop_pngs() -> tuple[bytes, bytes]:
    from handpose.crop import crop_image

    boxes = json.loads((STB / "boxes.json").read_text())
    out = []
    for name in ("BB_left_0.png", "BB_right_0.png"):
        image = cv2.imread(str(STB / name), cv2.IMREAD_COLOR)
        out.append(cv2.imencode(".png", crop_image(image, np.asarray(boxes[name]))[0])[1].tobytes())
    return out[0], out[1]


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (and its waited-for children), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return sum(int(v) for v in fields[11:15]) / os.sysconf("SC_CLK_TCK")


# ----- the load generator (its own process) ------------------------------------------------

def load(url: str, concurrency: int, seconds: float, warmup: float) -> dict:
    import httpx

    c1, c2 = stb_crop_pngs()
    files = {"view1": ("1.png", c1, "image/png"), "view2": ("2.png", c2, "image/png")}
    latencies: list[float] = []
    errors = [0]
    t_start = time.perf_counter()
    t_measure, t_end = t_start + warmup, t_start + warmup + seconds
    lock = threading.Lock()

    def worker():
        with httpx.Client(base_url=url, timeout=60) as c:
            while True:
                t0 = time.perf_counter()
                if t0 >= t_end:
                    return
                r = c.post("/v1/pose", files=files, data={"hand": "left"})
                t1 = time.perf_counter()
                with lock:
                    if r.status_code != 200:
                        errors[0] += 1
                    elif t0 >= t_measure:
                        latencies.append((t1 - t0) * 1000.0)

    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    for t in threads:
        t.start()
    time.sleep(max(0.0, t_measure - time.perf_counter()))
    cpu0 = time.process_time()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t_measure
    cpu = time.process_time() - cpu0
    lat = np.asarray(latencies)
    return {"concurrency": concurrency, "requests": int(lat.size), "errors": errors[0],
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
            "pairs_per_s": float(lat.size / wall), "loadgen_cpu_share": cpu / wall / (os.cpu_count() or 1)}


# ----- the bare engine -----------------------------------------------------------------------

def bare_engine(bundle_dir: Path, repeats: int) -> dict:
    from service.engine import Engine, PairInput, decode_image

    c1, c2 = stb_crop_pngs()
    engine = Engine.load(bundle_dir)
    engine.warmup()
    pair = PairInput(decode_image(c1), decode_image(c2), left=True)
    one = time_call(lambda: engine.predict([pair]), repeats=repeats * 3, warmup=3)
    sixteen = time_call(lambda: engine.predict([pair] * 16), repeats=repeats, warmup=2)
    return {"pair_ms_batch1": one["median_ms"], "batch16_ms": sixteen["median_ms"],
            "pairs_per_s_batch16": 16000.0 / sixteen["median_ms"], "pairs_per_s_batch1": 1000.0 / one["median_ms"]}


def batch_stats(url: str) -> tuple[float, float]:
    import httpx

    text = httpx.get(url + "/metrics", timeout=10).text
    get = lambda name: float(re.search(rf"^{name} (\S+)$", text, re.M).group(1))  # noqa: E731
    return get("s2dhand_batch_size_sum"), get("s2dhand_batch_size_count")


def start_server(data_dir: Path) -> tuple[subprocess.Popen, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("S2DHAND_")}
    env.update({"PYTHONPATH": str(ROOT), "S2DHAND_PORT": "0", "S2DHAND_DATA_DIR": str(data_dir),
                "S2DHAND_LOG_LEVEL": "info"})  # info: uvicorn's start-up line carries the URL
    log = data_dir.parent / "server.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT, env=env, stdout=out,
                                stderr=subprocess.STDOUT)
    for _ in range(1200):
        m = re.search(r"Uvicorn running on (http://\S+:\d+)", log.read_text(errors="replace"))
        if m:
            return proc, m.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    raise SystemExit(f"server did not start:\n{log.read_text()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="measured seconds per concurrency")
    parser.add_argument("--warmup", type=float, default=1.5)
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--load", metavar="URL", help=argparse.SUPPRESS)  # the load-generator process
    args = parser.parse_args()
    if args.load:
        print(json.dumps(load(args.load, args.concurrency[0], args.seconds, args.warmup)))
        return

    info = machine() | {"note": "2 cores shared with other work; server, load generator and engine on the same cores"}
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp) / "data"
        proc, url = start_server(data_dir)
        try:
            import httpx

            for _ in range(600):
                try:
                    ready = httpx.get(url + "/readyz", timeout=5)
                    if ready.status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
            bundle = ready.json()["bundle_id"]
            # The bare engine first, the server idle beside it.
            engine = bare_engine(data_dir / "bundles" / bundle, args.repeats)
            print(f"bare engine ({bundle}): pair {engine['pair_ms_batch1']:.1f} ms at batch 1, "
                  f"{engine['pairs_per_s_batch16']:.1f} pairs/s at batch 16", flush=True)
            rows = []
            for c in args.concurrency:
                s0, n0 = batch_stats(url)
                cpu0, t0 = cpu_seconds(proc.pid), time.perf_counter()
                out = subprocess.run([sys.executable, "-m", "bench.bench_service", "--load", url,
                                      "--concurrency", str(c), "--seconds", str(args.seconds),
                                      "--warmup", str(args.warmup)],
                                     cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                                     capture_output=True, text=True, check=True)
                row = json.loads(out.stdout.strip().splitlines()[-1])
                s1, n1 = batch_stats(url)
                row["server_cpu_share"] = ((cpu_seconds(proc.pid) - cpu0) / (time.perf_counter() - t0)
                                           / (os.cpu_count() or 1))
                row["mean_batch"] = (s1 - s0) / max(n1 - n0, 1)
                row["p50_vs_engine_pair"] = row["p50_ms"] / engine["pair_ms_batch1"]
                row["pairs_per_s_vs_engine_b16"] = row["pairs_per_s"] / engine["pairs_per_s_batch16"]
                rows.append(row)
                print(f"  concurrency {c:>2}: p50 {row['p50_ms']:.1f} ms, p99 {row['p99_ms']:.1f} ms, "
                      f"{row['pairs_per_s']:.1f} pairs/s", flush=True)
        finally:
            proc.terminate()
            proc.wait(30)
    print_table(rows, [("concurrency", "clients", "d"), ("p50_ms", "p50 ms", ".1f"), ("p99_ms", "p99 ms", ".1f"),
                       ("pairs_per_s", "pairs/s", ".1f"), ("mean_batch", "mean batch", ".1f"),
                       ("p50_vs_engine_pair", "p50/engine", ".2f"), ("pairs_per_s_vs_engine_b16", "thru/eng16", ".2f"),
                       ("loadgen_cpu_share", "loadgen CPU", ".2f"), ("server_cpu_share", "server CPU", ".2f"),
                       ("errors", "errors", "d")])
    goals = {"p50_c1_le_1.15x_engine_pair": (rows[0]["p50_vs_engine_pair"] <= 1.15
                                             if rows[0]["concurrency"] == 1 else None),
             "pairs_per_s_c16_ge_0.9x_engine_b16": next((r["pairs_per_s_vs_engine_b16"] >= 0.9 for r in rows
                                                         if r["concurrency"] == 16), None)}
    print(f"engine: {engine}\ngoals: {goals}\nmachine: {info}")
    write_json("service.json", {"machine": info, "bundle": bundle, "engine": engine, "http": rows, "goals": goals,
                                "load": "STB pair's 128x128 hand crops as PNG, multipart, hand=left, "
                                        "keep-alive clients",
                                "seconds": args.seconds, "command": "python -m bench.bench_service"})


if __name__ == "__main__":
    main()
