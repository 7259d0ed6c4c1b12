"""The recently answered request pairs, kept (S2DHAND_KEEP_RECENT) so a re-adaptation job can
start from them (source=recent): crops as PNG with their crop transforms, a folder of pairs
in the adapter's format."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np

from handpose.bundle import write_json_atomic


class RecentPairs:
    """The last N answered request pairs as crops (PNG) with their crop transforms (full image
    -> crop px), a folder of pairs in the adapter's format: view1/, view2/, crops.json.
    Bounded by count and bytes; the oldest go first. One writer (the observer thread)."""

    def __init__(self, folder: Path, keep: int, max_bytes: int):
        self.folder, self.keep, self.max_bytes = Path(folder), keep, max_bytes
        (self.folder / "view1").mkdir(parents=True, exist_ok=True)
        (self.folder / "view2").mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        path = self.folder / "crops.json"
        self._crops: dict[str, dict] = json.loads(path.read_text()) if path.is_file() else {}
        self._seq = max((int(n) for n in self._crops), default=0)

    def add(self, crop1: np.ndarray, crop2: np.ndarray, affine1: np.ndarray, affine2: np.ndarray) -> None:
        """One pair: crops (S, S, 3) uint8 RGB, affines (2, 3) full -> crop px."""
        import cv2

        with self._lock:
            self._seq += 1
            name = f"{self._seq:09d}"
            for v, crop in (("view1", crop1), ("view2", crop2)):
                cv2.imwrite(str(self.folder / v / f"{name}.png"),
                            cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2BGR))
            self._crops[name] = {"view1": np.asarray(affine1).tolist(), "view2": np.asarray(affine2).tolist()}
            self._trim()
            write_json_atomic(self.folder / "crops.json", self._crops)

    def _trim(self) -> None:
        names = sorted(self._crops)
        sizes = {n: sum((self.folder / v / f"{n}.png").stat().st_size for v in ("view1", "view2")
                        if (self.folder / v / f"{n}.png").exists()) for n in names}
        total = sum(sizes.values())
        while names and (len(names) > self.keep or total > self.max_bytes):
            n = names.pop(0)
            total -= sizes[n]
            for v in ("view1", "view2"):
                (self.folder / v / f"{n}.png").unlink(missing_ok=True)
            del self._crops[n]

    def __len__(self) -> int:
        return len(self._crops)

    def snapshot(self, dest: Path) -> None:
        """Copy the kept pairs (as they are now) into `dest`, a folder of pairs."""
        with self._lock:
            for v in ("view1", "view2"):
                (dest / v).mkdir(parents=True, exist_ok=True)
                for n in self._crops:
                    shutil.copyfile(self.folder / v / f"{n}.png", dest / v / f"{n}.png")
            write_json_atomic(dest / "crops.json", self._crops)
