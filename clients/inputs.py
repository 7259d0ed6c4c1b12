"""Local input, checked before anything is sent: files read with the client's own errors
(LocalFileNotFound, LocalFileUnreadable naming what the file was meant to be), boxes of 4
numbers, folders of pairs (view1/ and view2/) and their .tar.gz for an adaptation."""

from __future__ import annotations

import io
import os
import tarfile
from collections.abc import Sequence
from pathlib import Path

from clients.errors import InvalidArgument, LocalFileNotFound, LocalFileUnreadable, NotAFolderOfPairs

ImageLike = str | os.PathLike | bytes
Box = Sequence[float] | None


def read_file(path: str | os.PathLike, what: str = "file") -> bytes:
    """The bytes of a local file; LocalFileNotFound / LocalFileUnreadable naming it and `what`
    it was meant to be (the client's errors, not the built-in ones)."""
    p = Path(path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise LocalFileNotFound(f"{p}: no such {what}", str(p)) from None
    except IsADirectoryError:
        raise LocalFileUnreadable(f"{p}: is a folder, not a {what}", str(p)) from None
    except OSError as exc:
        raise LocalFileUnreadable(f"{p}: cannot read this {what} ({exc.strerror or exc})", str(p)) from None


def read_data(data: ImageLike, what: str = "image file") -> bytes:
    """Bytes as given, or a local file's (read_file's errors naming `what` it was meant to be)."""
    return bytes(data) if isinstance(data, (bytes, bytearray)) else read_file(data, what)


def box_values(box: Sequence[float]) -> list[float]:
    """A box (x0, y0, x1, y1) px as 4 floats; InvalidArgument for anything else."""
    try:
        values = [float(v) for v in box]
    except (TypeError, ValueError):
        raise InvalidArgument(f"a box is 4 numbers (x0, y0, x1, y1) px, got {box!r}") from None
    if len(values) != 4:
        raise InvalidArgument(f"a box is 4 numbers (x0, y0, x1, y1) px, got {len(values)}")
    return values


def check_pairs_folder(folder: str | os.PathLike) -> Path:
    """`folder` when it is a folder of pairs: view1/ and view2/ beside each other, holding images
    (PNG, JPEG) of the same name in both (view1/0001.png with view2/0001.png; how many pair up,
    the service counts: too_few_pairs). LocalFileNotFound when nothing is there,
    NotAFolderOfPairs when it is a file or view1/ or view2/ is missing."""
    folder = Path(folder)
    if not folder.exists():
        raise LocalFileNotFound(f"{folder}: no such folder of pairs", str(folder))
    if not folder.is_dir():
        raise NotAFolderOfPairs(f"{folder}: not a folder (a folder of pairs holds view1/ and view2/)", str(folder))
    missing = [v for v in ("view1", "view2") if not (folder / v).is_dir()]
    if missing:
        raise NotAFolderOfPairs(f"{folder}: no {' or '.join(m + '/' for m in missing)}; a folder of pairs holds "
                                "view1/ and view2/, images of the same name in both (view1/0001.png, view2/0001.png)",
                                str(folder))
    return folder


def pack_pairs(folder: str | os.PathLike) -> bytes:
    """A folder of pairs (view1/, view2/, optional crops.json) as .tar.gz bytes, members under
    'pairs/'. The folder is checked first (check_pairs_folder: NotAFolderOfPairs naming it)."""
    folder = Path(folder)
    check_pairs_folder(folder)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                tar.add(p, f"pairs/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


def pairs_archive(pairs: str | os.PathLike | bytes) -> bytes:
    """The archive of pairs to upload: bytes as given, a folder of pairs packed (pack_pairs), or
    an archive file's bytes (.tar / .tar.gz / .zip); LocalFileNotFound when nothing is there."""
    if isinstance(pairs, (bytes, bytearray)):
        return bytes(pairs)
    if Path(pairs).is_dir():
        return pack_pairs(pairs)
    if not Path(pairs).exists():
        raise LocalFileNotFound(f"{pairs}: no such folder or archive of pairs (a folder holds view1/ and "
                                "view2/, images of the same name in both; or a .tar / .tar.gz / .zip of one)",
                                str(pairs))
    return read_file(pairs, "archive of pairs")
