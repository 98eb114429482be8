"""Every model the platform trains, by name: DVSE and the baselines of model.baselines.

Each model is an ``nn.Module`` with ``forward(features, v_r, raw=None) -> {"dv", "v"}``
over per-second windows and class attributes the harness reads: ``alignment`` (``None``,
or the kind of model.baselines.alignment its inputs go through first: ``pca``, ``world``),
``uses_raw`` (it also reads the resampled raw samples) and, for graphs that unroll a loop
over time, ``export_seconds``.
"""

from __future__ import annotations

from torch import nn

from model.baselines.aiimu import AIIMU
from model.baselines.deeptrack import DeepTrack
from model.baselines.deepvip import DeepVIP
from model.baselines.physics import Physics
from model.baselines.vetorch import VeTorch
from model.networks import DVSE
from pipeline.constants import MODEL_NAMES

ARCHS = MODEL_NAMES  # pipeline.constants owns the names; build_model maps each


def build_model(cfg) -> nn.Module:
    """The untrained model a ``TrainConfig`` describes (a baseline with ``calibrated``
    reads DVSE's pre-outage calibrated frame instead of its own)."""
    if cfg.arch == "dvse":
        return DVSE(cfg.model)
    model = _baseline(cfg)
    if cfg.calibrated:
        model.alignment = "calibrated"
    return model


def _baseline(cfg) -> nn.Module:
    if cfg.arch == "physics":
        return Physics()
    if cfg.arch == "deeptrack":
        return DeepTrack(cfg.deeptrack)
    if cfg.arch == "vetorch":
        return VeTorch(cfg.vetorch)
    if cfg.arch == "aiimu":
        return AIIMU(cfg.aiimu)
    if cfg.arch == "deepvip":
        return DeepVIP(cfg.deepvip)
    raise ValueError(f"arch {cfg.arch!r}: expected one of {', '.join(ARCHS)}")


def model_name(cfg) -> str:
    """How results name the model: the arch, with DVSE's variant or ablation if any."""
    if cfg.arch != "dvse":
        return cfg.arch + ("[calibrated]" if cfg.calibrated else "")
    tags = []
    if not cfg.model.calibrate:
        tags.append("uncalibrated")
    else:
        if not cfg.model.gnss_delay:
            tags.append("gnss_on_time")
        if not cfg.model.recent_offset:
            tags.append("flat_offset")
        if not cfg.model.turns.use:
            tags.append("no_turns")
    if cfg.model.use_noise and not cfg.model.hold.use:
        tags.append("no_hold")
    if cfg.model.noise.kind != "gru":
        tags.append(cfg.model.noise.kind)
    if not cfg.model.use_noise:
        tags.append("no_noise")
    if not cfg.model.use_mtn:
        tags.append("no_mtn")
    if cfg.augments != cfg.augments_by_default:
        tags.append("augment" if cfg.augments else "no_augment")
    if cfg.loss_config.matching != cfg.matches_by_default:
        tags.append("matching" if cfg.loss_config.matching else "no_matching")
    if cfg.loss.pose_prior > 0 and cfg.model.use_mtn:
        tags.append(f"pose_prior={cfg.loss.pose_prior:g}")
    if cfg.real_repeat == 0:
        tags.append("sim_only")
    if cfg.finetune is not None:
        tags.append("finetune")
    if cfg.real_val_weight != type(cfg).model_fields["real_val_weight"].default:
        tags.append(f"real_val_weight={cfg.real_val_weight:g}")
    return "dvse" + "".join(f"[{t}]" for t in tags)
