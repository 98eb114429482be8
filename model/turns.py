"""The speed a turn tells: a car's lateral acceleration is its speed times its yaw rate.

A car does not slide sideways (the non-holonomic constraint of vehicle navigation): in a
turn of yaw rate ``w`` at speed ``v`` its lateral specific force is ``-v w`` (rightward
positive, ``w`` counter-clockwise about up). So every second of an outage in which the car
turns measures its speed, ``z = -lat / w``, with no integration and so no drift, where the
forward integration of DVSE (or any IMU model) only drifts. A phone's lateral axis is the
right axis of the pre-outage calibration (model.baselines.alignment: DVSE's inputs are in
that frame) and its yaw rate the up axis of the gyroscope (the midrange of the second's
samples, as the MTN reads it).

The phone does not measure ``-v w`` exactly: its right axis is a few degrees off, a phone
that tilts in its holder leaks gravity into it (the forward scale of the calibration shows
the same on real phones), and the road's camber adds an offset. So the context calibrates
it as the forward axis is calibrated: while GNSS is there, the least-squares fit
``lat_k = c (-vbar_k w_k) + e`` over the context's seconds (``vbar_k`` the mean of the GNSS
speeds at the second's ends), its scale ``c`` ridge-regularised toward 1 with weight
:attr:`TurnConfig.prior`. Without :attr:`TurnConfig.min_seconds` seconds to fit, or with a
scale below :attr:`TurnConfig.min_scale` (the right axis says nothing of the turn), the
observer stays off; a context without a turn keeps the scale at its prior, 1, and fits the
offset alone.

In the outage the speed is fused by a one-state Kalman filter: the model's ``v + dv`` is
the prediction, its variance growing by :attr:`TurnConfig.drift` (m/s)² a second (0 at
the last GNSS fix) and, in a turn, by ``(TurnConfig.leak lat)²`` more (a forward axis a
few degrees off leaks that share of the turn's lateral acceleration forward: the
integration is least sure where the turns measure), and each second with ``|w|`` at
least :attr:`TurnConfig.min_yaw_rate` is a measurement ``z = -(lat - e) / (c w)`` of
standard deviation ``TurnConfig.lateral_noise / (c |w|)``: a slow turn measures little,
a sharp one much. A measurement below 0 m/s is dropped: lateral force and yaw rate
disagree, the frame is not the car's (a context without motion calibrates nothing).
Neither the gain nor the variance depends on the speed, so the observer streams as the
networks do (model.streaming): :meth:`TurnObserver.encode` gives every second's gain ``K``
and measurement ``z`` from the IMU and the context's GNSS, and :func:`fuse` applies
them to the model's ``dv`` given the speed fed back: ``dv + K (z - v - dv / 2)`` (``z``
measures the second's mean speed, the prediction's ``v + dv / 2``).

The constants were chosen on the validation split's outage windows and the real phone
recordings (docs/dvse.md); the test split was not looked at.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field

from model.features import PREINT, gyro_midrange


class TurnConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    use: bool = Field(True, description="fuse the speed the outage's turns tell")
    drift: float = Field(0.05, gt=0, description="(m/s)^2 a second: the model's drift")
    lateral_noise: float = Field(
        0.5, gt=0, description="m/s^2: the lateral specific force's error (slip, vibration)"
    )
    min_yaw_rate: float = Field(0.03, ge=0, description="rad/s: slower turns are ignored")
    leak: float = Field(
        0.2,
        ge=0,
        description="share of the lateral specific force a heading error leaks forward: "
        "the prediction's variance grows by (leak lat)^2 more in a turn",
    )
    prior: float = Field(1.0, ge=0, description="(m/s^2)^2: ridge weight toward scale 1")
    min_seconds: int = Field(20, ge=2, description="context seconds the fit needs")
    min_scale: float = Field(0.3, ge=0, description="scales below this: off")


def lateral_and_yaw(features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(..., 39)`` per-second inputs in the calibrated frame to the second's lateral
    specific force (m/s², rightward) and yaw rate (rad/s, counter-clockwise about up)."""
    lat = features[..., PREINT][..., 0]
    yaw = gyro_midrange(features)[..., 2]
    return lat, yaw


