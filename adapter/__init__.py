"""Offline side (torch): DetNet, data, single-view pre-training, S2DHand adaptation, export."""
