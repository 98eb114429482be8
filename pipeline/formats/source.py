"""Reading an upload safely: a file, a folder, or a zip (without trusting the zip)."""

from __future__ import annotations

import hashlib
import io
import json
import os
import stat
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

import pyarrow as pa

from pipeline.errors import Rejected
from pipeline.files import file_kind, hash_file

MAX_UPLOAD_BYTES = 4 << 30  # 4 GiB uncompressed in all
MAX_MEMBER_BYTES = 2 << 30  # one file (a plain upload, a folder's or a zip's member)
MAX_WHOLE_BYTES = 16 << 20  # files read whole (metadata, one KITTI record); tables stream
MAX_ZIP_RATIO = 200  # compression ratio beyond which a large member is a zip bomb
MAX_MEMBERS = 10_000
SIDE_SUFFIXES = (".upload.json", ".truth.parquet")


def stem(path: Path) -> str:
    """The upload's name without ``.zip``: what its side files are named after."""
    return path.name[:-4] if path.name.lower().endswith(".zip") else path.name


def side_file(path: Path, suffix: str) -> Path:
    return path.parent / f"{stem(path)}{suffix}"


def read_envelope(path: Path) -> dict:
    """The uploader's envelope beside ``path`` (``{}`` when there is none)."""
    env = side_file(path, ".upload.json")
    if not env.is_file():
        return {}
    if env.stat().st_size > MAX_WHOLE_BYTES:
        raise Rejected(
            "too_large", f"{env.name}: over {MAX_WHOLE_BYTES} bytes (expected a small envelope)"
        )
    try:
        data = json.loads(env.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise Rejected("parse_error", f"{env.name}: envelope is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise Rejected(
            "parse_error", f"{env.name}: the envelope is {json_type(data)}, expected an object"
        )
    for key, kind in ENVELOPE_FIELDS.items():
        value = data.get(key)
        if value is not None and not (isinstance(value, kind) and not isinstance(value, bool)):
            expected = "a string" if kind is str else "an integer"
            raise Rejected(
                "parse_error",
                f"{env.name}: field {key} is {json_type(value)}, expected {expected} or null",
            )
    return data


# docs/upload-format.md, "Envelope": the fields and their JSON types
ENVELOPE_FIELDS = {
    "envelope_version": int,
    "upload": str,
    "driver_id": str,
    "driver_email": str,
    "device_id": str,
    "submitted_utc_ms": int,
    "uploader": str,
}


def json_type(value) -> str:
    """How a JSON value is named in a reason: "an object", "a string", ..."""
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean"}.get(
        type(value), "a number" if isinstance(value, int | float) else "null"
    )


def is_side_file(path: Path) -> bool:
    return path.name.endswith(SIDE_SUFFIXES)


def _members(path: Path) -> list[str]:
    """A folder upload's regular files, by relative POSIX name; a name that is not UTF-8,
    a link (never followed) or a member that is no regular file rejects it."""
    names = []
    for root, dirs, files in os.walk(path, followlinks=False):
        for entry in [*dirs, *files]:
            p = Path(root) / entry
            rel = p.relative_to(path).as_posix()
            try:
                rel.encode()
            except UnicodeEncodeError:
                raise Rejected(
                    "bad_member_name",
                    f"{path.name}: a member's name is not UTF-8 ({rel!a}); "
                    "expected UTF-8 file names",
                ) from None
            kind = file_kind(p)
            if kind == "file":
                names.append(rel)
            elif kind == "symlink":
                raise Rejected(
                    "symlink_member",
                    f"{path.name}: member {rel!r} is a symbolic link (links are never "
                    "followed; expected regular files)",
                )
            elif kind != "dir":
                raise Rejected(
                    "special_file",
                    f"{path.name}: member {rel!r} is a {kind} (expected regular files)",
                )
    return sorted(names)


