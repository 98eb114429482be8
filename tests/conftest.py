"""Shared fixtures: paths to the real recordings, isolated settings environment."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
REAL = SHARED / "data" / "real"


@pytest.fixture
def real_data() -> Path:
    if not REAL.is_dir():
        pytest.skip(f"real recordings not found at {REAL} (shared/ must sit beside the repo)")
    return REAL


@pytest.fixture(autouse=True)
def _isolated_settings(monkeypatch, tmp_path):
    """No DVSE_* variable or ./dvse.toml of the developer leaks into a test."""
    import os

    for key in list(os.environ):
        if key.startswith("DVSE_"):
            monkeypatch.delenv(key)
    monkeypatch.chdir(tmp_path)


def benchmark_script(name: str):
    """A script of benchmarks/ (not a package) loaded as a module, for its functions;
    benchmarks/ is put on the path, as running a script there does (scripts import each
    other: ``from calibration_fit import DATA``)."""
    import importlib.util
    import sys

    scripts = str(ROOT / "benchmarks")
    if scripts not in sys.path:
        sys.path.append(scripts)
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


KITTI_TAR = REAL / "kitti_oxts" / "kitti_raw_oxts_sync_2011_09_26_28.tar.gz"
KITTI_DRIVES = (
    "2011_09_26_drive_0001_oxts",
    "2011_09_26_drive_0005_oxts",
    "2011_09_26_drive_0009_oxts",
    "2011_09_28_drive_0016_oxts",
)


@pytest.fixture(scope="session")
def kitti_drives(tmp_path_factory) -> list[Path]:
    """A few KITTI OXTS drive folders, extracted once per session."""
    import tarfile

    if not KITTI_TAR.exists():
        pytest.skip(f"{KITTI_TAR} not found")
    out = tmp_path_factory.mktemp("kitti")
    with tarfile.open(KITTI_TAR) as tf:
        members = [
            m
            for m in tf.getmembers()
            if m.name.split("/")[1:2] and m.name.split("/")[1] in KITTI_DRIVES
        ]
        tf.extractall(out, members=members, filter="data")
    return sorted(p for p in out.iterdir() if p.is_dir())
