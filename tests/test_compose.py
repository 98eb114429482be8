"""A static check of the production stack (no Docker engine here): every service has an
image, a health check and the environment the code reads; no secret is written down."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SECRETISH = re.compile(r"PASSWORD|SECRET|ACCESS_KEY|_KEY$|TOKEN")


@pytest.fixture(scope="module")
def compose() -> dict:
    yaml = pytest.importorskip("yaml")
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _env(service: dict) -> dict[str, str]:
    env = service.get("environment", {})
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: str(v) for k, v in env.items()}


def test_every_service_has_an_image_and_a_health_check(compose):
    services = compose["services"]
    assert {
        "postgres",
        "s3-config",
        "seaweedfs",
        "s3-init",
        "mlflow",
        "prefect-server",
        "api",
        "dask-scheduler",
        "dask-worker",
        "worker",
    } <= set(services)
    for name, svc in services.items():
        assert svc.get("image"), f"{name}: no image"
        test = svc.get("healthcheck", {}).get("test")
        assert test and test[0] in ("CMD", "CMD-SHELL"), f"{name}: no health check"


def test_no_literal_secret(compose):
    for name, svc in compose["services"].items():
        for key, value in _env(svc).items():
            if SECRETISH.search(key):  # from .env; a password or secret has no default either
                assert value.startswith("${"), f"{name}.{key} is written down"
                if re.search("PASSWORD|SECRET", key):
                    assert ":?" in value, f"{name}.{key} has a default value"
        for key, value in _env(svc).items():  # URLs with credentials take them from .env too
            if "://" in value and "@" in value:
                creds = value.split("://", 1)[1].split("@", 1)[0]
                assert "${" in creds.split(":", 1)[-1], f"{name}.{key}: literal password"
    example = (ROOT / ".env.example").read_text()
    for line in example.splitlines():
        if line and not line.startswith("#") and SECRETISH.search(line.split("=")[0]):
            assert line.endswith("="), f".env.example fills in {line.split('=')[0]}"


def test_the_worker_gets_the_settings_the_code_reads(compose):
    from pipeline.settings import Settings

    env = _env(compose["services"]["worker"])
    fields = {f"DVSE_{name.upper()}" for name in Settings.model_fields}
    dvse = {k for k in env if k.startswith("DVSE_")}
    assert {k.split("__")[0] for k in dvse} <= fields, dvse - fields
    assert {"DVSE_MLFLOW_TRACKING_URI", "DVSE_PREFECT_API_URL", "DVSE_SECRET"} <= dvse
    assert env["DVSE_MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert env["PREFECT_API_URL"] == env["DVSE_PREFECT_API_URL"]


def test_mlflow_and_prefect_servers_use_postgres_and_s3(compose):
    mlflow = compose["services"]["mlflow"]
    env = _env(mlflow)
    assert env["MLFLOW_BACKEND_STORE_URI"].startswith("postgresql://")
    # no password on a command line (`ps` shows it): the ini is written by the shell's
    # printf builtin, the store URI read from the environment
    assert (
        "BACKEND" not in mlflow["command"]
        and "PASSWORD" not in mlflow["command"].split("&& mlflow server")[1]
    )
    assert "--allowed-hosts" in mlflow["command"] and "s3://" in mlflow["command"]
    assert env["MLFLOW_S3_ENDPOINT_URL"] == "http://seaweedfs:8333"
    prefect = _env(compose["services"]["prefect-server"])
    assert prefect["PREFECT_API_DATABASE_CONNECTION_URL"].startswith("postgresql+asyncpg://")


def _substituted(value: str, given: dict[str, str]) -> str:
    """A compose value with its ``${NAME:-default}`` / ``${NAME:?...}`` filled in as
    compose does: from ``given`` (the .env), else the default."""

    def one(m):
        name, op, rest = m.group(1), m.group(2), m.group(3)
        if name in given:
            return given[name]
        assert op == ":-", f"{name} must be given in .env"
        return rest

    return re.sub(r"\$\{(\w+)(:[-?])([^}]*)\}", one, value)


def _identities() -> dict[str, dict]:
    """docker/seaweedfs/s3_config.py's S3 users, with placeholder keys."""
    import importlib.util

    path = ROOT / "docker" / "seaweedfs" / "s3_config.py"
    spec = importlib.util.spec_from_file_location("s3_config", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    keys = ("S3_ADMIN", "MLFLOW_S3", "LAKE_S3", "API_S3", "READER_S3")
    env = {"LAKE_BUCKET": "dvse-lake", "MLFLOW_BUCKET": "mlflow"}
    env |= {f"{k}_{w}_KEY": f"{k}-{w}".lower() for k in keys for w in ("ACCESS", "SECRET")}
    return {i["name"]: i for i in mod.identities(env)["identities"]}


def test_each_s3_user_may_do_only_its_own_part(compose):
    ids = _identities()
    assert set(ids) == {"admin", "mlflow", "lake", "api", "reader"}
    assert ids["api"]["actions"] == ["Write:dvse-lake/incoming/*", "Read:dvse-lake/incoming/*"]
    assert ids["reader"]["actions"] == ["Read:dvse-lake", "List:dvse-lake"]  # no writes
    assert all(a.endswith(":mlflow") for a in ids["mlflow"]["actions"])
    assert all(a.endswith(":dvse-lake") for a in ids["lake"]["actions"])
    keys = [c["accessKey"] for i in ids.values() for c in i["credentials"]]
    assert len(set(keys)) == len(keys)  # one key per user
    cfg = compose["services"]["s3-config"]
    env = _env(cfg)
    for key in ("S3_ADMIN", "MLFLOW_S3", "LAKE_S3", "API_S3", "READER_S3"):
        assert ":?" in env[f"{key}_SECRET_KEY"], key  # from .env, no default
    assert "s3_config.py" in cfg["command"] and "s3_config.py" in (ROOT / "Dockerfile").read_text()
    weed = compose["services"]["seaweedfs"]
    assert "-s3.config=/config/s3.json" in weed["command"]
    assert weed["image"].startswith("chrislusf/seaweedfs:")
    assert any(p.endswith(":8333:8333") for p in weed["ports"])  # phones and analysts reach S3


def test_the_workers_lake_lives_on_seaweedfs_with_its_own_key(compose):
    s = compose["services"]
    for name in ("worker", "dask-worker"):
        env = _env(s[name])
        assert env["DVSE_LAKE__URI"].startswith("s3://${DVSE_LAKE_BUCKET:-dvse-lake}/")
        assert env["DVSE_LAKE__S3__ENDPOINT_URL"] == "http://seaweedfs:8333"
        assert env["DVSE_LAKE__S3__SECRET_ACCESS_KEY"].startswith("${DVSE_LAKE_S3_SECRET_KEY:?")
        assert env["DVSE_ORCHESTRATION__TASK_RUNNER"] == "dask"
        assert env["DVSE_ORCHESTRATION__DASK_ADDRESS"] == "tcp://dask-scheduler:8786"
        assert env["DVSE_UPLOADS__INCOMING_URI"] == "s3://${DVSE_LAKE_BUCKET:-dvse-lake}/incoming"
    assert "tcp://dask-scheduler:8786" in s["dask-worker"]["command"]
    assert s["dask-worker"]["deploy"]["replicas"] >= 2


def test_the_upload_service_writes_incoming_with_its_own_key(compose):
    from pipeline.settings import Settings

    api = compose["services"]["api"]
    env = _env(api)
    assert api["command"].startswith("dvse api")
    assert env["DVSE_UPLOADS__INCOMING_URI"] == "s3://${DVSE_LAKE_BUCKET:-dvse-lake}/incoming"
    assert env["DVSE_UPLOADS__S3__ACCESS_KEY_ID"] == "${DVSE_API_S3_ACCESS_KEY:-dvse-api}"
    assert env["DVSE_UPLOADS__TRIGGER"] == "deployment"
    assert env["DVSE_UPLOADS__DATABASE_URL"].startswith("postgresql+psycopg://uploads:")
    assert not any(k.startswith("DVSE_LAKE__") for k in env)  # it never touches the lake
    fields = set(Settings.model_fields["uploads"].annotation.model_fields)
    used = {k.split("__")[1].lower() for k in env if k.startswith("DVSE_UPLOADS__")}
    assert used <= fields, used - fields
    assert "20-uploads.sh" in {p.name for p in (ROOT / "docker" / "initdb").iterdir()}
    # facing phones, it cannot reach the Dask scheduler (which runs code on the workers)
    assert api["networks"] == ["data"]
    assert compose["services"]["dask-scheduler"]["networks"] == ["compute"]


def test_the_workers_lake_settings_ingest_and_query_on_an_s3_server(compose, s3_server, tmp_path):
    """The worker's DVSE_LAKE__* environment, with .env's values filled in and MinIO's
    address replaced by the test's S3 server, resolves to an s3:// lake that ingests and
    answers `dvse query`."""
    from flows.cli import main
    from pipeline.settings import load_settings
    from tests.pipeline.ingest.conftest import SECRET, simulate

    env = _env(compose["services"]["worker"])
    bucket = s3_server.bucket()
    given = {
        "DVSE_LAKE_BUCKET": bucket,
        "DVSE_LAKE_S3_ACCESS_KEY": s3_server.KEY,
        "DVSE_LAKE_S3_SECRET_KEY": s3_server.SECRET,
    }
    lake_env = {k: _substituted(v, given) for k, v in env.items() if k.startswith("DVSE_LAKE__")}
    lake_env["DVSE_LAKE__S3__ENDPOINT_URL"] = s3_server.endpoint  # seaweedfs:8333 there
    inbox = simulate(tmp_path / "inbox", "canonical", drivers=1, hours=0.08, seed=2)
    old = dict(os.environ)
    try:
        os.environ.update(
            lake_env | {"DVSE_SECRET": SECRET.decode(), "DVSE_WORKDIR": str(tmp_path / "w")}
        )
        settings = load_settings()
        assert settings.lake_store().uri == f"s3://{bucket}/lake"
        assert settings.quarantine_store().uri == f"s3://{bucket}/quarantine"
        assert main(["ingest", "-q", "--json", str(inbox)]) == 0
        assert main(["query", "SELECT count(*) FROM trajectories"]) == 0
        assert settings.open_lake().count("uploads") == 1
    finally:
        os.environ.clear()
        os.environ.update(old)


def test_prefect_yaml_deploys_every_flow_with_the_schedules(compose):
    import yaml

    from flows.orchestration import FLOWS

    spec = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    deployments = {d["name"]: d for d in spec["deployments"]}
    assert set(deployments) == set(FLOWS)
    import flows.deployments as entry

    for name, d in deployments.items():
        path, attr = d["entrypoint"].split(":")
        assert path == "flows/deployments.py" and (ROOT / path).is_file()
        assert getattr(entry, attr).name == FLOWS[name].name  # the flow, with its runner
        assert getattr(entry, attr).fn is FLOWS[name].fn
        assert d["work_pool"]["name"] == "dvse-process"
    assert deployments["ingest"]["schedules"] == [{"interval": 900}]
    assert deployments["nightly"]["schedules"][0]["cron"] == "0 2 * * *"


def test_published_ports_listen_on_localhost_by_default(compose):
    for name, svc in compose["services"].items():
        for port in svc.get("ports", []):
            assert str(port).startswith("${DVSE_BIND:-127.0.0.1}:"), (
                f"{name}: {port} on all interfaces"
            )
    assert "DVSE_BIND=127.0.0.1" in (ROOT / ".env.example").read_text()


def test_mlflow_and_prefect_ask_for_credentials(compose):
    s = compose["services"]
    mlflow, prefect, worker = s["mlflow"], _env(s["prefect-server"]), _env(s["worker"])
    assert "--app-name basic-auth" in mlflow["command"]
    env = _env(mlflow)
    assert env["MLFLOW_FLASK_SERVER_SECRET_KEY"].startswith("${MLFLOW_FLASK_SERVER_SECRET_KEY:?")
    # the admin's password comes from .env (MLflow's default would be password1234)
    assert "admin_password" in mlflow["command"] and "MLFLOW_TRACKING_PASSWORD" in mlflow["command"]
    assert env["MLFLOW_TRACKING_PASSWORD"].startswith("${MLFLOW_ADMIN_PASSWORD:?")
    assert worker["MLFLOW_TRACKING_PASSWORD"] == env["MLFLOW_TRACKING_PASSWORD"]
    assert prefect["PREFECT_SERVER_API_AUTH_STRING"].startswith("${PREFECT_AUTH_STRING:?")
    assert worker["PREFECT_API_AUTH_STRING"] == prefect["PREFECT_SERVER_API_AUTH_STRING"]
    for svc in ("mlflow", "prefect-server"):  # health checks authenticate too
        assert s[svc]["healthcheck"]["test"][1:3] == ["python", "/app/docker/healthcheck.py"]
    assert "docker/healthcheck.py" in (ROOT / "Dockerfile").read_text()


def test_each_service_has_its_own_database_user_and_s3_key(compose):
    s = compose["services"]
    mlflow, prefect = _env(s["mlflow"]), _env(s["prefect-server"])
    users = {
        "mlflow": mlflow["MLFLOW_BACKEND_STORE_URI"].split("://")[1].split(":")[0],
        "mlflow_auth": mlflow["MLFLOW_AUTH_DATABASE_URI"].split("://")[1].split(":")[0],
        "prefect": prefect["PREFECT_API_DATABASE_CONNECTION_URL"].split("://")[1].split(":")[0],
    }
    assert users == {"mlflow": "mlflow", "mlflow_auth": "mlflow", "prefect": "prefect"}
    assert "POSTGRES_PASSWORD" not in json.dumps([mlflow, prefect])
    # MLflow's S3 key is its own (not the admin's), and it may touch its bucket alone
    assert mlflow["AWS_ACCESS_KEY_ID"] == "${MLFLOW_S3_ACCESS_KEY:-mlflow}"
    assert "S3_ADMIN" not in json.dumps([mlflow, _env(s["worker"]), _env(s["api"])])


@pytest.mark.slow
def test_the_database_users_script_runs_on_postgresql(tmp_path):
    """docker/initdb/10-users.sh against the machine's PostgreSQL (the container runs the
    same psql): two roles, three databases, and neither role may enter the other's."""
    import shutil
    import subprocess

    if not shutil.which("psql"):
        pytest.skip("psql not installed")
    base = ["psql", "-h", "127.0.0.1", "-U", "postgres", "-d", "postgres", "-tAc"]
    if subprocess.run([*base, "SELECT 1"], capture_output=True).returncode != 0:
        pytest.skip("no PostgreSQL on 127.0.0.1:5432")
    script = (ROOT / "docker" / "initdb" / "10-users.sh").read_text()
    suffix = f"t{os.getpid()}"
    for name in ("mlflow_auth", "mlflow", "prefect"):  # private names for this test run
        script = (
            script.replace(f" {name} ", f" {name}_{suffix} ")
            .replace(f" {name};", f" {name}_{suffix};")
            .replace(f" {name},", f" {name}_{suffix},")
        )
    run = tmp_path / "users.sh"
    run.write_text(script)
    env = {**os.environ, "PGHOST": "127.0.0.1", "POSTGRES_USER": "postgres"}
    env |= {"MLFLOW_DB_PASSWORD": "p'1", "PREFECT_DB_PASSWORD": "p2"}
    dbs = [f"mlflow_{suffix}", f"mlflow_auth_{suffix}", f"prefect_{suffix}"]
    try:
        out = subprocess.run(["sh", str(run)], env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        owners = subprocess.run(
            [
                *base,
                "SELECT datname, pg_get_userbyid(datdba) FROM pg_database "
                f"WHERE datname LIKE '%{suffix}' ORDER BY 1",
            ],
            capture_output=True,
            text=True,
        ).stdout.split()
        assert owners == sorted(
            [
                f"mlflow_{suffix}|mlflow_{suffix}",
                f"mlflow_auth_{suffix}|mlflow_{suffix}",
                f"prefect_{suffix}|prefect_{suffix}",
            ]
        )
        cross = subprocess.run(
            [
                "psql",
                "-h",
                "127.0.0.1",
                "-U",
                f"mlflow_{suffix}",
                "-d",
                f"prefect_{suffix}",
                "-c",
                "SELECT 1",
            ],
            capture_output=True,
            text=True,
        )
        assert cross.returncode != 0 and "permission denied" in cross.stderr
    finally:
        for db in dbs:
            subprocess.run([*base, f"DROP DATABASE IF EXISTS {db}"], capture_output=True)
        for role in (f"mlflow_{suffix}", f"prefect_{suffix}"):
            subprocess.run([*base, f"DROP ROLE IF EXISTS {role}"], capture_output=True)


@pytest.mark.slow
def test_mlflow_refuses_requests_without_the_admins_credentials(compose, tmp_path):
    """The compose command's own auth file (its printf, run here by sh) in front of a
    local `mlflow server --app-name basic-auth`: 401 without credentials, 200 with the
    admin's from .env, and MLflow's default admin password refused."""
    import base64
    import socket
    import subprocess
    import sys
    import time
    import urllib.error
    import urllib.request

    pytest.importorskip("flask_wtf")  # mlflow[auth], a dev dependency
    import shlex

    # as compose runs it: $$ is a literal $, then the words of the command line
    sh, flag, script = shlex.split(compose["services"]["mlflow"]["command"].replace("$$", "$"))
    assert (sh, flag) == ("sh", "-c")
    make_ini = script.split("&& mlflow server")[0]
    env = {
        **os.environ,
        "MLFLOW_AUTH_DATABASE_URI": f"sqlite:///{tmp_path}/auth.db",
        "MLFLOW_TRACKING_USERNAME": "admin",
        "MLFLOW_TRACKING_PASSWORD": "from-dot-env-7f3a",
        "MLFLOW_AUTH_CONFIG_PATH": str(tmp_path / "basic_auth.ini"),
        "MLFLOW_FLASK_SERVER_SECRET_KEY": "k" * 32,
        "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
        "MLFLOW_DISABLE_TELEMETRY": "true",
    }
    subprocess.run(["sh", "-c", make_ini], env=env, check=True)
    assert oct((tmp_path / "basic_auth.ini").stat().st_mode & 0o777) == "0o600"
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    mlflow = [sys.executable, "-m", "mlflow", "server", "--app-name", "basic-auth"]
    with open(tmp_path / "server.log", "w") as log:
        server = subprocess.Popen(
            [*mlflow, "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
             "--backend-store-uri", f"sqlite:///{tmp_path}/mlflow.db"],
            env=env, stdout=log, stderr=log,
        )  # fmt: skip
        url = f"http://127.0.0.1:{port}/api/2.0/mlflow/experiments/search?max_results=1"

        def status(user_pass: str | None) -> int:
            req = urllib.request.Request(url)
            if user_pass:
                req.add_header(
                    "Authorization", "Basic " + base64.b64encode(user_pass.encode()).decode()
                )
            try:
                with urllib.request.urlopen(req, timeout=5) as resp:
                    return resp.status
            except urllib.error.HTTPError as exc:
                return exc.code

        try:
            deadline = time.time() + 60
            while True:
                try:
                    urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2)
                    break
                except OSError:
                    log = (tmp_path / "server.log").read_text()[-2000:]
                    assert time.time() < deadline and server.poll() is None, log
                    time.sleep(0.5)
            assert status(None) == 401
            assert status("admin:password1234") == 401  # MLflow's default admin password
            assert status("admin:from-dot-env-7f3a") == 200
        finally:
            server.terminate()
            server.wait(timeout=20)
