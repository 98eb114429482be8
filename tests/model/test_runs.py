"""Run folders: a run trained before the pre-outage calibration still loads, as the
paper's DVSE it was, one calibrated before the GNSS delay fit with its on-time calibration,
one from before the turn observer without it, and weights that do not fit their model are
a clear error."""

import json

import pytest
import torch

from model.networks import DVSE, DVSEConfig
from model.runs import RunPaths, load_model
from model.train import TrainConfig
from pipeline.errors import DvseError


def _run(tmp_path, train: dict, state: dict):
    paths = RunPaths(tmp_path / "run")
    paths.checkpoints.mkdir(parents=True)
    paths.config.write_text(json.dumps({"model": "dvse", "train": train}))
    torch.save({"model": state}, paths.best)
    return paths.root


def _before_calibration(model: DVSE) -> tuple[dict, dict]:
    """A config and weights as runs wrote them before: no ``calibrate``, no scaling."""
    train = TrainConfig().model_dump(mode="json")
    del train["model"]["calibrate"]
    state = {k: v for k, v in model.state_dict().items() if ".scale." not in k}
    return train, state


def test_a_run_from_before_the_calibration_loads_as_the_papers_dvse(tmp_path):
    old = DVSE(DVSEConfig(calibrate=False))
    with torch.no_grad():
        for p in old.parameters():
            p.add_(torch.randn(p.shape) * 0.05)
    model, _ = load_model(_run(tmp_path, *_before_calibration(old)))
    assert model.alignment is None and not model.cfg.calibrate
    x, v = torch.randn(2, 12, 39), torch.full((2, 1), 9.0)
    torch.testing.assert_close(model(x, v)["dv"], old(x, v)["dv"])


def test_a_calibrated_run_from_before_the_delay_fit_keeps_its_on_time_calibration(tmp_path):
    model = DVSE()
    train = TrainConfig().model_dump(mode="json")
    assert load_model(_run(tmp_path / "now", train, model.state_dict()))[0].alignment == (
        "calibrated"
    )
    del train["model"]["gnss_delay"], train["model"]["recent_offset"]  # as runs were before
    loaded, _ = load_model(_run(tmp_path / "before", train, model.state_dict()))
    assert loaded.alignment == "calibrated_on_time_flat_offset"
    assert not (loaded.cfg.gnss_delay or loaded.cfg.recent_offset)


def test_a_run_from_before_the_turn_observer_is_evaluated_without_it(tmp_path):
    model = DVSE()
    train = TrainConfig().model_dump(mode="json")
    assert load_model(_run(tmp_path / "now", train, model.state_dict()))[0].turns is not None
    del train["model"]["turns"]  # as runs were before 2026-12-15
    loaded, _ = load_model(_run(tmp_path / "before", train, model.state_dict()))
    assert loaded.turns is None and not loaded.cfg.turns.use


def test_weights_that_do_not_fit_are_a_clear_error(tmp_path):
    train, state = _before_calibration(DVSE(DVSEConfig(calibrate=False)))
    state.pop(next(k for k in state if k.startswith("mtn.")))
    with pytest.raises(DvseError, match="do not fit"):
        load_model(_run(tmp_path, train, state))
