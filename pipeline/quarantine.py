"""The quarantine: a rejected upload's original bytes and its reason, kept as they came.

On a local disk (the embedded default, ``<workdir>/quarantine``) an upload is kept as a
folder, filled under a hidden name and renamed whole::

    quarantine/<upload_hash>/original/<upload name>[, .upload.json, .truth.parquet]
    quarantine/<upload_hash>/reason.json     code, message, detected format

On object storage (``s3://...``), which has no links, no empty folders and only UTF-8
keys, the same folder is kept as one tar archive (links as links, names as bytes)::

    <quarantine>/<upload_hash>/original.tar
    <quarantine>/<upload_hash>/reason.json   written last: the upload is kept once it exists

Either way, an upload already kept is not copied again.
"""

from __future__ import annotations

import json
import tarfile
import tempfile
from pathlib import Path

from pipeline import atomic
from pipeline.files import copy_as_is, file_kind
from pipeline.formats.source import side_file
from pipeline.storage import Store

REASON = "reason.json"
ARCHIVE = "original.tar"


def _fill(folder: Path, path: Path, h: str, code: str, reason: str, fmt: str | None) -> None:
    originals = folder / "original"
    originals.mkdir()
    not_copied = []
    for p in [path, side_file(path, ".upload.json"), side_file(path, ".truth.parquet")]:
        if file_kind(p) != "missing":
            left = copy_as_is(p, originals / p.name)
            not_copied += [f"{p.name}/{x}" if x != "." else p.name for x in left]
    (folder / REASON).write_text(
        json.dumps(
            {
                "upload_hash": h,
                "reason_code": code,
                "reason": reason,
                "format": fmt,
                "original": path.name,
                "not_copied": not_copied,  # FIFOs, sockets, devices: no bytes
            },
            indent=2,
        )
        + "\n"
    )


def keep(store: Store, path: Path, h: str, code: str, reason: str, fmt: str | None) -> None:
    """Keep the upload at ``path`` (and its side files) under ``store/<h>/``."""
    local = store.local_path
    if local is not None:
        target = local / h
        if not target.exists():
            with atomic.directory(target) as tmp:
                _fill(tmp, path, h, code, reason, fmt)
        return
    if store.exists(f"{h}/{REASON}"):
        return
    with tempfile.TemporaryDirectory(prefix="dvse-quarantine-") as d:
        folder = Path(d) / h
        folder.mkdir()
        _fill(folder, path, h, code, reason, fmt)
        archive = Path(d) / ARCHIVE
        with tarfile.open(archive, "w", format=tarfile.PAX_FORMAT) as tar:
            tar.add(folder / "original", arcname="original", recursive=True)
        store.put_file(f"{h}/{ARCHIVE}", archive)
        store.put_file(f"{h}/{REASON}", folder / REASON)


def sweep(store: Store) -> int:
    """Remove the temporaries a killed writer left in a local quarantine."""
    local = store.local_path
    return atomic.sweep(local) if local is not None else 0


def kept(store: Store) -> list[str]:
    """The uploads the quarantine keeps (their hashes): folders with a reason."""
    import pyarrow.fs as pafs

    local = store.local_path
    if local is not None:
        if not local.is_dir():
            return []
        return sorted(
            p.name
            for p in local.iterdir()
            if not p.name.startswith(".") and (p / REASON).is_file()  # not a temporary
        )
    fs, base = store.filesystem()
    infos = fs.get_file_info(pafs.FileSelector(base, recursive=True, allow_not_found=True))
    return sorted(
        i.path[len(base) + 1 :].split("/")[0]
        for i in infos
        if i.type == pafs.FileType.File and i.path.endswith(f"/{REASON}")
    )


def reason(store: Store, h: str) -> dict:
    """What :func:`keep` recorded of the upload ``h``: its reason code, reason, format and
    name."""
    return json.loads(store.read_bytes(f"{h}/{REASON}"))


def restore(store: Store, h: str, into: Path) -> Path:
    """Copy the upload ``h``'s original bytes (and side files) as they came into the
    folder ``into``; returns the upload's path there."""
    name = reason(store, h)["original"]
    local = store.local_path
    if local is not None:
        for p in sorted((local / h / "original").iterdir()):
            copy_as_is(p, into / p.name)
        return into / name
    fs, base = store.filesystem()
    with tempfile.TemporaryDirectory(prefix="dvse-quarantine-") as d:
        archive = Path(d) / ARCHIVE
        with fs.open_input_stream(f"{base}/{h}/{ARCHIVE}") as src, open(archive, "wb") as dst:
            while chunk := src.read(8 << 20):
                dst.write(chunk)
        with tarfile.open(archive) as tar:
            tar.extractall(into, filter="tar")  # links as links; no path out of `into`
    for p in sorted((into / "original").iterdir()):
        p.rename(into / p.name)
    (into / "original").rmdir()
    return into / name


def rewrite_reason(store: Store, h: str, code: str, why: str, fmt: str | None) -> None:
    """Record a new reason for an upload kept already (a retry that failed again)."""
    record = {**reason(store, h), "reason_code": code, "reason": why, "format": fmt}
    store.write_bytes(f"{h}/{REASON}", (json.dumps(record, indent=2) + "\n").encode())


def discard(store: Store, h: str) -> None:
    """Delete what the quarantine keeps of the upload ``h`` (it landed, or was removed)."""
    local = store.local_path
    if local is not None:
        atomic.remove_tree(local / h)
        return
    store.delete(f"{h}/{REASON}")  # first: without it the upload is no longer kept
    store.delete(f"{h}/{ARCHIVE}")
