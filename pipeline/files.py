"""Small file-system facts shared by the simulator, ingestion and benchmarks."""

from __future__ import annotations

from pathlib import Path


def tree_size(path: Path) -> int:
    """Bytes of a file, or of every file below a folder (0 if it does not exist)."""
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size if path.exists() else 0
