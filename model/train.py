"""Training (paper, section 7.2.2): Adam, cosine annealing, early stopping on validation,
an exponential moving average of the weights, AMP on CUDA, gradient clipping that fails
loudly on non-finite values; seeded and resumable from its last checkpoint.

Checkpoints (``<dir>/last.pt`` every epoch, ``<dir>/best.pt`` for the best validation
loss of the EMA weights) hold the model, EMA, optimiser, scheduler, random states and
history, written atomically: a run killed at any point resumes from its last epoch and
ends exactly where an uninterrupted run would.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch.optim.swa_utils import AveragedModel
from torch.utils.data import DataLoader, Dataset

from model.augment import augment, rotate_raw
from model.baselines.aiimu import AIIMUConfig
from model.baselines.deeptrack import DeepTrackConfig
from model.baselines.deepvip import DeepVIPConfig
from model.baselines.vetorch import VeTorchConfig
from model.losses import LossConfig, dvse_loss
from model.networks import DVSEConfig, n_parameters
from model.progress import Progress
from model.uncertainty import spread_nll
from model.zoo import build_model
from pipeline import atomic
from pipeline.constants import MODEL_NAMES
from pipeline.errors import BadValue, DvseError

# The sim + real mix (docs/datasets.md): each training window of a real labelled drive
# (any drive the simulator did not make) counts twice per epoch.
REAL_REPEAT = 2
# Model selection where the validation split holds real drives: their loss is scored apart
# (val_real_*) and weighs nothing by default. Weighed half (real_selected, benchmark
# 20261218-011433-a74f77), the 10 s windows of the three real validation drives (KITTI
# drives of 30-60 s) kept epochs 2-4 and cost the held-out outages: the simulator at 60 s
# 3.01 against 2.76 m/s, the held-out phones at 30 s 2.05 against 1.91 (docs/datasets.md).
REAL_VAL_WEIGHT = 0.0


class TrainingDiverged(DvseError):
    """Non-finite loss or gradients: stopping beats training on garbage."""


class FinetuneConfig(BaseModel):
    """A second stage on the lake's real drives alone, from the first stage's best
    weights (input scaling kept), selected on the real validation windows."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    epochs: int = Field(20, ge=1)
    lr: float = Field(3e-4, gt=0)
    batch_size: int = Field(64, ge=1, description="real drives are few: more, smaller steps")
    patience: int = Field(5, ge=1)


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arch: Literal[MODEL_NAMES] = Field("dvse", description="model to train (model.zoo)")
    model: DVSEConfig = Field(default_factory=DVSEConfig)
    deeptrack: DeepTrackConfig = Field(default_factory=DeepTrackConfig)
    vetorch: VeTorchConfig = Field(default_factory=VeTorchConfig)
    aiimu: AIIMUConfig = Field(default_factory=AIIMUConfig)
    deepvip: DeepVIPConfig = Field(default_factory=DeepVIPConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    lr: float = Field(1e-3, gt=0)
    batch_size: int = Field(512, ge=1)
    epochs: int = Field(30, ge=1)
    patience: int = Field(5, ge=1, description="epochs without validation gain before stopping")
    ema_decay: float = Field(
        0.99,
        ge=0,
        lt=1,
        description="EMA of weights, per step, warmed up as min(decay, (1 + n) / (10 + n))",
    )
    clip_norm: float = Field(1.0, gt=0)
    augment: bool | None = Field(
        None,
        description="random SO(3) rotation per window (ablation); default on for the "
        "paper's DVSE, off for the baselines and the calibrated DVSE, whose premise is a "
        "known frame (a calibration from rotated inputs finds the same frame)",
    )
    real_repeat: int = Field(
        REAL_REPEAT,
        ge=0,
        description="times each training window of a real trajectory (any the simulator did "
        "not make: in the train split, or ingested `--training-only`) appears per epoch, "
        "which sets the real share of an epoch (0: none, the simulator only); a cap on "
        "training windows subsamples the simulated ones only",
    )
    real_val_weight: float = Field(
        REAL_VAL_WEIGHT,
        ge=0,
        le=1,
        description="weight of the real validation windows' loss in model selection (early "
        "stopping, the best epoch) where the validation split has real drives; the "
        "simulated ones weigh the rest (0, the default: the simulator's alone, the real "
        "ones scored apart; docs/datasets.md says why)",
    )
    finetune: FinetuneConfig | None = Field(
        None,
        description="after training, a second stage on the real training windows alone "
        "(e.g. with real_repeat=0: the simulator, then the crowd's drives)",
    )
    calibrated: bool = Field(
        False,
        description="a baseline's inputs in DVSE's pre-outage calibrated frame "
        "(model.baselines.alignment, from each window's context: rotation, forward scale and "
        "offset) instead of its own PCA or world frame, so that a table can tell what the "
        "networks buy from what the calibration buys; DVSE's own is model.calibrate",
    )
    seed: int = Field(0, ge=0)
    device: str = Field("auto", description="auto: CUDA if present, else CPU")

    @model_validator(mode="after")
    def _calibrated_is_for_baselines(self) -> TrainConfig:
        if self.calibrated and self.arch == "dvse":
            raise ValueError(
                "calibrated is for the baselines; DVSE's calibration is model.calibrate"
            )
        return self

    @property
    def augments_by_default(self) -> bool:
        """Only the paper's (uncalibrated) DVSE augments unless told otherwise."""
        return self.arch == "dvse" and not self.model.calibrate

    @property
    def augments(self) -> bool:
        return self.augment if self.augment is not None else self.augments_by_default

    @property
    def matches_by_default(self) -> bool:
        """All but the calibrated DVSE match the GNSS delay in the loss unless told
        otherwise (model.losses: the calibration fits the delay in the context)."""
        return not (self.arch == "dvse" and self.model.calibrate)

    @property
    def loss_config(self) -> LossConfig:
        """``loss`` with its matching decided (:attr:`matches_by_default` where unset)."""
        if self.loss.matching is not None:
            return self.loss
        return self.loss.model_copy(update={"matching": self.matches_by_default})

    @classmethod
    def layered(cls, *layers: dict) -> TrainConfig:
        """The config that ``layers`` give applied in order, later ones winning and nested
        tables merged (a file, then ``--set`` overrides, then flags): the one way every
        caller (CLI, flows, benchmark) builds a config. Invalid fields are one
        :class:`DvseError` naming each."""
        from pydantic import ValidationError

        data: dict = {}
        for layer in layers:
            data = merged(data, layer)
        try:
            return cls(**data)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()
            )
            raise BadValue(f"invalid training config: {problems}") from None


