"""Write assets/stb/boxes.json: the STB pair's hand boxes from its labels, so the torch-free
service, its tests and the README's curl call use the offline demo's crops exactly.

    PYTHONPATH=. python scripts/stb_boxes.py
"""

from __future__ import annotations

import json

from adapter.demo import stb_frame0
from adapter.paths import STB_DIR


def main() -> int:
    (box_left, box_right), _ = stb_frame0(STB_DIR)
    out = STB_DIR / "boxes.json"
    payload = {
        "note": ("hand boxes (x0, y0, x1, y1) px of frame 0, from STB's 3D labels projected with "
                 "camera_params.json and handpose.crop.square_box (margin 1.5): adapter.demo.stb_frame0, "
                 "written by scripts/stb_boxes.py"),
        "hand": "left",
        "BB_left_0.png": [float(v) for v in box_left],
        "BB_right_0.png": [float(v) for v in box_right],
    }
    out.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"wrote {out}: left {payload['BB_left_0.png']}, right {payload['BB_right_0.png']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
