"""A static check of the production stack (no Docker engine here): every service has an
image, a health check and the environment the code reads; no secret is written down."""

from __future__ import annotations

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
    assert {"postgres", "minio", "minio-init", "mlflow", "prefect-server", "worker"} <= set(
        services
    )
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
    assert dvse <= fields, dvse - fields
    assert {"DVSE_MLFLOW_TRACKING_URI", "DVSE_PREFECT_API_URL", "DVSE_SECRET"} <= dvse
    assert env["DVSE_MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert env["PREFECT_API_URL"] == env["DVSE_PREFECT_API_URL"]


def test_mlflow_and_prefect_servers_use_postgres_and_s3(compose):
    mlflow = compose["services"]["mlflow"]
    env = _env(mlflow)
    assert env["MLFLOW_BACKEND_URI"].startswith("postgresql://")
    assert "--allowed-hosts" in mlflow["command"] and "s3://" in mlflow["command"]
    assert env["MLFLOW_S3_ENDPOINT_URL"] == "http://minio:9000"
    prefect = _env(compose["services"]["prefect-server"])
    assert prefect["PREFECT_API_DATABASE_CONNECTION_URL"].startswith("postgresql+asyncpg://")


def test_prefect_yaml_deploys_every_flow_with_the_schedules(compose):
    import yaml

    from flows.orchestration import FLOWS

    spec = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    deployments = {d["name"]: d for d in spec["deployments"]}
    assert set(deployments) == set(FLOWS)
    for name, d in deployments.items():
        path, func = d["entrypoint"].split(":")
        assert (ROOT / path).is_file() and FLOWS[name].fn.__name__ == func
        assert d["work_pool"]["name"] == "dvse-process"
    assert deployments["ingest"]["schedules"] == [{"interval": 900}]
    assert deployments["nightly"]["schedules"][0]["cron"] == "0 2 * * *"
