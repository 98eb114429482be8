"""Progress of the long commands (train, evaluate, export, promote, benchmark): n/N and an
ETA on stderr, plain lines where stderr is no terminal (no escape codes), stdout left to
the results (``--json`` parses). Before, these commands said nothing until done, and
`dvse train` printed ``lr 1.00e-03`` style rates and no count of epochs."""

from __future__ import annotations

import json
import re

import pytest

from flows.cli import main

# one worker sets the module's workspace up once (`--dist loadgroup`): split over two,
# each would make its own
pytestmark = pytest.mark.xdist_group("cli_progress")

ESC = "\x1b"
SMALL = [  # a DVSE of a few hundred weights: the training is not what is tested
    "--set",
    "model.noise.embed=8",
    "--set",
    "model.noise.gru_hidden=[8]",
    "--set",
    "model.mtn.channels=8",
    "--set",
    "batch_size=256",
    "--set",
    "lr=1e-3",
]
SHORT = ["--min-context", "10", "--max-context", "10"]  # short streams: a quick evaluation


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_plain_lines_every_tenth_and_at_the_end_with_an_eta(capsys):
    from flows.cli.progress import Reporter

    clock = Clock()
    with Reporter("job", clock=clock) as progress:
        progress("slow: step", 0, 100)
        for n in range(1, 101):
            clock.t += 1.0
            progress("slow: step", n, 100)
        for n in range(1, 51):  # fast: no second between reports, the end line alone
            progress("fast: step", n, 50)
        clock.t += 3.0
        progress("epoch", 1, 2, note="train_loss 0.5000")
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert lines[0] == "job: slow: step 10/100 (10 %, 0:00:10, ETA 0:01:30)"
    assert lines[8] == "job: slow: step 90/100 (90 %, 0:01:30, ETA 0:00:10)"
    assert lines[9] == "job: slow: step 100/100 (0:01:40)"
    assert lines[10] == "job: fast: step 50/50 (0:00:00)"
    # a note is always shown, after its stage's count (the stage began where the last ended)
    assert lines[11] == "job: epoch 1/2 (50 %, 0:00:03, ETA 0:00:03)  train_loss 0.5000"
    assert len(lines) == 12 and ESC not in err


def test_quiet_says_nothing_and_a_logger_gets_the_plain_lines(capsys):
    from flows.cli.progress import Reporter

    with Reporter("job", quiet=True) as progress:
        progress("stage", 1, 1)
    said: list[str] = []
    with Reporter("job", write=said.append) as progress:
        progress("stage", 1, 1)
    assert capsys.readouterr().err == "" and said == ["job: stage 1/1 (0:00:00)"]


def test_a_terminal_gets_a_live_bar(monkeypatch, capsys):
    from flows.cli.progress import Reporter

    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # rich: stderr is a terminal
    with Reporter("job") as progress:
        assert progress.live
        progress("stage: step", 0, 3)
        progress("stage: step", 3, 3, note="a note")
    err = capsys.readouterr().err
    assert "job: stage: step" in err and "3/3" in err and "job: stage: step 3/3  a note" in err


def _workspace(tmp_path_factory, fleet):
    ws = tmp_path_factory.mktemp("progress") / "ws"
    assert main(["--workdir", str(ws), "ingest", str(fleet), "-q", "--json"]) == 0
    return ws


@pytest.fixture(scope="module")
def trained(tmp_path_factory, fleet):
    """A workspace of the session's small fleet and a DVSE trained on it for 2 epochs
    (a small one), with what `dvse train` printed."""
    import contextlib
    import io

    ws = _workspace(tmp_path_factory, fleet)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["--workdir", str(ws), "train", "--epochs", "2", *SMALL])
    assert code == 0, err.getvalue()
    return ws, out.getvalue(), err.getvalue()


