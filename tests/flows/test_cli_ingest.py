"""dvse ingest and dvse query as a user runs them."""

import json

from flows.cli import main


def test_ingest_then_query_in_every_format(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert (
        main(["simulate", "--drivers", "2", "--hours", "0.04", "--format", "mixed", "-q", "--json"])
        == 0
    )
    capsys.readouterr()
    (tmp_path / "ws" / "inbox" / "broken.txt").write_text("hello\n")
    assert main(["ingest", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["counts"] == {"ingested": 2, "quarantined": 1}
    bad = next(u for u in out["uploads"] if u["upload"] == "broken.txt")
    assert bad["reason_code"] == "unknown_format" and "supported" in bad["reason"]
    assert main(["ingest", "--json"]) == 0  # again: all duplicates
    assert json.loads(capsys.readouterr().out)["counts"] == {"duplicate": 3}

    sql = "SELECT status, count(*) AS n FROM uploads GROUP BY 1 ORDER BY 1"
    assert main(["query", sql, "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out) == [
        {"status": "ingested", "n": 2},
        {"status": "quarantined", "n": 1},
    ]
    assert main(["query", sql, "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["status,n", "ingested,2", "quarantined,1"]
    assert main(["query", "SELECT count(*) AS trajectories FROM trajectories"]) == 0
    assert "trajectories" in capsys.readouterr().out


def test_query_errors_are_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["query", "SELECT nope FROM uploads"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("dvse: error: query failed") and len(err.splitlines()) == 1


def test_ingest_missing_path_is_a_usage_error(tmp_path, capsys):
    assert main(["ingest", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
