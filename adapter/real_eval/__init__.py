"""Real images, real cameras: the evaluation that bench.bench_real, the diagnostics and the
tests share. One seam for every set: what a set yields (`sets.RealSet`: per view its frames,
crops, affines and 3D reference; its pairs with their calibrated R) -> predictions of each
method on those crops (`predict`) -> rows and tables of the project's metric (`rows`).

- sets.py: `RealSet`, the seam a new real set plugs into beside the capture;
- capture.py: the real 4-camera capture of ../shared (adapter.data.real_pairs) as a RealSet,
  and MediaPipe's own predictions on it;
- hands.py, interhand.py, coco2d.py: the independent real sets carried in assets/real_eval
  (InterHand2.6M with 3D; FreiHAND, OneHand10K, CMU hands, COCO-WholeBody hands in 2D),
  registered with their roles in registry.py;
- predict.py: one checkpoint's predictions on a set's crops (cached);
- rows.py: per camera and per pair rows (Mono, Mono-M, Dual-M, R errors) and their means;
- models.py: the models scored (shipped, distilled, adapted under runs/real);
- side_sets.py: the real STB pair and the synthetic test splits, scored beside;
- report.py: the report's parts (adaptation records, means over pairs, carried rows, commands);
- page.py: docs/results/real_pairs.md from the report;
- registry.py: the one list of real evaluation sets (a loader each, role selection / report,
  what of it trained; `load(name)`), the one crop rule (`label_crops`, `hand_box`), that
  bench.bench_real_sets scores; scorer.py: every method on one set (Mono-M per
  view, Mono-M / Dual-M per pair, the served 2D's error, methods that missed some crops);
- mediapipe_side.py: MediaPipe Hands on a set's crops via mediapipe_runner.py, run by the side
  environment .venv-mediapipe (scripts/mediapipe-env), never imported here.

The reference of the capture is MediaPipe's own 2D triangulated: it flatters MediaPipe
(page.CAVEAT, printed beside every table).
"""