def test_train_prints_each_epoch_with_its_count_eta_and_rate(trained):
    _, out, err = trained
    lines = [x for x in err.splitlines() if x.startswith("train: epoch")]
    assert len(lines) == 2 and ESC not in err
    assert re.match(
        r"train: epoch 1/2 \(50 %, \d:\d\d:\d\d, ETA \d:\d\d:\d\d\)  train_loss ", lines[0]
    )
    assert lines[1].startswith("train: epoch 2/2 (")
    # each epoch's own rate, cosine annealed: 1e-3, then half of it (before: 1.00e-03)
    assert lines[0].endswith("lr 1.0e-03") and lines[1].endswith("lr 5.0e-04")
    assert "val_vel_mae_10s" in lines[0] and "val_loss" in lines[0]
    assert out.startswith("data: ") and "run " in out and "epoch" not in out


def test_evaluate_reports_every_stage_and_its_json_still_parses(trained, capsys):
    ws = trained[0]
    capsys.readouterr()
    assert main(["--workdir", str(ws), "evaluate", "--json", *SHORT]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)  # stdout: the JSON alone
    assert data["scores"]["constant_speed"]["gnss"]
    err = captured.err
    assert ESC not in err
    n30 = data["protocol"]["windows_30s"]
    scores = "scores of dvse, constant_speed, true_pose_integration: reference 2/2"
    for line in (
        "evaluate: 30 s windows: trajectory ",
        f"evaluate: 30 s outages, dvse streamed: window {n30}/{n30} (",
        f"evaluate: 30 s {scores}",
        f"evaluate: 60 s {scores}",
        "evaluate: error CDFs: reference 2/2",
        "evaluate: MLflow logging 1/1",
    ):
        assert line in err, (line, err)


def test_export_and_promote_report_each_stage(trained, capsys):
    ws = trained[0]
    capsys.readouterr()
    assert main(["--workdir", str(ws), "export"]) == 0
    captured = capsys.readouterr()
    err = captured.err
    assert ESC not in err and "model.onnx:" in captured.out
    for line in (
        "export: ONNX export 1/1",
        "export: ONNX vs PyTorch: window 5/5",
        "export: ONNX latency 1/1",
        "export: step export 1/1",
        "export: step closed loop on ONNX Runtime: second ",
        "export: step closed loop on PyTorch: second ",
        "export: step peak memory 1/1",
        "export: MLflow logging 1/1",
    ):
        assert line in err, (line, err)
    seconds = re.search(r"over (\d+) s closed loop", captured.out).group(1)
    assert f"step closed loop on PyTorch: second {seconds}/{seconds} (" in err
    assert main(["--workdir", str(ws), "promote"]) == 0  # exported already: registers
    captured = capsys.readouterr()
    assert "promote: MLflow registry 1/1" in captured.err and "champion" in captured.out


def test_benchmark_counts_its_trainings_with_the_one_starting(tmp_path, monkeypatch, capsys):
    """The benchmark's [n/N] and ETA were its own (flows/services.py); now the house
    reporter's, from ``on_entry(done, total, what)``."""
    from flows import services

    def fake(settings, cfg, on_entry=None, execute=None):
        for n, what in enumerate(("accuracy/physics seed 0 (trajectory split)", "x/y seed 0")):
            on_entry(n, 2, what)
        on_entry(2, 2, "")
        return services.BenchmarkReport("b1", tmp_path / "b1", [], "the tables")

    monkeypatch.setattr(services, "tracked_benchmark", fake)
    ws = tmp_path / "ws"
    assert main(["--workdir", str(ws), "init"]) == 0
    capsys.readouterr()
    assert main(["--workdir", str(ws), "benchmark", "--quick", "--suite", "accuracy"]) == 0
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert lines[0] == (
        "benchmark: trainings 0/2 (0 %, 0:00:00, ETA ?)  next: "
        "accuracy/physics seed 0 (trajectory split)"
    )
    assert (
        lines[1].startswith("benchmark: trainings 1/2 (50 %, ") and "next: x/y seed 0" in lines[1]
    )
    assert lines[2].startswith("benchmark: trainings 2/2 (") and len(lines) == 3
    assert captured.out.startswith("the tables")