class TurnObserver:
    """The filter's streaming half: per block, every second's gain and measurement."""

    def __init__(self, cfg: TurnConfig) -> None:
        self.cfg = cfg

    def fresh(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """The state at a stream's start, for a batch like ``like`` (B,): the sums of the
        lateral fit (``n``, ``x``, ``y``, ``xx``, ``xy``), the GNSS speed at the current
        second's start (NaN: none) and the speed's variance."""
        z = torch.zeros_like(like)
        return {
            "n": z,
            "x": z,
            "y": z,
            "xx": z,
            "xy": z,
            "v_prev": torch.full_like(like, float("nan")),
            "var": z,
        }

    def fit(self, s: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The context's lateral scale ``c``, offset ``e`` and whether the fit holds."""
        n = s["n"].clamp(min=1.0)
        mx, my = s["x"] / n, s["y"] / n
        sxx = s["xx"] - n * mx * mx
        sxy = s["xy"] - n * mx * my
        c = (sxy + self.cfg.prior) / (sxx + self.cfg.prior)
        e = my - c * mx
        ok = (s["n"] >= self.cfg.min_seconds) & (c >= self.cfg.min_scale)
        return c, e, ok

    def encode(self, state: dict | None, features: torch.Tensor, gnss: torch.Tensor | None):
        """``features`` (B, T, 39) in the calibrated frame and ``gnss`` (B, T) at each
        second's end (NaN: none; None: no GNSS at all) to the state after the block and
        ``(gain, z)``, each (B, T)."""
        lat, yaw = lateral_and_yaw(features.to(torch.float32))
        b, t = lat.shape
        s = dict(state) if state is not None else self.fresh(lat.new_zeros(b))
        if gnss is None:
            gnss = torch.full((b, t), float("nan"), dtype=lat.dtype, device=lat.device)
        gains, zs = [], []
        for k in range(t):
            g = gnss[:, k].to(lat.dtype)
            known = torch.isfinite(g)
            pair = known & torch.isfinite(s["v_prev"])
            vbar = torch.where(pair, (s["v_prev"] + g) / 2, torch.zeros_like(g))
            x = -vbar * yaw[:, k]
            y = torch.where(pair, lat[:, k], torch.zeros_like(g))
            w = pair.to(lat.dtype)
            s = {
                **s,
                "n": s["n"] + w,
                "x": s["x"] + w * x,
                "y": s["y"] + w * y,
                "xx": s["xx"] + w * x * x,
                "xy": s["xy"] + w * x * y,
            }
            c, e, ok = self.fit(s)
            turning = ok & (yaw[:, k].abs() >= self.cfg.min_yaw_rate) & ~known
            cw = torch.where(turning, c * yaw[:, k], torch.ones_like(g))
            z = -(lat[:, k] - e) / cw
            turning = turning & (z >= 0)  # a speed below 0: the frame is not the car's
            z = torch.where(turning, z, torch.zeros_like(g))
            meas = (self.cfg.lateral_noise / cw) ** 2
            grow = self.cfg.drift + (self.cfg.leak * lat[:, k]) ** 2
            prior_var = torch.where(known, torch.zeros_like(g), s["var"] + grow)
            gain = torch.where(turning, prior_var / (prior_var + meas), torch.zeros_like(g))
            s["var"] = (1 - gain) * prior_var
            s["v_prev"] = g  # NaN in an outage
            gains.append(gain)
            zs.append(z)
        return s, (torch.stack(gains, dim=1), torch.stack(zs, dim=1))


def fuse(dv: torch.Tensor, v: torch.Tensor, gain: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """The speed change after the measurement: the prediction ``v + dv`` of the second's
    end moved by ``gain`` times the innovation. ``z`` measures the second's mean speed
    (its mean force over its mean yaw rate), predicted as ``v + dv / 2``."""
    return dv + gain * (z - v - dv / 2)
