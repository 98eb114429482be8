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
