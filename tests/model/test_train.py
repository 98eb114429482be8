"""Training mechanics: it learns, it resumes exactly, it refuses to train on garbage."""

import pytest
import torch
from torch.utils.data import Dataset

from model.networks import DVSEConfig, MTNConfig, NoiseNetConfig
from model.train import TrainConfig, TrainingDiverged, train

SMALL = DVSEConfig(
    noise=NoiseNetConfig(embed=8, gru_hidden=(8, 8), head=8), mtn=MTNConfig(channels=8, fc=8)
)


class Windows(Dataset):
    """Windows whose forward speed change is the phone's x pre-integration plus noise (a
    model starting from R = identity, forward = y, has to learn it)."""

    def __init__(self, n: int, seed: int, nan: bool = False) -> None:
        g = torch.Generator().manual_seed(seed)
        self.raw = torch.randn(n, 10, 20, 6, generator=g)
        self.raw[..., 2] += 9.81
        from model.features import per_second_torch

        self.features = per_second_torch(self.raw.double()).float()
        self.dv = self.features[..., 36] + 0.05 * torch.randn(n, 10, generator=g)
        self.v_r = torch.rand(n, 1, generator=g) * 20
        if nan:
            self.features[3, 4, 0] = float("nan")

    def __len__(self):
        return len(self.dv)

    def __getitem__(self, i):
        return {
            "raw": self.raw[i],
            "features": self.features[i],
            "dv": self.dv[i],
            "v_r": self.v_r[i],
        }


def _cfg(**kw):
    base = dict(model=SMALL, batch_size=32, epochs=4, augment=False, lr=3e-3, patience=10)
    return TrainConfig(**{**base, **kw})


def test_training_reduces_the_validation_loss(tmp_path):
    res = train(_cfg(epochs=8, batch_size=16), Windows(256, 0), Windows(64, 1), tmp_path / "ck")
    h = res.history
    assert res.epochs_run == 8 and len(h) == 8
    assert h[-1]["val_loss"] < 0.5 * h[0]["val_loss"], [x["val_loss"] for x in h]
    assert h[-1]["lr"] < h[0]["lr"]  # cosine annealing
    # each epoch's own rate: the first is the configured one, the last not yet 0 (before,
    # the history had the next epoch's: 0.00e+00 after the last)
    assert h[0]["lr"] == 3e-3 and h[-1]["lr"] > 0
    assert (tmp_path / "ck" / "best.pt").exists() and res.best_val == min(x["val_loss"] for x in h)


