"""Atomic writes: write beside the target under a hidden temporary name, then rename.

A reader (or a crash) sees either nothing or the complete file or folder.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path


def _tmp_sibling(target: Path) -> Path:
    # hidden and without the target's suffix: no glob such as *.parquet ever matches it
    return target.with_name(f".tmp-{uuid.uuid4().hex[:12]}-{target.name}.partial")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system syncs a folder
        _fsync(path)


def _fsync_tree(root: Path) -> None:
    """Every regular file under ``root``, then every folder, to disk (links not followed)."""
    for folder, _, files in os.walk(root, followlinks=False):
        for f in files:
            p = Path(folder, f)
            if p.is_file() and not p.is_symlink():
                with contextlib.suppress(PermissionError):  # a copy kept as unreadable
                    _fsync(p)
        _fsync_dir(Path(folder))


def write_bytes(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically (replacing an existing file)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(target)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(target.parent)


@contextlib.contextmanager
def file(target: Path) -> Iterator[Path]:
    """Yield a temporary path to write; it becomes ``target`` when the block succeeds."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(target)
    try:
        yield tmp
        _fsync(tmp)  # a power loss after the rename must not leave it empty
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(target.parent)


def sweep(root: Path, older_than_s: float = 600.0) -> int:
    """Remove the temporaries (files and folders) that killed writers left under ``root``
    more than ``older_than_s`` ago; returns how many."""
    n = 0
    now = time.time()
    if not root.exists():
        return 0
    for p in root.rglob(".tmp-*"):
        with contextlib.suppress(OSError):
            if now - p.lstat().st_mtime > older_than_s:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
                n += 1
    return n


def remove_tree(target: Path) -> None:
    """Remove a folder at once: renamed to a hidden temporary first (what ``sweep``
    collects, should a crash stop the deletion), so no half-deleted ``target`` is seen."""
    if not target.exists():
        return
    gone = _tmp_sibling(target)
    os.rename(target, gone)
    _fsync_dir(target.parent)
    shutil.rmtree(gone, ignore_errors=True)


@contextlib.contextmanager
def directory(target: Path, replace: bool = False) -> Iterator[Path]:
    """Yield a temporary folder to fill; it is renamed to ``target`` when the block succeeds.

    ``target`` must not exist yet, unless ``replace``: then the old folder is moved aside
    only once the new one is complete, and removed after the new one is in place (a crash
    in between leaves the old one as a hidden temporary that ``sweep`` collects, and no
    half-written ``target``).
    """
    if target.exists() and not replace:
        raise FileExistsError(f"{target} already exists")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(target)
    tmp.mkdir()
    old = None
    try:
        yield tmp
        _fsync_tree(tmp)  # a power loss after the rename must not leave empty files in it
        if target.exists():
            old = _tmp_sibling(target)
            os.rename(target, old)
        os.rename(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists():
            shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(target.parent)
