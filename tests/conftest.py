"""Shared fixtures: paths to the real recordings, isolated settings environment."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one thread per worker (``-n auto`` gives a worker per core): PyTorch's and ONNX
    # Runtime's thread pools of every worker on every core spin against each other (a
    # small training that takes 7 s alone took 68 s beside its neighbours); set before
    # torch is imported, and inherited by the processes the tests start
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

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
    for key in list(os.environ):
        if key.startswith("DVSE_"):
            monkeypatch.delenv(key)
    monkeypatch.chdir(tmp_path)


def benchmark_script(name: str):
    """A script of benchmarks/diagnostics/ or benchmarks/performance/ (not a package)
    loaded as a module by its file, for its functions. Scripts import only the platform's
    packages, never each other: nothing is put on the path."""
    import importlib.util

    (path,) = [
        p
        for p in (ROOT / "benchmarks" / d / f"{name}.py" for d in ("diagnostics", "performance"))
        if p.is_file()
    ]
    spec = importlib.util.spec_from_file_location(name, path)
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


# three more of 30-35 s: with 0009, four real drives a trajectory split can spread over
# train, validation and test
KITTI_SHORT_DRIVES = (
    "2011_09_26_drive_0014_oxts",
    "2011_09_26_drive_0091_oxts",
    "2011_09_26_drive_0104_oxts",
)


def _kitti(out: Path, names: tuple[str, ...]) -> list[Path]:
    import tarfile

    if not KITTI_TAR.exists():
        pytest.skip(f"{KITTI_TAR} not found")
    with tarfile.open(KITTI_TAR) as tf:
        members = [
            m for m in tf.getmembers() if m.name.split("/")[1:2] and m.name.split("/")[1] in names
        ]
        tf.extractall(out, members=members, filter="data")
    return sorted(p for p in out.iterdir() if p.is_dir())


@pytest.fixture(scope="session")
def kitti_drives(tmp_path_factory) -> list[Path]:
    """A few KITTI OXTS drive folders, extracted once per session."""
    return _kitti(tmp_path_factory.mktemp("kitti"), KITTI_DRIVES)


@pytest.fixture(scope="session")
def kitti_short_drives(tmp_path_factory) -> list[Path]:
    """Three KITTI drives of 30-35 s, extracted once per session."""
    return _kitti(tmp_path_factory.mktemp("kitti_short"), KITTI_SHORT_DRIVES)


class S3Server:
    """A real S3 server process on 127.0.0.1 (moto's, from PyPI: it honours
    ``If-None-Match``, the conditional put Delta commits rely on), one per test session."""

    KEY, SECRET, REGION = "testing", "testing-secret", "us-east-1"

    def __init__(self) -> None:
        import logging

        from moto.server import ThreadedMotoServer

        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # no line per request
        self._server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        self._server.start()
        host, port = self._server.get_host_and_port()
        self.endpoint = f"http://{host}:{port}"
        self._n = 0

    def bucket(self) -> str:
        """A new, empty bucket."""
        import uuid

        import boto3

        name = f"dvse-{uuid.uuid4().hex[:12]}"
        boto3.client(
            "s3",
            endpoint_url=self.endpoint,
            aws_access_key_id=self.KEY,
            aws_secret_access_key=self.SECRET,
            region_name=self.REGION,
        ).create_bucket(Bucket=name)
        return name

    def options(self):
        from pipeline.storage import S3Options

        return S3Options(self.endpoint, self.REGION, self.KEY, self.SECRET)

    def env(self, lake_uri: str) -> dict[str, str]:
        """The ``DVSE_LAKE__*`` settings of a lake at ``lake_uri`` on this server."""
        return {
            "DVSE_LAKE__URI": lake_uri,
            "DVSE_LAKE__S3__ENDPOINT_URL": self.endpoint,
            "DVSE_LAKE__S3__REGION": self.REGION,
            "DVSE_LAKE__S3__ACCESS_KEY_ID": self.KEY,
            "DVSE_LAKE__S3__SECRET_ACCESS_KEY": self.SECRET,
        }

    def stop(self) -> None:
        self._server.stop()


@pytest.fixture(scope="session")
def s3_server():
    pytest.importorskip("moto.server", reason="moto[server] (the test S3 server) is not installed")
    server = S3Server()
    yield server
    server.stop()


class Backend:
    """Where a test's lake and quarantine live: ``local`` (folders) or ``s3`` (a bucket
    of the session's S3 server), with the settings that name them."""

    def __init__(self, name: str, root: Path, s3: S3Server | None = None) -> None:
        self.name = name
        self.s3 = s3
        if s3 is None:
            self.lake_uri, self.quarantine_uri = str(root / "lake"), str(root / "quarantine")
        else:
            bucket = s3.bucket()
            self.lake_uri, self.quarantine_uri = f"s3://{bucket}/lake", f"s3://{bucket}/quarantine"

    def lake(self):
        from pipeline.lake import Lake

        return Lake(self.lake_uri, self.s3.options() if self.s3 else None)

    def quarantine(self):
        from pipeline.storage import Store

        return Store(self.quarantine_uri, self.s3.options() if self.s3 else None)

    def env(self) -> dict[str, str]:
        if self.s3 is None:
            return {
                "DVSE_LAKE__URI": self.lake_uri,
                "DVSE_LAKE__QUARANTINE_URI": self.quarantine_uri,
            }
        return self.s3.env(self.lake_uri)


