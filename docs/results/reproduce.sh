#!/usr/bin/env bash
# Regenerates every S2DHand result under docs/results/ at the reduced size used here
# (1 adaptation epoch on the first 600 adapt pairs of each camera pair, N = 1000 pairs for the
# initial R, batch 32). Needs data/h1 and data/h2 (README, "Data"). Every step is resumable:
# finished cells are skipped, so run it again after an interruption.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
SIZE=(--epochs "${EPOCHS:-1}" --limit "${LIMIT:-600}")
CROSS=cross=models/pretrained/detnet_light.pt
IN=in=models/pretrained/detnet_light_indomain.pt
# Fig. 6 / Fig. 7: no training, the pre-trained models' predictions on the adapt splits
$PY -m adapter study --checkpoint models/pretrained/detnet_light.pt --data data/h1 data/h2 --out docs/results/study_cross
# Table 2: all 6 pairs of both headsets, cross-domain and in-domain pre-training
$PY -m adapter experiments table2 --pretrained $CROSS $IN --data data/h1 data/h2 --out docs/results/table2 "${SIZE[@]}"
$PY -m adapter study --checkpoint models/pretrained/detnet_light_indomain.pt --data data/h1 data/h2 --out docs/results/study_in
# Table 3 (ablation): 4 pairs cross-domain, 2 in-domain; Table 5 (alpha, beta): 2 pairs,
# cross-domain. Cells identical to Table 2's (ABM + RGR, alpha 0.7, beta inf) are copied.
PAIRS=(--pairs top_left-top_right bottom_left-bottom_right)
$PY -m adapter experiments table3 --pretrained $CROSS --data data/h1 data/h2 --out docs/results/table3 \
    "${SIZE[@]}" "${PAIRS[@]}" --reuse docs/results/table2/cells
$PY -m adapter experiments table5 --pretrained $CROSS --data data/h1 --out docs/results/table5 \
    "${SIZE[@]}" "${PAIRS[@]}" --reuse docs/results/table2/cells docs/results/table3/cells
$PY -m adapter experiments table3 --pretrained $IN --data data/h1 --out docs/results/table3 \
    "${SIZE[@]}" "${PAIRS[@]}" --reuse docs/results/table2/cells
# One longer in-domain cell: 2 epochs on all 1200 adapt pairs (74 steps)
$PY -m adapter experiments table2 --pretrained $IN --data data/h1 --out docs/results/table2_longer \
    --epochs 2 --pairs top_left-top_right
# Fig. 6 after adaptation: N = 10 / 100 / 1000 pairs for the initial R
$PY -m adapter experiments fig6 --pretrained $CROSS --data data/h1 --out docs/results/fig6_adapted \
    "${SIZE[@]}" "${PAIRS[@]}" --reuse docs/results/table2/cells
