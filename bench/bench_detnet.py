"""DetNet cost: parameters, MACs and torch-eager CPU latency at batch 1, 2 and 16, both trunks.

    .venv/bin/python -m bench.bench_detnet [--repeats 7]

Both trunks are timed in the same run, interleaved per batch size, after a warm-up;
figures are medians. Writes bench/results/detnet.json.
"""

from __future__ import annotations

import argparse

import torch

from adapter.detnet import build_detnet, count_macs
from bench.common import machine, print_table, time_call, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 2, 16])
    args = parser.parse_args()
    torch.manual_seed(0)
    info = machine() | {"torch": torch.__version__, "threads": torch.get_num_threads()}
    models = {t: build_detnet(t).eval() for t in ("faithful", "light")}
    rows = []
    for batch in args.batches:
        x = torch.rand(batch, 3, 128, 128) - 0.5
        for trunk, model in models.items():
            with torch.inference_mode():
                timing = time_call(lambda: model(x), repeats=args.repeats)
            rows.append({"trunk": trunk, "batch": batch,
                         "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
                         "gmac_per_image": count_macs(model) / 1e9,
                         "ms_per_batch": timing["median_ms"],
                         "ms_per_image": timing["median_ms"] / batch,
                         "images_per_s": 1000.0 * batch / timing["median_ms"], **timing})
            print(f"  {trunk:>8} batch {batch:>3}: {timing['median_ms']:.1f} ms", flush=True)
    print(f"machine: {info}")
    print_table(rows, [("trunk", "trunk", ""), ("batch", "batch", "d"), ("params_M", "params M", ".2f"),
                       ("gmac_per_image", "GMAC/img", ".2f"), ("ms_per_batch", "ms/batch", ".1f"),
                       ("ms_per_image", "ms/img", ".1f"), ("images_per_s", "img/s", ".1f")])
    write_json("detnet.json", {"machine": info, "rows": rows})


if __name__ == "__main__":
    main()
