"""A job's pairs taken in (torch-free): from an uploaded archive, the recently kept request
pairs, or a data set under the data folder, into the job's pairs folder (view1/ view2/
[crops.json]) and counted. IntakeError is the refusal of a job or layout request: a code,
a one-line message and the request field it is about (service/errors.py gives the status).
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from service.archives import extract_archive
from service.domain import DomainError
from service.recent import RecentPairs

_IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp"}
# A layout's or a data set's name: the first character is no '.', so no name is '.', '..' or hidden.
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class IntakeError(DomainError):
    """A refused job or layout request: machine-readable code, one-line message, field."""


def unpack_pairs(archive: Path, dest: Path, max_bytes: int, max_members: int) -> None:
    """Unpack a .tar (any compression) or .zip of pairs into the empty folder `dest` under
    service.archives' rules (ArchiveError, field "pairs", when refused)."""
    extract_archive(archive, dest, max_bytes, max_members, zip_ok=True, noun="pairs archive", field="pairs")


def find_pairs_root(folder: Path) -> Path:
    """The folder holding view1/ and view2/: `folder` itself or its single subfolder."""
    if (folder / "view1").is_dir() and (folder / "view2").is_dir():
        return folder
    subs = [p for p in folder.iterdir() if p.is_dir()]
    if len(subs) == 1 and (subs[0] / "view1").is_dir() and (subs[0] / "view2").is_dir():
        return subs[0]
    raise IntakeError("pairs_layout", "pairs need view1/ and view2/ folders of images with matching names", "pairs")


@dataclass(frozen=True)
class PairCount:
    usable: int
    unpaired: int
    undecodable: int


def count_pairs(root: Path) -> PairCount:
    """Pairs by matching file stem in view1/ and view2/, each image decoded once (OpenCV):
    usable, unpaired (a name in one view only), undecodable (either view unreadable)."""
    import cv2

    def images(d: Path) -> dict[str, Path]:
        return {p.stem: p for p in d.iterdir() if p.is_file() and p.suffix.lower() in _IMAGE_EXT}

    v1, v2 = images(root / "view1"), images(root / "view2")
    both = sorted(set(v1) & set(v2))
    bad = sum(1 for n in both if any(cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is None for p in (v1[n], v2[n])))
    return PairCount(len(both) - bad, len(set(v1) ^ set(v2)), bad)


def take_pairs(source: dict, archive: Path | None, job_dir: Path, data_dir: Path, recent: RecentPairs | None,
               max_bytes: int, max_members: int) -> Path:
    """The job's pairs folder `job_dir`/pairs filled from `source`: {"kind": "upload"} with
    `archive`, {"kind": "recent"} or {"kind": "dataset", "name": NAME} (a folder under
    `data_dir`/datasets). IntakeError or ArchiveError when refused."""
    pairs = job_dir / "pairs"
    kind = source.get("kind")
    if kind == "upload":
        if archive is None:
            raise IntakeError("field_missing", "pairs: the archive of pairs is missing", "pairs")
        unpacked = job_dir / "unpacked"
        unpacked.mkdir()
        unpack_pairs(archive, unpacked, max_bytes, max_members)
        os.rename(find_pairs_root(unpacked), pairs)
        shutil.rmtree(unpacked, ignore_errors=True)
    elif kind == "recent":
        if recent is None or not len(recent):
            raise IntakeError("no_recent_pairs", "no request pairs are kept (set S2DHAND_KEEP_RECENT)", "source")
        recent.snapshot(pairs)
    elif kind == "dataset":
        name = source.get("name")
        base = (data_dir / "datasets").resolve()
        if not isinstance(name, str) or not name or "\x00" in name:
            raise IntakeError("invalid_dataset", "name: a folder under the data folder's datasets/", "name")
        target = (base / name).resolve()
        if base not in target.parents:
            raise IntakeError("path_outside_data", f"dataset {name!r} would leave {base}", "name")
        if not target.is_dir():
            raise IntakeError("dataset_not_found", f"no dataset {name!r} under datasets/", "name")
        shutil.copytree(find_pairs_root(target), pairs)
    else:
        raise IntakeError("invalid_source", "source: 'recent', 'dataset' (with name) or an uploaded archive", "source")
    return pairs
