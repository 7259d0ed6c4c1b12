"""Unpacking an uploaded archive (a bundle, a job's pairs) with one set of rules: nothing can
be written outside the destination folder and nothing is written before every entry passed.

Refused (ArchiveError, its code one of archive_invalid, archive_unsafe, archive_too_large):
not a readable archive, an entry that is absolute, has '..' or a backslash, is a link or a
device, appears twice, more than `max_members` entries, more than `max_bytes` unpacked
(counted as written, not as the headers claim).
"""

from __future__ import annotations

import re
import tarfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO

from service.domain import DomainError

CHUNK = 1 << 20


class ArchiveError(DomainError):
    """A refused archive: machine-readable `code`, one-line `message`, the request `field`
    it came in (None for a body that is the archive itself)."""


@dataclass(frozen=True)
class _Entry:
    name: str
    kind: str  # "file", "dir", "link" or "other"
    open: Callable[[], IO[bytes]]


def _tar_entries(tar: tarfile.TarFile, max_members: int, noun: str, field: str | None) -> list[_Entry]:
    entries = []
    for member in tar:
        if len(entries) >= max_members:
            raise ArchiveError("archive_invalid", f"{noun} has more than {max_members} entries", field)
        kind = ("link" if member.issym() or member.islnk() else "dir" if member.isdir()
                else "file" if member.isfile() else "other")
        entries.append(_Entry(member.name, kind, lambda m=member: tar.extractfile(m)))
    return entries


def _zip_entries(z: zipfile.ZipFile, max_members: int, noun: str, field: str | None) -> list[_Entry]:
    infos = z.infolist()
    if len(infos) > max_members:
        raise ArchiveError("archive_invalid", f"{noun} has more than {max_members} entries", field)
    return [_Entry(i.filename, "link" if (i.external_attr >> 16) & 0o170000 == 0o120000 else "dir" if i.is_dir()
                   else "file", lambda i=i: z.open(i)) for i in infos]


def _safe_path(name: str, field: str | None) -> PurePosixPath:
    """An entry's name as a relative path inside its folder ('' and '.' parts dropped)."""
    if name.startswith(("/", "\\")) or PurePosixPath(name).is_absolute() or re.match(r"^[A-Za-z]:", name):
        raise ArchiveError("archive_unsafe", f"archive entry {name!r} is an absolute path", field)
    if ".." in PurePosixPath(name).parts or "\\" in name:
        raise ArchiveError("archive_unsafe", f"archive entry {name!r} leaves its folder ('..')", field)
    return PurePosixPath(*[p for p in PurePosixPath(name).parts if p not in ("", ".")])


def extract_archive(archive: Path, dest: Path, max_bytes: int, max_members: int, *, zip_ok: bool = False,
                    strip_top: bool = False, noun: str = "archive", field: str | None = None) -> None:
    """Unpack `archive` into the empty folder `dest`: a .tar.gz, or with `zip_ok` a .tar of any
    compression or a .zip. `strip_top`: one top-level folder holding everything (as GET
    /v1/bundles/{id}/archive makes) is stripped. `noun` and `field` name the archive in the
    refusals ("pairs archive", "pairs")."""
    formats = ".tar or .zip" if zip_ok else "gzip-compressed tar"
    unreadable = f"{field}: not a readable {formats} archive" if field else f"upload is not a {formats} archive"
    try:
        if zip_ok and zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                _unpack(_zip_entries(z, max_members, noun, field), dest, max_bytes, strip_top, noun, field)
            return
        with tarfile.open(archive, mode="r:*" if zip_ok else "r:gz") as tar:
            _unpack(_tar_entries(tar, max_members, noun, field), dest, max_bytes, strip_top, noun, field)
    except ArchiveError:
        raise
    except (tarfile.TarError, zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise ArchiveError("archive_invalid", f"{unreadable} ({exc})", field) from exc


def _unpack(entries: list[_Entry], dest: Path, max_bytes: int, strip_top: bool, noun: str,
            field: str | None) -> None:
    paths: list[tuple[_Entry, PurePosixPath]] = []
    for entry in entries:  # every entry checked before anything is written
        path = _safe_path(entry.name, field)
        if entry.kind == "link":
            raise ArchiveError("archive_unsafe", f"archive entry {entry.name!r} is a link", field)
        if entry.kind == "other":
            raise ArchiveError("archive_unsafe", f"archive entry {entry.name!r} is not a file or folder", field)
        if path.parts:
            paths.append((entry, path))
    tops = {p.parts[0] for _, p in paths}
    strip = strip_top and len(tops) == 1 and not any(len(p.parts) == 1 and e.kind == "file" for e, p in paths)
    written, seen, root = 0, set(), dest.resolve()
    for entry, path in paths:
        rel = PurePosixPath(*path.parts[1:]) if strip else path
        if not rel.parts:
            continue
        target = dest.joinpath(*rel.parts)
        if root not in target.resolve().parents:
            raise ArchiveError("archive_unsafe", f"archive entry {entry.name!r} leaves its folder", field)
        if entry.kind == "dir":
            target.mkdir(parents=True, exist_ok=True)
            continue
        if rel in seen:
            raise ArchiveError("archive_invalid", f"archive entry {entry.name!r} appears twice", field)
        seen.add(rel)
        target.parent.mkdir(parents=True, exist_ok=True)
        with entry.open() as src, open(target, "wb") as out:
            while chunk := src.read(CHUNK):
                written += len(chunk)
                if written > max_bytes:
                    raise ArchiveError("archive_too_large", f"{noun} unpacks to more than {max_bytes} bytes", field)
                out.write(chunk)
