"""Format adapters: each turns an upload into a :class:`~pipeline.recording.Recording`.

``detect`` tries each adapter's cheap ``sniff`` in turn; an upload no adapter claims is
rejected with a reason that names the supported formats.

Reader versions: an upload is read once (its content hash makes a second ingestion a
duplicate), so a lake keeps what the reader of that day made of it. Each adapter says
which version of its reader it is (``READER_VERSION``, with a ``READER_CHANGES`` line per
version after the first); the manifest records it (``uploads.reader_version``, NULL for
uploads from before it was recorded: version 1), and :func:`stale_readers` names the
uploads that an older reader read, which the current one would read differently.
"""

from __future__ import annotations

from types import ModuleType
from typing import NamedTuple

from pipeline.errors import Rejected
from pipeline.formats import canonical, gnsslogger, kitti, phyphox, sensorlogger
from pipeline.formats.source import Upload

ADAPTERS: tuple[ModuleType, ...] = (canonical, sensorlogger, phyphox, kitti, gnsslogger)
SUPPORTED = (
    "canonical (DVSE Recorder folder or zip)",
    "GnssLogger .txt (v2, v3)",
    "Sensor Logger export (folder or zip)",
    "phyphox export (folder or zip)",
    "KITTI raw OXTS drive folder",
)


READER_VERSIONS: dict[str, int] = {a.NAME: a.READER_VERSION for a in ADAPTERS}


def _spec_names() -> frozenset[str]:
    """Every name the readers know (member files, columns, record types, metadata
    fields): the string literals of pipeline/formats/. A reason may quote these; whatever
    else it quotes came from an upload (pipeline.ingest.lake_reason)."""
    import ast
    from pathlib import Path

    names = set()
    for src in sorted(Path(__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(src.read_text())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                v = node.value.strip()
                if 0 < len(v) <= 60 and "\n" not in v and "{" not in v:
                    names.add(v)
    return frozenset(names)


SPEC_NAMES = _spec_names()


class StaleReader(NamedTuple):
    """Uploads of one format that an older version of its reader read."""

    source_format: str
    read_with: int
    current: int
    uploads: int
    changes: tuple[str, ...]  # what each version since has changed

    def message(self) -> str:
        return (
            f"{self.uploads} {self.source_format} upload(s) in the lake were read by reader "
            f"version {self.read_with}, this code reads version {self.current}: "
            + "; ".join(self.changes)
            + ". An upload is never read twice: rebuild the lake (a new workdir) to compare "
            "with figures made since (docs/lake.md)"
        )


def stale_readers(read: list[tuple[str, int | None, int]]) -> list[StaleReader]:
    """``(source_format, reader_version or None, uploads)`` rows of the lake's ingested
    uploads to those an older reader read (None: before versions were recorded, 1)."""
    modules = {a.NAME: a for a in ADAPTERS}
    counts: dict[tuple[str, int], int] = {}
    for fmt, version, n in read:
        if fmt in READER_VERSIONS:
            counts[fmt, version or 1] = counts.get((fmt, version or 1), 0) + n
    out = []
    for (fmt, version), n in sorted(counts.items()):
        current = READER_VERSIONS[fmt]
        if version >= current:
            continue
        changes = modules[fmt].READER_CHANGES
        out.append(
            StaleReader(
                fmt,
                version,
                current,
                n,
                tuple(f"{v}: {changes[v]}" for v in sorted(changes) if v > version),
            )
        )
    return out


def detect(up: Upload) -> ModuleType:
    for adapter in ADAPTERS:
        if adapter.sniff(up):
            return adapter
    raise Rejected(
        "unknown_format",
        f"{up.path.name}: not a supported upload format (supported: {'; '.join(SUPPORTED)})",
    )
