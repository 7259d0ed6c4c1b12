"""The registered camera layout (PUT /v1/layout): a name and, where known, the two cameras'
intrinsics, checked before the alarm and the jobs use them."""

from __future__ import annotations

from typing import Any

import numpy as np

from service.intake import NAME, IntakeError

# Focal lengths a camera has, px (and the bound of the matrix's other numbers).
K_FOCAL_PX = (1.0, 1e6)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def parse_layout(body: dict) -> dict:
    """PUT /v1/layout's body checked: {"name": str, "intrinsics": null | {"K1": 3x3, "K2": 3x3,
    "image_size1": [w, h], "image_size2": [w, h]}}."""
    name = body.get("name")
    if not isinstance(name, str) or not NAME.match(name):
        raise IntakeError("invalid_layout", "name: letters, digits, '.', '_', '-' (at most 128)", "name")
    intr = body.get("intrinsics")
    if intr is not None:
        if not isinstance(intr, dict):
            raise IntakeError("invalid_intrinsics", "intrinsics: an object {K1, K2, image_size1, image_size2}",
                              "intrinsics")
        out = {}
        for k in ("K1", "K2"):
            rows = intr.get(k)
            # JSON numbers only: numpy would take true or "1" as 1.0, which the schema refuses.
            if not (isinstance(rows, list)
                    and all(isinstance(r, list) and all(_is_number(x) for x in r) for r in rows)):
                raise IntakeError("invalid_intrinsics", f"intrinsics.{k}: a 3x3 list of numbers", f"intrinsics.{k}")
            m = np.asarray(rows, dtype=np.float64) if len({len(r) for r in rows}) == 1 else np.zeros((0,))
            # A pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], its numbers in a camera's
            # range: the layout alarm's epipolar check inverts it (det fx * fy) and stays finite.
            if (m.shape != (3, 3) or not np.isfinite(m).all() or m[1, 0] != 0 or not (m[2] == (0, 0, 1)).all()
                    or not (K_FOCAL_PX[0] <= m[0, 0] <= K_FOCAL_PX[1] and K_FOCAL_PX[0] <= m[1, 1] <= K_FOCAL_PX[1])
                    or np.abs(m[:2]).max() > K_FOCAL_PX[1]):
                raise IntakeError("invalid_intrinsics", f"intrinsics.{k}: a 3x3 pinhole matrix [[fx, s, cx], "
                                  f"[0, fy, cy], [0, 0, 1]] px, focal lengths {K_FOCAL_PX[0]:g} to {K_FOCAL_PX[1]:g}, "
                                  f"|s|, |cx|, |cy| at most {K_FOCAL_PX[1]:g}", f"intrinsics.{k}")
            out[k] = m.tolist()
        for k in ("image_size1", "image_size2"):
            v = intr.get(k)
            if v is not None:
                if not (isinstance(v, list) and len(v) == 2
                        and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)):
                    raise IntakeError("invalid_intrinsics", f"intrinsics.{k}: [width, height] px", f"intrinsics.{k}")
                out[k] = v
        intr = out
    return {"name": name, "intrinsics": intr}
