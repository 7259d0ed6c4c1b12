"""Online side (FastAPI + ONNX Runtime): must never import torch (tests/project/test_boundaries.py)."""
