"""Shared, numpy-only hand geometry: skeleton, rotations, fusion, metrics, crops.

Used alike by the offline adapter (torch), the online service (no torch) and the tests.
Conventions (DESIGN.md): 21 joints, wrist = 0, reference bone 0 -> 9; joints are row
vectors of shape (..., 21, 3) in millimetres, camera axes x right, y down, z forward;
a relative rotation R maps view-1 coordinates to view-2 (x2 = R @ x1, rows: J2 = J1 @ R.T).
"""
