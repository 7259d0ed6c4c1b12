"""Online side (FastAPI + ONNX Runtime): must never import torch (tests/test_boundaries.py)."""
