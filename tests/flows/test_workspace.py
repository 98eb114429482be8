"""A workspace refuses mistakes and moves: commands that read one refuse any other folder
(exit 2, nothing created), and a copied workspace is its own (MLflow's artifacts too)."""

from __future__ import annotations

import json
import shutil
import sqlite3

import pytest

from flows.cli import main

READERS = [
    ["query", "leaderboard"],
    ["query", "SELECT 1"],
    ["train", "--model", "physics", "-q"],
    ["evaluate"],
    ["export"],
    ["promote"],
    ["splits"],
    ["dataset", "build"],
    ["lake", "status"],
    ["lake", "optimize"],
    ["lake", "vacuum"],
    ["devices", "list"],
    ["benchmark", "--quick", "--suite", "accuracy", "--entry", "physics"],
    ["flow", "train"],
]


@pytest.mark.parametrize("argv", READERS, ids=lambda a: " ".join(a[:2]))
def test_a_command_that_reads_a_workspace_refuses_a_folder_that_is_not_one(argv, tmp_path, capsys):
    """A mistyped --workdir: before, `query leaderboard` built a whole empty workspace
    there and exited 0 (checked on the previous commit)."""
    missing, plain = tmp_path / "typo", tmp_path / "home"
    plain.mkdir()
    (plain / "notes.txt").write_text("mine")
    for where in (missing, plain):
        assert main(["--workdir", str(where), *argv]) == 2
        err = capsys.readouterr().err
        assert "dvse-workspace.json" in err and f"--workdir {where} init" in err
    assert not missing.exists()
    assert sorted(p.name for p in plain.iterdir()) == ["notes.txt"]  # nothing created


def test_init_makes_a_workspace_and_older_ones_are_adopted(tmp_path, capsys):
    ws = tmp_path / "ws"
    assert main(["--workdir", str(ws), "init"]) == 0
    assert "made" in capsys.readouterr().out and (ws / "dvse-workspace.json").is_file()
    assert main(["--workdir", str(ws), "query", "SELECT 1 AS x", "--format", "csv"]) == 0
    assert main(["--workdir", str(ws), "init"]) == 0
    assert "ready (it existed)" in capsys.readouterr().out
    old = tmp_path / "old"  # made before the marker: a lake and runs, no marker
    (old / "runs").mkdir(parents=True)
    assert main(["--workdir", str(old), "query", "SELECT 1 AS x", "--format", "csv"]) == 0
    assert (old / "dvse-workspace.json").is_file()


def _artifacts(root):
    return {
        str(p.relative_to(root)): p.stat().st_mtime_ns
        for p in (root / "mlartifacts").rglob("*")
        if p.is_file()
    }


@pytest.mark.slow
def test_a_copied_workspace_trains_into_itself_and_leaves_the_original_untouched(
    tmp_path, capsys, monkeypatch
):
    """MLflow's store keeps absolute artifact locations: before, training in a copy wrote
    its artifacts into the original's mlartifacts (checked on the previous commit)."""
    monkeypatch.delenv("DVSE_WORKDIR", raising=False)
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["--workdir", str(a), "simulate", "--drivers", "4", "--hours", "0.06", "-q"]) == 0
    assert main(["--workdir", str(a), "ingest", "-q", "--json"]) == 0
    assert main(["--workdir", str(a), "train", "--model", "physics", "-q"]) == 0
    before = _artifacts(a)
    assert before  # the run's config, history and weights
    shutil.copytree(a, b)
    assert main(["--workdir", str(b), "train", "--model", "physics", "-q"]) == 0
    capsys.readouterr()
    assert _artifacts(a) == before  # not one file added or touched
    new = set(_artifacts(b)) - set(before)
    assert new and any(p.endswith("config.json") for p in new)
    con = sqlite3.connect(b / "mlflow.db")
    uris = [u for (u,) in con.execute("SELECT artifact_uri FROM runs")]
    assert len(uris) == 2 and all(
        u.startswith((b / "mlartifacts").resolve().as_uri()) for u in uris
    )
    meta = [json.loads(p.read_text()) for p in (b / "runs").glob("*/config.json")]
    assert len(meta) == 2