@pytest.fixture(params=["local", "s3"])
def backend(request, tmp_path) -> Backend:
    """Each test that takes it runs on a local lake and on an S3 one."""
    if request.param == "local":
        return Backend("local", tmp_path / "store")
    return Backend("s3", tmp_path, request.getfixturevalue("s3_server"))


def lake_content(lake) -> dict[str, tuple[int, str]]:
    """Every table as stored (not only what the views show): its row count and an
    order-free hash of its rows, for "the lake of one clean run" comparisons."""
    from pipeline.lake import RAW, SCHEMAS

    con = lake.connect()
    out = {}
    for table, schema in SCHEMAS.items():
        cols = [f'"{n}"::VARCHAR' for n in schema.names if n != "evaluated_at"]
        row = f"CAST(ROW({', '.join(cols)}) AS VARCHAR)"
        n, lo, hi = con.sql(
            f"SELECT count(*), coalesce(sum(md5_number_lower({row})), 0), "
            f"coalesce(sum(md5_number_upper({row})), 0) FROM {RAW}{table}"
        ).fetchall()[0]
        out[table] = (n, f"{hi:x}:{lo:x}")
    return out


class ProgressLog:
    """A ``progress(stage, done, total)`` callback (model.progress) that keeps what it is
    told; :meth:`stages` checks it: in each stage (in the order they came) ``done`` never
    goes back, stays within ``total`` and ends at it."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int, int]] = []

    def __call__(self, stage: str, done: int, total: int) -> None:
        self.calls.append((stage, done, total))

    def stages(self) -> list[str]:
        order: list[str] = []
        for stage, _, _ in self.calls:
            if stage not in order:
                order.append(stage)
        for stage in order:
            mine = [(d, t) for s, d, t in self.calls if s == stage]
            assert len({t for _, t in mine}) == 1, (stage, mine)  # one total
            done = [d for d, _ in mine]
            assert done == sorted(done) and done[0] >= 0, (stage, done)
            assert done[-1] == mine[0][1], (stage, done, "does not reach its total")
        # one stage after another: none comes back once the next has begun
        firsts = [next(i for i, c in enumerate(self.calls) if c[0] == s) for s in order]
        lasts = [max(i for i, c in enumerate(self.calls) if c[0] == s) for s in order]
        assert all(a < b for a, b in zip(lasts, firsts[1:], strict=False)), order
        return order