def test_resume_ends_exactly_where_an_uninterrupted_run_ends(tmp_path):
    data, val = Windows(128, 2), Windows(32, 3)
    cfg = _cfg(epochs=3, augment=True)
    straight = train(cfg, data, val, tmp_path / "a")

    def kill(metrics):
        if metrics["epoch"] == 1:
            raise KeyboardInterrupt  # killed after the first epoch's checkpoint

    with pytest.raises(KeyboardInterrupt):
        train(cfg, data, val, tmp_path / "b", on_epoch=kill)
    resumed = train(cfg, data, val, tmp_path / "b")
    assert [h["val_loss"] for h in resumed.history] == [h["val_loss"] for h in straight.history]
    for a, b in zip(
        straight.model.state_dict().values(), resumed.model.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_non_finite_inputs_fail_loudly(tmp_path):
    with pytest.raises(TrainingDiverged, match="epoch 1 step"):
        train(_cfg(), Windows(64, 4, nan=True), Windows(16, 5), tmp_path / "ck")


def test_early_stopping(tmp_path):
    res = train(
        _cfg(epochs=50, patience=2, lr=1e-9), Windows(64, 6), Windows(32, 7), tmp_path / "ck"
    )
    assert res.stopped_early and res.epochs_run < 50


def test_the_pose_prior_keeps_the_mtn_near_the_calibrated_frame(tmp_path):
    """These windows want a 90° turn (forward is the phone's x, the MTN starts at y): the
    prior's weight is what the turn costs, so with it the trained MTN turns less."""
    val = Windows(64, 1)
    batch = {"features": val.features, "v_r": val.v_r}
    turns = []
    for prior in (0.0, 1.0):
        cfg = _cfg(epochs=6, batch_size=16, loss={"pose_prior": prior})
        res = train(cfg, Windows(256, 0), val, tmp_path / f"ck{prior}")
        with torch.no_grad():
            turns.append(float(res.model(**batch)["turn"].mean()))
    assert turns[1] < 0.5 * turns[0], turns


def test_only_the_calibrated_dvse_leaves_the_loss_matching_out_by_default():
    from model.zoo import model_name

    dvse = TrainConfig()
    assert dvse.model.calibrate and dvse.loss.matching is None
    assert dvse.loss_config.matching is False and model_name(dvse) == "dvse"
    paper = TrainConfig.layered({"model": {"calibrate": False}})
    assert paper.loss_config.matching is True and model_name(paper) == "dvse[uncalibrated]"
    assert TrainConfig(arch="deeptrack").loss_config.matching is True
    matched = TrainConfig.layered({"loss": {"matching": True}})
    assert matched.loss_config.matching is True and model_name(matched) == "dvse[matching]"
    off = TrainConfig.layered({"model": {"calibrate": False}, "loss": {"matching": False}})
    assert model_name(off) == "dvse[uncalibrated][no_matching]"


def test_real_validation_windows_are_scored_apart_and_weigh_in_the_selection(tmp_path):
    """The epoch kept is the least of val_select, the blend of the simulated and the real
    validation losses by real_val_weight: with weight 1 the real windows' loss alone,
    with 0 the simulated ones' (as without real windows)."""
    data, sim_val, real_val = Windows(128, 8), Windows(32, 9), Windows(32, 10)
    for w in (0.0, 0.5, 1.0):
        res = train(
            _cfg(epochs=3, real_val_weight=w),
            data,
            sim_val,
            tmp_path / f"w{w}",
            real_val_ds=real_val,
        )
        for m in res.history:
            assert m["val_select"] == pytest.approx(
                (1 - w) * m["val_loss"] + w * m["val_real_loss"]
            )
            assert "val_real_vel_mae_10s" in m
        assert res.best_val == min(m["val_select"] for m in res.history)
    alone = train(_cfg(epochs=3), data, sim_val, tmp_path / "alone")
    assert all(m["val_select"] == m["val_loss"] and "val_real_loss" not in m for m in alone.history)


def test_init_starts_from_given_weights_and_keeps_their_input_scaling(tmp_path):
    """A finetuning stage (model.runs.finetune): the first epoch's validation is
    near the given model's, not a fresh one's, and fit_inputs does not rescale."""
    data, val = Windows(256, 0), Windows(64, 1)
    first = train(_cfg(epochs=6, batch_size=16), data, val, tmp_path / "a")
    init = first.model.state_dict()
    again = train(_cfg(epochs=1, lr=1e-9), Windows(64, 11), val, tmp_path / "b", init=init)
    fresh = train(_cfg(epochs=1, lr=1e-9), Windows(64, 11), val, tmp_path / "c")
    assert again.history[0]["val_loss"] < 0.5 * fresh.history[0]["val_loss"]
    scale = [k for k in init if ".scale." in k]
    assert scale and all(torch.equal(again.model.state_dict()[k], init[k]) for k in scale)


def test_training_reports_each_epoch_after_its_metrics(tmp_path):
    """``progress("epoch", n, N)`` from 0 to N, each after the epoch's ``on_epoch``: the
    CLI's line has both (before, nothing said how many epochs were left)."""
    from tests.conftest import ProgressLog

    log, seen = ProgressLog(), []
    train(
        _cfg(epochs=3),
        Windows(64, 0),
        Windows(32, 1),
        tmp_path / "ck",
        on_epoch=lambda m: seen.append((m["epoch"], len(log.calls))),
        progress=log,
    )
    assert log.stages() == ["epoch"]
    assert log.calls == [("epoch", n, 3) for n in range(4)]
    assert seen == [(1, 1), (2, 2), (3, 3)]  # epoch n's metrics, then its count
