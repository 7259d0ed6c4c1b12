"""Diagnostics, not product paths: one question each about the method or a model, answered
with the adapter's own functions (thin callers; nothing of the adapter is replaced). Each runs
from the repository root as `.venv/bin/python -m diagnostics.NAME [options]` (its docstring
says what it measures and how to start it) and writes what it finds under docs/results/
(the words, tables and pictures; docs/results/README.md reads them).

crop_ray, ray_curves: the crop's ray frame; readout: DetNet's read-outs and the view fusions;
levers, levers_gray_check, location_overfit: why DetNet's 3D lags; in_domain_cell,
label_quality_by_confidence, view_error_correlation: in-domain adaptation and its labels.
"""
