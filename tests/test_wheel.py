"""The wheel is the platform: it carries every query of sql/ and, installed without -e into
a fresh folder, runs simulate -> ingest -> splits -> dataset build -> query from its own
copy, never from the source tree.

The sources are copied to a temporary folder first: building in the checkout would write
``build/`` and ``*.egg-info`` into it. The installed copy runs under this interpreter with
``PYTHONPATH=<site>``, from a folder outside the repo. The repo's editable install (the
meta-path finder that ``site-packages/__editable__.dvse_platform-*.pth`` appends after the
path finder) answers only for what ``<site>`` lacks, so the test asserts that ``pipeline``,
``flows``, ``model`` and ``sql`` (and a query file) all resolve under ``<site>``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.conftest import ROOT

SOURCES = ("pyproject.toml", "README.md", "pipeline", "model", "flows", "sql")
PIP = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from (a copy of) the working tree, offline, with this environment's
    setuptools."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    out = tmp / "dist"
    cmd = [*PIP, "wheel", "--no-deps", "--no-build-isolation", "--no-index", str(src), "-w"]
    res = subprocess.run([*cmd, str(out)], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    (whl,) = out.glob("dvse_platform-*.whl")
    return whl


@pytest.fixture(scope="module")
def site(wheel, tmp_path_factory) -> Path:
    """The wheel installed, not editable, into a folder of its own."""
    target = tmp_path_factory.mktemp("site") / "site"
    cmd = [*PIP, "install", "--no-deps", "--no-index", "--target", str(target), str(wheel)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    return target


def _env(site: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DVSE_")}
    env |= {"PYTHONPATH": str(site), "DO_NOT_TRACK": "true", "MLFLOW_DISABLE_TELEMETRY": "true"}
    return env


@pytest.mark.slow
def test_the_wheel_holds_every_query_of_sql(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        shipped = {n[len("dvse_sql/") :]: zf.read(n) for n in names if n.startswith("dvse_sql/")}
    queries = sorted((ROOT / "sql").glob("*.sql"))
    assert queries
    missing = [p.name for p in queries if p.name not in shipped]
    assert not missing, f"{wheel.name} lacks {len(missing)} of sql/*.sql: {missing[:5]}"
    assert all(shipped[p.name] == p.read_bytes() for p in queries)
    assert "__init__.py" in shipped
    assert not any(n.startswith("sql/") for n in names)  # no top-level `sql` (jupysql's)
    # every package of the tree is in the wheel (pyproject.toml lists them by name)
    for init in sorted(ROOT.glob("[pmf]*/**/__init__.py")):
        rel = init.relative_to(ROOT).as_posix()
        if rel.startswith(("pipeline/", "model/", "flows/")):
            assert rel in names, f"{wheel.name} lacks the package {init.parent.name} ({rel})"


@pytest.mark.slow
def test_the_installed_wheel_runs_from_its_own_copy(site, tmp_path):
    env = _env(site)
    where = subprocess.run(
        [
            sys.executable,
            "-c",
            "import json, importlib.resources, flows, model, pipeline, dvse_sql\n"
            "from pipeline.queries import named_query, sql_text\n"
            "assert sql_text('catalog') and named_query('leaderboard')\n"
            "print(json.dumps({'pipeline': pipeline.__file__, 'model': model.__file__,\n"
            "    'flows': flows.__file__, 'sql': str(importlib.resources.files('dvse_sql')),\n"
            "    'catalog': str(importlib.resources.files('dvse_sql') / 'catalog.sql')}))",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert where.returncode == 0, where.stderr
    for name, path in json.loads(where.stdout).items():
        resolved = Path(path).resolve()
        assert resolved.is_relative_to(site.resolve()), f"{name} from {path}, not {site}"
        assert not resolved.is_relative_to(ROOT), f"{name} from the source tree: {path}"

    def dvse(*args: str) -> str:
        # the console script pip installed (entry point flows.cli:main), run by this Python
        cmd = [sys.executable, str(site / "bin" / "dvse"), "--workdir", str(tmp_path / "ws")]
        res = subprocess.run(
            [*cmd, *args], cwd=tmp_path, env=env, capture_output=True, text=True, check=False
        )
        assert res.returncode == 0, f"dvse {' '.join(args)}: {res.stdout}{res.stderr}"
        return res.stdout

    dvse("simulate", "--drivers", "1", "--hours", "0.1", "--seed", "0", "-q")
    ingested = json.loads(dvse("ingest", "-q", "--json"))
    assert ingested["counts"] == {"ingested": 1}
    n_trajectories = sum(u["trajectories"] for u in ingested["uploads"])
    split = json.loads(dvse("splits", "--seed", "0", "--json"))
    assert sum(split["windows"].values()) > 0
    dvse("dataset", "build", "-q")
    rows = json.loads(dvse("query", "SELECT count(*) AS n FROM trajectories", "--format", "json"))
    assert rows == [{"n": n_trajectories}]
    named = ["stats_split_hours", "--param", f"digest={split['digest'][:12]}"]
    hours = json.loads(dvse("query", *named, "--format", "json"))  # a named query of sql/
    assert sum(r["windows"] for r in hours) == sum(split["windows"].values())


def test_the_image_installs_the_project_not_editable():
    """The Dockerfile installs the wheel's way (no -e), the install this file tests."""
    installs = [
        line.split("#")[0].strip()
        for line in (ROOT / "Dockerfile").read_text().splitlines()
        if line.startswith("RUN pip install") and "torch" not in line
    ]
    assert installs == ['RUN pip install ".[production]"']