@dataclass
class Upload:
    """The files of one upload, by relative POSIX name, read on demand."""

    path: Path
    kind: str  # file | dir | zip
    _names: list[str]
    _zip: zipfile.ZipFile | None = None
    _prefix: str = ""

    @classmethod
    def open(cls, path: Path) -> Upload:
        """The upload at ``path``; never follows a link (a link is no upload) and never
        opens anything but regular files (a FIFO would block the reader)."""
        kind = file_kind(path)
        try:
            path.name.encode()
        except UnicodeEncodeError:
            raise Rejected(
                "bad_upload_name",
                f"{path.name!a}: the upload's name is not UTF-8 (expected UTF-8 file names)",
            ) from None
        if kind == "symlink":
            raise Rejected("symlink", f"{path.name}: a symbolic link (links are never followed)")
        if kind == "dir":
            return cls(path, "dir", _members(path))
        if kind == "missing":
            raise Rejected("not_found", f"{path.name}: no such file or folder")
        if kind != "file":
            raise Rejected("special_file", f"{path.name}: a {kind}, not a file or folder")
        if path.stat().st_size == 0:
            raise Rejected("empty", f"{path.name}: the upload is empty (0 bytes)")
        if zipfile.is_zipfile(path):
            return cls._open_zip(path)
        with open(path, "rb") as fh:
            magic = fh.read(4)
        if magic == b"PK\x03\x04":  # a zip's first entry, and no directory at its end
            raise Rejected(
                "truncated_archive",
                f"{path.name}: a zip archive without its central directory (cut short while "
                "copied or sent?); expected a whole zip",
            )
        return cls(path, "file", [path.name])

    @classmethod
    def _open_zip(cls, path: Path) -> Upload:
        try:
            zf = zipfile.ZipFile(path)
            infos = zf.infolist()
        except (zipfile.BadZipFile, OSError) as exc:
            raise Rejected("corrupt_archive", f"{path.name}: not a readable zip ({exc})") from None
        if len(infos) > MAX_MEMBERS:
            raise Rejected(
                "unsafe_archive",
                f"{path.name}: {len(infos)} entries (at most {MAX_MEMBERS} expected)",
            )
        total = 0
        names: list[str] = []
        seen: set[str] = set()
        for info in infos:
            p = PurePosixPath(info.filename)
            if (
                info.filename.startswith(("/", "\\"))
                or ".." in p.parts
                or "\\" in info.filename
                or (len(info.filename) > 1 and info.filename[1] == ":")
            ):
                raise Rejected(
                    "unsafe_archive",
                    f"{path.name}: entry {info.filename!r} points "
                    "outside the archive (expected relative paths)",
                )
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise Rejected(
                    "symlink_member",
                    f"{path.name}: entry {info.filename!r} is a "
                    "symbolic link (expected plain files)",
                )
            if info.is_dir():
                continue
            total += info.file_size
            ratio = info.file_size / max(info.compress_size, 1)
            if info.file_size > MAX_MEMBER_BYTES or (
                ratio > MAX_ZIP_RATIO and info.file_size > 50 << 20
            ):
                raise Rejected(
                    "zip_bomb",
                    f"{path.name}: entry {info.filename!r} expands to "
                    f"{info.file_size} bytes (ratio {ratio:.0f}:1; expected at most "
                    f"{MAX_ZIP_RATIO}:1 for members over 50 MiB)",
                )
            if info.filename in seen:
                raise Rejected(
                    "duplicate_member",
                    f"{path.name}: entry {info.filename!r} appears twice (expected one entry "
                    "per name: which copy is the recording?)",
                )
            seen.add(info.filename)
            names.append(info.filename)
        if total > MAX_UPLOAD_BYTES:
            raise Rejected(
                "zip_bomb",
                f"{path.name}: expands to {total} bytes (at most {MAX_UPLOAD_BYTES} expected)",
            )
        if not names:
            raise Rejected("empty", f"{path.name}: the archive holds no files")
        # A zip of one folder (as share sheets make): strip that folder.
        tops = {n.split("/", 1)[0] for n in names}
        prefix = ""
        if len(tops) == 1 and all("/" in n for n in names):
            prefix = tops.pop() + "/"
        return cls(path, "zip", sorted(n[len(prefix) :] for n in names), zf, prefix)

    def refuse_oversize(self) -> None:
        """``too_large`` for a plain file or a folder's file over ``MAX_MEMBER_BYTES``, or
        a folder over ``MAX_UPLOAD_BYTES`` in all (a zip's declared sizes are judged when
        it is opened). Separate from :meth:`open`, so an oversize folder is still known
        as one upload, not taken for an inbox of its files."""
        if self.kind != "zip":
            _refuse_large(self.path.name, {n: self.size(n) for n in self._names})

    def names(self) -> list[str]:
        return list(self._names)

    def basenames(self) -> dict[str, str]:
        """Files at the upload's top level (a zipped folder's top level is its content)."""
        return {n: n for n in self._names if "/" not in n}

    def size(self, name: str) -> int:
        """The member's size in bytes (a zip's declared, uncompressed size)."""
        if self.kind == "zip":
            assert self._zip is not None
            return self._zip.getinfo(self._prefix + name).file_size
        return (self.path if self.kind == "file" else self.path / name).lstat().st_size

    def stream(self, name: str, native: bool = False) -> BinaryIO:
        """The member's bytes as a binary stream, read on demand (memory stays flat
        however large the member): tables are parsed from this, batch by batch.
        ``native``: a file's stream is Arrow's own (its reader then never takes the GIL)."""
        if self.kind != "zip":
            path = self.path if self.kind == "file" else self.path / name
            return pa.input_stream(str(path)) if native else open(path, "rb")
        assert self._zip is not None
        info = self._zip.getinfo(self._prefix + name)
        try:
            return io.BufferedReader(_Member(self._zip.open(info), name), 1 << 20)
        except (zipfile.BadZipFile, OSError, NotImplementedError) as exc:
            raise Rejected("corrupt_archive", f"{name}: cannot be extracted ({exc})") from None

    def head(self, name: str, n: int = 1 << 16) -> bytes:
        """The member's first ``n`` bytes."""
        with self.stream(name) as fh:
            return fh.read(n)

    def tail(self, name: str, n: int = 1 << 16) -> bytes:
        """The last ``n`` bytes of a plain file or a folder's member (a zip member would
        have to be inflated whole: not offered)."""
        assert self.kind != "zip"
        with self.stream(name) as fh:
            fh.seek(max(0, self.size(name) - n))
            return fh.read(n)

    def read(self, name: str, max_bytes: int | None = None) -> bytes:
        """A small member whole (metadata, a record); larger ones (over
        ``MAX_WHOLE_BYTES`` unless said) are ``too_large``."""
        max_bytes = MAX_WHOLE_BYTES if max_bytes is None else max_bytes
        size = self.size(name)
        if size > max_bytes:
            raise Rejected(
                "too_large",
                f"{name}: {size} bytes (at most {max_bytes} expected for this file)",
            )
        with self.stream(name) as fh:
            data = fh.read(max_bytes + 1)
        if len(data) > max_bytes:  # grew since it was listed, or a zip lying about size
            raise Rejected("too_large", f"{name}: more than {max_bytes} bytes")
        return data

    def content_hash(self) -> str:
        """SHA-256 of the upload's bytes (for a folder: of its sorted names and contents)."""
        h = hashlib.sha256()
        if self.kind in ("file", "zip"):
            hash_file(h, self.path)
            return h.hexdigest()
        if not self._names:  # empty folders differ by name, not by (no) content
            h.update(b"empty folder\0" + os.fsencode(self.path.name))
        for name in self._names:
            h.update(name.encode() + b"\0")
            hash_file(h, self.path / name)
            h.update(b"\0")
        return h.hexdigest()

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()


