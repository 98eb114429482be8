"""The CLI as a user meets it: help everywhere, one-line errors, working commands."""

import json
import subprocess
import sys

import pytest

from flows.cli import cli, main
from pipeline.errors import DvseError


def _commands(group, prefix=()):
    for name, cmd in group.commands.items():
        yield (*prefix, name)
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, (*prefix, name))


@pytest.mark.parametrize("path", [(), *_commands(cli)], ids=lambda p: " ".join(p) or "dvse")
def test_help_everywhere(path, capsys):
    assert main([*path, "--help"]) == 0
    out = capsys.readouterr().out
    assert "Usage: dvse" in out and len(out.splitlines()) > 3


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--bogus"],
        ["simulate", "--drivers", "0"],
        ["simulate", "--hours", "abc"],
        ["simulate", "--format", "csv"],
        ["no-such-command"],
        ["config", "show", "--what"],
        ["benchmark", "--suite", "ablations", "--entry", "vetorch"],
    ],
)
def test_bad_input_is_one_line_and_nonzero(argv, capsys):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "error:" in err and "Traceback" not in err


def test_bad_settings_are_one_line(monkeypatch, capsys):
    monkeypatch.setenv("DVSE_SIMULATE__HOURS", "-1")
    assert main(["config", "show"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dvse: error: invalid settings") and "simulate.hours" in err


def test_config_show_reports_sources(tmp_path, monkeypatch, capsys):
    (tmp_path / "dvse.toml").write_text("[simulate]\ndrivers = 5\n")
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["config", "show"]) == 0
    out = capsys.readouterr().out
    assert "# settings file: dvse.toml" in out and "DVSE_WORKDIR" in out and "drivers = 5" in out
    assert main(["config", "show", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["workdir"] == str(tmp_path / "ws")
    assert data["resolved"]["workspace"]["inbox"] == str(tmp_path / "ws" / "inbox")


def test_simulate_writes_into_the_workspace_inbox(tmp_path, capsys):
    code = main(
        [
            "--workdir",
            str(tmp_path / "ws"),
            "simulate",
            "--drivers",
            "2",
            "--hours",
            "0.02",
            "--format",
            "mixed",
            "--seed",
            "3",
            "--json",
        ]
    )
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    inbox = tmp_path / "ws" / "inbox"
    assert data["uploads"] == data["written"] == 2 and data["drivers"] == 2
    assert len(list(inbox.glob("*.truth.parquet"))) == 2
    assert data["bytes"] > 0 and sum(data["formats"].values()) == 2


@pytest.mark.slow
def test_console_script_runs_demo(tmp_path):
    import re

    exe = [sys.executable, "-m", "flows.cli"]
    res = subprocess.run(
        [
            *exe,
            "--workdir",
            str(tmp_path / "ws"),
            "demo",
            "--drivers",
            "3",  # a leak-free trajectory split needs one drive each for train, val, test
            "--hours",
            "0.12",  # trips long enough to leave the 200 m privacy radius of both ends
            "--epochs",
            "2",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert "Simulated fleet" in res.stdout
    assert re.search(r"Ingestion: [1-9]\d* ingested, 0 duplicate, 0 quarantined", res.stdout)
    hours = float(re.search(r"lake: ([\d.]+) h of trajectories", res.stdout).group(1))
    assert hours > 0.02
    assert "demo: done" in res.stdout and "split: trajectory" in res.stdout
    assert "vel_mae_30s" in res.stdout and "onnx:" in res.stdout
    assert "the physics baseline" in res.stdout and "champion: version 1" in res.stdout
    assert "leaderboard" in res.stdout and "mlflow ui --backend-store-uri sqlite:" in res.stdout
    assert re.search(r"dataset: [1-9]\d* trajectories built", res.stdout)
    for sub in ("inbox", "lake", "quarantine", "datasets", "mlartifacts", "prefect"):
        assert (tmp_path / "ws" / sub).is_dir()


def test_the_settings_file_and_a_training_config_are_two_options(tmp_path, monkeypatch, capsys):
    """``dvse --settings`` names the settings file for this invocation only (no variable
    is left behind in the environment); ``dvse train --config`` is a training config."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("DVSE_SETTINGS", raising=False)
    monkeypatch.delenv("DVSE_CONFIG", raising=False)
    (tmp_path / "a.toml").write_text("[simulate]\ndrivers = 7\n")
    assert main(["--settings", "a.toml", "config", "show", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["simulate"]["drivers"] == 7
    assert "DVSE_SETTINGS" not in __import__("os").environ
    assert main(["config", "show", "--json"]) == 0  # the next invocation: defaults again
    assert json.loads(capsys.readouterr().out)["simulate"]["drivers"] == 4
    assert main(["--settings", "missing.toml", "config", "show"]) == 2
    assert "--settings=missing.toml: no such file" in capsys.readouterr().err
    train = cli.commands["train"]
    assert "--config" in {o for p in train.params for o in p.opts}
    assert main(["--config", "a.toml", "config", "show"]) == 2  # the old name says the new
    assert "`dvse --settings FILE` now" in capsys.readouterr().err


def test_query_takes_sql_with_leading_comments_or_a_file(tmp_path, capsys):
    ws = ["--workdir", str(tmp_path / "ws")]
    assert main([*ws, "init"]) == 0
    capsys.readouterr()
    assert main([*ws, "query", "-- how many\nSELECT 41 + 1 AS answer", "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["answer", "42"]  # csv: CRLF rows
    q = tmp_path / "q.sql"
    q.write_text("-- from a file\nSELECT 'x' AS k\n")
    assert main([*ws, "query", "--file", str(q), "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"k": "x"}]
    assert main([*ws, "query", "--limt", "5", "SELECT 1"]) == 2  # a typo is still a typo
    assert "No such option '--limt'" in capsys.readouterr().err
    assert main([*ws, "query"]) == 2  # neither
    assert main([*ws, "query", "SELECT 1", "--file", str(q)]) == 2  # both
    assert "one of them" in capsys.readouterr().err


def test_query_json_has_null_for_missing_values_and_a_list_of_named_queries(tmp_path, capsys):
    """JSON has no NaN (parsers reject it): missing and non-finite values are null. Before,
    json.dumps wrote NaN and Infinity (checked on the previous commit)."""
    ws = ["--workdir", str(tmp_path / "ws")]
    assert main([*ws, "init"]) == 0
    capsys.readouterr()
    sql = "SELECT 'nan'::DOUBLE AS a, 'inf'::DOUBLE AS b, NULL AS c, 1.5::DOUBLE AS d"
    assert main([*ws, "query", sql, "--format", "json"]) == 0
    out = capsys.readouterr().out
    assert "NaN" not in out and "Infinity" not in out
    assert json.loads(out) == [{"a": None, "b": None, "c": None, "d": 1.5}]
    assert main([*ws, "query", "--list", "--format", "json"]) == 0
    listed = {q["name"]: q for q in json.loads(capsys.readouterr().out)}
    assert listed["leaderboard"]["description"].startswith("Leaderboard: every model")
    assert listed["stats_split_hours"]["parameters"] == "digest"
    assert "catalog" not in listed and "splits_trajectory" not in listed  # not runnable alone
    names = list(listed)
    assert names[:4] == ["by_device_class", "by_speed_band", "change", "leaderboard"]


def test_a_mistyped_named_query_or_missing_parameter_is_a_usage_error(tmp_path, capsys):
    """Exit 2 with a suggestion, not DuckDB's parser error and exit 1 (checked)."""
    ws = ["--workdir", str(tmp_path / "ws")]
    assert main([*ws, "init"]) == 0
    capsys.readouterr()
    assert main([*ws, "query", "leaderbord"]) == 2
    err = capsys.readouterr().err
    assert "no such named query 'leaderbord'; did you mean leaderboard?" in err
    assert main([*ws, "query", "stats_split_hours"]) == 2
    assert "query needs --param digest=..." in capsys.readouterr().err


def test_a_bad_data_selection_or_training_value_exits_2(tmp_path, capsys):
    """Values given to options that cannot be used exit 2, as README promises, before
    anything is read or made (before: `--data bogus` and an invalid --set exited 1; a
    run id that matches no run too)."""
    from model.runs import resolve_run

    ws = ["--workdir", str(tmp_path / "ws")]
    assert main([*ws, "evaluate", "--data", "bogus"]) == 2
    assert "data selection 'bogus'" in capsys.readouterr().err
    assert main([*ws, "train", "--set", "lr=-1", "-q"]) == 2
    assert "invalid training config: lr" in capsys.readouterr().err
    assert main([*ws, "splits", "--kind", "nosuch"]) == 2
    capsys.readouterr()
    (tmp_path / "runs" / "20260101-000000-abcdef" / "checkpoints").mkdir(parents=True)
    (tmp_path / "runs" / "20260101-000000-abcdef" / "checkpoints" / "best.pt").touch()
    with pytest.raises(DvseError, match="0 runs match") as caught:
        resolve_run(tmp_path / "runs", "nosuchrun")
    assert caught.value.exit_code == 2


def test_a_wide_table_wraps_its_names_and_hints_at_csv(tmp_path, capsys):
    """Column names are wrapped, never cut to `mo…`, and a table wider than the
    terminal hints at csv and json (before: names cut, no hint)."""
    ws = ["--workdir", str(tmp_path / "ws")]
    assert main([*ws, "init"]) == 0
    capsys.readouterr()
    cols = ", ".join(f"{i} AS a_rather_long_column_name_{i}" for i in range(12))
    assert main([*ws, "query", f"SELECT {cols}"]) == 0
    out, err = capsys.readouterr()
    assert "…" not in out and "_11" in out
    assert "--format csv or json" in err


def test_key_value_options_refuse_malformed_items(tmp_path, capsys):
    ws = ["--workdir", str(tmp_path / "ws")]
    assert main([*ws, "query", "SELECT 1", "--param", "no-equals"]) == 2
    assert "'no-equals': expected KEY=VALUE" in capsys.readouterr().err
    assert main([*ws, "train", "--set", "model..x=1"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