def merged(base: dict, extra: dict) -> dict:
    """``extra`` over ``base``: nested dicts merged key by key, anything else replaced."""
    out = dict(base)
    for k, v in extra.items():
        out[k] = merged(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


@dataclass
class TrainResult:
    model: torch.nn.Module  # the EMA weights of the best epoch
    best_val: float
    epochs_run: int
    stopped_early: bool
    history: list[dict] = field(default_factory=list)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _batch_inputs(
    batch: dict,
    cfg: TrainConfig,
    gen: torch.Generator | None,
    train: bool,
    device: torch.device,
    uses_raw: bool,
) -> tuple[dict, torch.Tensor]:
    """Model inputs ``{features, v_r[, raw]}`` on ``device`` and the ``dv`` labels."""
    raw, features = batch["raw"], batch["features"]
    if train and cfg.augments:
        features, R = augment(raw.to(torch.float64), gen)
        raw = rotate_raw(raw, R)
    inputs = {"features": features.to(device), "v_r": batch["v_r"].to(device)}
    if uses_raw:
        inputs["raw"] = raw.to(torch.float32).to(device)
    return inputs, batch["dv"].to(device)


def _evaluate(
    model: torch.nn.Module, loader: DataLoader, cfg: TrainConfig, device: torch.device
) -> dict[str, float]:
    model.eval()
    total, mae, nll, n, seconds = 0.0, 0.0, 0.0, 0, 0
    with torch.no_grad():
        for batch in loader:
            inputs, dv = _batch_inputs(batch, cfg, None, False, device, model.uses_raw)
            out = model(**inputs)
            loss, _ = dvse_loss(out["dv"], dv, cfg.loss_config, out.get("turn"))
            total += float(loss) * dv.shape[0]
            mae += float((out["dv"].cumsum(1) - dv.cumsum(1)).abs().mean()) * dv.shape[0]
            if "sigma" in out:
                nll += float(spread_nll(out["dv"], dv, out["sigma"], out["beta"])) * dv.shape[0]
            n += dv.shape[0]
            seconds = dv.shape[1]
    # stable name: the window length says the horizon (cumulative speed error from V_r);
    # val_loss, which selects the epoch, is the speed's loss alone
    metrics = {"val_loss": total / max(n, 1), f"val_vel_mae_{seconds}s": mae / max(n, 1)}
    if getattr(model, "spread", None) is not None:
        metrics["val_spread_nll"] = nll / max(n, 1)
    return metrics


def _validation(
    model: torch.nn.Module,
    loader: DataLoader,
    real: DataLoader | None,
    cfg: TrainConfig,
    device: torch.device,
) -> dict[str, float]:
    """The validation metrics (``val_*``; the real drives' apart as ``val_real_*``) and
    ``val_select``, the loss that selects the epoch: ``val_loss`` blended with
    ``val_real_loss`` by ``cfg.real_val_weight`` where there are real windows."""
    metrics = _evaluate(model, loader, cfg, device)
    metrics["val_select"] = metrics["val_loss"]
    if real is not None:
        of_real = _evaluate(model, real, cfg, device)
        metrics |= {f"val_real_{k.removeprefix('val_')}": v for k, v in of_real.items()}
        w = cfg.real_val_weight
        metrics["val_select"] = (1 - w) * metrics["val_loss"] + w * of_real["val_loss"]
    return metrics


def train(
    cfg: TrainConfig,
    train_ds: Dataset,
    val_ds: Dataset,
    checkpoint_dir: Path,
    resume: bool = True,
    on_epoch: Callable[[dict], None] | None = None,
    real_val_ds: Dataset | None = None,
    init: dict | None = None,
    progress: Progress | None = None,
) -> TrainResult:
    """Train ``cfg`` on ``train_ds``; the epoch kept is the one of least validation
    loss, ``val_ds``'s, blended with ``real_val_ds``'s (real drives) by
    ``cfg.real_val_weight`` where that has windows. ``init``: a state dict to start from
    (a finetuning stage) instead of fresh weights and input scaling. ``progress``
    (model.progress): stage ``"epoch"``, ``cfg.epochs`` of them, reported after each
    epoch's ``on_epoch`` (an early stop ends it short)."""
    device = _device(cfg.device)
    torch.manual_seed(cfg.seed)
    model = build_model(cfg).to(device)
    if init is not None:
        model.load_state_dict(init)
    if n_parameters(model) == 0:  # physics: nothing to learn, scored on val all the same
        return _untrained(model, cfg, val_ds, checkpoint_dir, device, real_val_ds)
    ema = AveragedModel(model, avg_fn=_ema(cfg.ema_decay))
    groups = _clip_groups(model)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
    use_amp = device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    loader_gen = torch.Generator().manual_seed(cfg.seed)
    aug_gen = torch.Generator().manual_seed(cfg.seed + 1)
    state = {"epoch": 0, "best_val": math.inf, "bad_epochs": 0, "history": []}

    last = checkpoint_dir / "last.pt"
    if resume and last.exists():
        ck = torch.load(last, map_location=device, weights_only=False)
        model.load_state_dict(ck["model"])
        ema.load_state_dict(ck["ema"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        scaler.load_state_dict(ck["scaler"])
        loader_gen.set_state(ck["loader_gen"])
        aug_gen.set_state(ck["aug_gen"])
        torch.set_rng_state(ck["torch_rng"])
        state = ck["state"]

    train_loader = DataLoader(
        train_ds, batch_size=cfg.batch_size, shuffle=True, generator=loader_gen, drop_last=False
    )
    if state["epoch"] == 0 and init is None and hasattr(model, "fit_inputs"):
        model.fit_inputs(_input_sample(train_ds, cfg, device, model.uses_raw))
        ema.module.load_state_dict(model.state_dict())
    val_loader = DataLoader(val_ds, batch_size=cfg.batch_size)
    real_loader = DataLoader(real_val_ds, cfg.batch_size) if real_val_ds else None
    stopped = state.get("stopped_early", False)  # resumed after it stopped: stays stopped
    if progress is not None and not stopped:
        progress("epoch", state["epoch"], cfg.epochs)
    while state["epoch"] < cfg.epochs and not stopped:
        model.train()
        running, seen = 0.0, 0
        for step, batch in enumerate(train_loader):
            inputs, dv = _batch_inputs(batch, cfg, aug_gen, True, device, model.uses_raw)
            with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=use_amp):
                out = model(**inputs)
                loss, _ = dvse_loss(out["dv"].float(), dv, cfg.loss_config, out.get("turn"))
                objective = loss
                if "sigma" in out:  # reaches the spread head only (model.uncertainty)
                    nll = spread_nll(
                        out["dv"].float(), dv, out["sigma"].float(), out["beta"].float()
                    )
                    objective = loss + cfg.loss.spread * nll
            if not torch.isfinite(objective.detach()):
                raise TrainingDiverged(
                    f"epoch {state['epoch'] + 1} step {step}: loss is "
                    f"{objective.item()} (check inputs for NaN, or lower lr)"
                )
            opt.zero_grad(set_to_none=True)
            scaler.scale(objective).backward()
            scaler.unscale_(opt)
            try:
                # clipped apart: the speed's gradients are clipped as without the spread
                for group in groups:
                    torch.nn.utils.clip_grad_norm_(group, cfg.clip_norm, error_if_nonfinite=True)
            except RuntimeError as exc:
                raise TrainingDiverged(
                    f"epoch {state['epoch'] + 1} step {step}: non-finite gradient norm ({exc})"
                ) from None
            scaler.step(opt)
            scaler.update()
            ema.update_parameters(model)
            running += loss.item() * dv.shape[0]
            seen += dv.shape[0]
        lr = opt.param_groups[0]["lr"]  # this epoch's: after the step, the next one's
        sched.step()
        state["epoch"] += 1
        metrics = {
            "epoch": state["epoch"],
            "train_loss": running / max(seen, 1),
            "lr": lr,
            **_validation(ema.module, val_loader, real_loader, cfg, device),
        }
        state["history"].append(metrics)
        if metrics["val_select"] < state["best_val"]:
            state["best_val"], state["bad_epochs"] = metrics["val_select"], 0
            _save(
                checkpoint_dir / "best.pt",
                {"model": ema.module.state_dict(), "config": cfg.model_dump(), "metrics": metrics},
            )
        else:
            state["bad_epochs"] += 1
        stopped = state["bad_epochs"] >= cfg.patience
        state["stopped_early"] = stopped
        _save(
            last,
            {
                "model": model.state_dict(),
                "ema": ema.state_dict(),
                "opt": opt.state_dict(),
                "sched": sched.state_dict(),
                "scaler": scaler.state_dict(),
                "loader_gen": loader_gen.get_state(),
                "aug_gen": aug_gen.get_state(),
                "torch_rng": torch.get_rng_state(),
                "state": state,
            },
        )
        if on_epoch:
            on_epoch(metrics)
        if progress is not None:
            progress("epoch", state["epoch"], cfg.epochs)
    best = build_model(cfg)
    best.load_state_dict(
        torch.load(checkpoint_dir / "best.pt", map_location="cpu", weights_only=False)["model"]
    )
    return TrainResult(
        best.eval(),
        state["best_val"],
        state["epoch"],
        state.get("stopped_early", False),
        state["history"],
    )


def _clip_groups(model: torch.nn.Module) -> list[list[torch.nn.Parameter]]:
    """The parameters clipped together: the speed's, and the spread head's apart."""
    named = list(model.named_parameters())
    speed = [p for n, p in named if not n.startswith("spread.")]
    spread = [p for n, p in named if n.startswith("spread.")]
    return [g for g in (speed, spread) if g]


def _input_sample(
    ds: Dataset, cfg: TrainConfig, device: torch.device, uses_raw: bool, n: int = 2048
) -> torch.Tensor:
    """Per-second inputs of up to ``n`` training windows (seeded, augmented as training
    is), for the model's input scaling."""
    gen = torch.Generator().manual_seed(cfg.seed + 2)
    idx = torch.randperm(len(ds), generator=gen)[:n].tolist()
    loader = DataLoader(torch.utils.data.Subset(ds, idx), batch_size=cfg.batch_size)
    parts = [_batch_inputs(b, cfg, gen, True, device, uses_raw)[0]["features"] for b in loader]
    return torch.cat(parts)


def _ema(decay: float):
    """EMA with warm-up (as TensorFlow's ExponentialMovingAverage with ``num_updates``):
    early averages follow training instead of staying near the random initial weights,
    which matters for short runs (a demo, a quick benchmark)."""

    def avg(averaged: torch.Tensor, current: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        d = min(decay, (1.0 + float(n)) / (10.0 + float(n)))
        return d * averaged + (1.0 - d) * current

    return avg


def _untrained(
    model: torch.nn.Module,
    cfg: TrainConfig,
    val_ds: Dataset,
    checkpoint_dir: Path,
    device,
    real_val_ds: Dataset | None = None,
) -> TrainResult:
    real = DataLoader(real_val_ds, cfg.batch_size) if real_val_ds else None
    metrics = {
        "epoch": 0,
        **_validation(model, DataLoader(val_ds, cfg.batch_size), real, cfg, device),
    }
    _save(
        checkpoint_dir / "best.pt",
        {"model": model.state_dict(), "config": cfg.model_dump(), "metrics": metrics},
    )
    return TrainResult(model.cpu().eval(), metrics["val_select"], 0, False, [metrics])


def _save(path: Path, obj: dict) -> None:
    with atomic.file(path) as tmp:
        torch.save(obj, tmp)
