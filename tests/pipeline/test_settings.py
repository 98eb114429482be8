from pathlib import Path

import pytest

from pipeline.errors import ConfigError
from pipeline.settings import Workspace, load_settings


def test_defaults_are_the_embedded_workspace():
    s = load_settings()
    assert s.workdir == Path("dvse-work") and s.profile == "embedded"
    assert s.resolved_mlflow_uri.startswith("sqlite:///") and s.resolved_mlflow_uri.endswith(
        "dvse-work/mlflow.db"
    )


def test_precedence_flag_over_env_over_toml(tmp_path, monkeypatch):
    (tmp_path / "dvse.toml").write_text(
        'workdir = "from-toml"\n[simulate]\ndrivers = 7\nhours = 2.0\n'
        "[simulate.fleet.gnss]\ndelay_s = [0.2, 0.3]\n"
    )
    s = load_settings()
    assert s.workdir == Path("from-toml") and s.simulate.drivers == 7
    assert s.simulate.fleet.gnss.delay_s == (0.2, 0.3)
    monkeypatch.setenv("DVSE_WORKDIR", "from-env")
    monkeypatch.setenv("DVSE_SIMULATE__DRIVERS", "9")
    s = load_settings()
    assert s.workdir == Path("from-env") and s.simulate.drivers == 9
    assert s.simulate.hours == 2.0  # untouched keys still come from the file
    assert load_settings(workdir=Path("from-flag")).workdir == Path("from-flag")


def test_explicit_config_file_must_exist(monkeypatch, tmp_path):
    monkeypatch.setenv("DVSE_CONFIG", str(tmp_path / "missing.toml"))
    with pytest.raises(ConfigError, match=r"missing\.toml: no such file"):
        load_settings()


@pytest.mark.parametrize(
    ("toml", "field"),
    [
        ("[simulate]\ndrivers = 0\n", "simulate.drivers"),
        ("[simulate]\nformat = 'csv'\n", "simulate.format"),
        ("[simulate.fleet.gnss]\ndelay_s = [1.0, 0.5]\n", "simulate.fleet.gnss.delay_s"),
        ("unknown_key = 1\n", "unknown_key"),
    ],
)
def test_invalid_settings_name_the_field(tmp_path, toml, field):
    (tmp_path / "dvse.toml").write_text(toml)
    with pytest.raises(ConfigError) as exc:
        load_settings()
    assert field in str(exc.value) and "\n" not in str(exc.value)


def test_malformed_toml_is_a_config_error(tmp_path):
    (tmp_path / "dvse.toml").write_text("workdir = \n")
    with pytest.raises(ConfigError, match="cannot read settings"):
        load_settings()


def test_workspace_layout(tmp_path):
    ws = Workspace(tmp_path / "w").ensure()
    for name in ("inbox", "lake", "quarantine", "mlartifacts", "prefect"):
        assert (tmp_path / "w" / name).is_dir()
    assert ws.mlflow_db == tmp_path / "w" / "mlflow.db"
    Workspace(tmp_path / "w").ensure()  # idempotent