def _refuse_large(upload: str, sizes: dict[str, int]) -> None:
    """``too_large`` for sizes beyond the caps: one file over ``MAX_MEMBER_BYTES``, all
    over ``MAX_UPLOAD_BYTES``."""
    for name, size in sizes.items():
        if size > MAX_MEMBER_BYTES:
            raise Rejected(
                "too_large",
                f"{upload}: {name!r} is {size} bytes (at most {MAX_MEMBER_BYTES} expected "
                "per file)",
            )
    total = sum(sizes.values())
    if total > MAX_UPLOAD_BYTES:
        raise Rejected(
            "too_large", f"{upload}: {total} bytes in all (at most {MAX_UPLOAD_BYTES} expected)"
        )


class _Member(io.RawIOBase):
    """A zip member being inflated: never more bytes than its declared size (zipfile stops
    there and checks the CRC), and a damaged archive is ``corrupt_archive``, not a crash
    half-way through a parser."""

    def __init__(self, fh, name: str) -> None:
        self._fh = fh
        self._name = name

    def readable(self) -> bool:
        return True

    def readinto(self, buf) -> int:
        try:
            data = self._fh.read(len(buf))
        except (zipfile.BadZipFile, EOFError, OSError, zlib.error) as exc:
            raise Rejected(
                "corrupt_archive", f"{self._name}: cannot be extracted ({exc})"
            ) from None
        buf[: len(data)] = data
        return len(data)

    def close(self) -> None:
        self._fh.close()
        super().close()
