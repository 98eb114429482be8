"""AI-IMU (baseline; Brossard et al., "AI-IMU Dead-Reckoning", mbrossar/ai-imu-dr): an
extended Kalman filter on the IMU with the car's non-holonomic pseudo-measurements (zero
lateral and zero vertical velocity in the car frame), whose measurement covariances come
from a small CNN on the raw IMU, trained through the filter.

Here, on the harness of this platform:

* inputs: the raw samples in the trajectory's PCA vehicle frame (model.baselines.alignment,
  the same initialisation as the other aligned baselines), averaged down to
  ``filter_hz`` (default 10 Hz; ai-imu-dr runs at 100 Hz on KITTI: documented cost cut);
* state: attitude ``R`` (world from body, world level with z up), velocity ``v`` (world),
  gyroscope and accelerometer biases; error state ``[dtheta, dv, dbg, dba]`` (12), with
  ``R_true = R exp(dtheta)``;
* propagation: ``R <- R exp((w - bg) dt)``, ``v <- v + (R (f - ba) + g) dt``;
* update at every step: ``y = S R^T v = 0`` (``S`` picks lateral x and vertical z), noise
  ``diag(cov_lat, cov_up) * 10^(beta tanh(cnn))`` (ai-imu-dr's parametrisation);
* output: the forward body velocity ``(R^T v)_y`` at each second's end; a training window
  starts level, with ``v = (0, V_r, 0)`` and zero biases. In evaluation the filter streams
  (model.streaming) from the start of the outage's context, where each second's GNSS speed
  is a measurement of the forward body velocity, so its biases converge before GNSS goes.

The filter runs in float64 (its covariance algebra is fragile in float32) under autocast
off; the CNN is the only learned part.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from model.networks import CausalConv
from model.streaming import Block, Integrated, stream_sequential
from model.torch_rotations import skew, so3_exp
from pipeline.constants import GRAVITY

G_WORLD = (0.0, 0.0, -GRAVITY)


class AIIMUConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    filter_hz: int = Field(10, ge=1, description="filter rate; must divide the sample rate")
    channels: int = Field(32, ge=1, description="CNN width")
    kernel: int = Field(5, ge=2)
    layers: int = Field(2, ge=1)
    beta: float = Field(3.0, gt=0, description="covariance range: 10^(+-beta)")
    cov_lat: float = Field(1.0, gt=0, description="nominal lateral pseudo-measurement (m/s)^2")
    cov_up: float = Field(10.0, gt=0, description="nominal vertical pseudo-measurement")
    gyro_noise: float = Field(1e-2, gt=0, description="rad/s/sqrt(Hz)")
    acc_noise: float = Field(0.1, gt=0, description="m/s^2/sqrt(Hz)")
    gyro_bias_walk: float = Field(1e-4, gt=0)
    acc_bias_walk: float = Field(1e-3, gt=0)
    init_attitude: float = Field(0.03, gt=0, description="rad, 1 sigma (PCA alignment error)")
    init_velocity: float = Field(0.5, gt=0, description="m/s, 1 sigma")
    init_gyro_bias: float = Field(0.01, gt=0)
    init_acc_bias: float = Field(0.3, gt=0, description="m/s^2: phone offsets are large")
    gnss_speed_std: float = Field(
        0.3, gt=0, description="m/s: the context's GNSS speed as a forward-velocity measurement"
    )


class AIIMU(Integrated, nn.Module):
    alignment = "pca"
    uses_raw = True
    export_seconds = 10  # the filter loop unrolls into the ONNX graph: one window, fixed

    def __init__(self, cfg: AIIMUConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or AIIMUConfig()
        layers: list[nn.Module] = []
        for i in range(cfg.layers):
            layers += [CausalConv(6 if i == 0 else cfg.channels, cfg.channels, cfg.kernel, 2**i)]
            layers += [nn.ReLU()]
        self.cnn = nn.Sequential(*layers, nn.Conv1d(cfg.channels, 2, 1))
        nn.init.zeros_(self.cnn[-1].weight)  # start at the nominal covariances
        nn.init.zeros_(self.cnn[-1].bias)

    def covariances(self, x: torch.Tensor, history=None) -> tuple[torch.Tensor, list]:
        """``(B, N, 6)`` filter-rate IMU to ``(B, N, 2)`` measurement variances, carrying
        the CNN's history (``None``: a stream's start)."""
        z, history = stream_sequential(self.cnn, x.transpose(1, 2), history)
        nominal = x.new_tensor([self.cfg.cov_lat, self.cfg.cov_up])
        return nominal * 10 ** (self.cfg.beta * torch.tanh(z.transpose(1, 2))), history

    def encode(self, state: dict | None, block: Block):
        """The filter over a block of seconds, carrying its state (attitude, velocity,
        biases, covariance, the CNN's history): per-second changes of the forward body
        velocity. Where ``block.gnss`` is known (the context of an outage) the GNSS speed
        updates the filter as a measurement of the forward body velocity."""
        raw = block.raw
        if raw is None:
            raise ValueError("AI-IMU needs the raw samples (batch, seconds, rate, 6)")
        b, t, rate, _ = raw.shape
        hz = self.cfg.filter_hz
        if rate % hz:
            raise ValueError(f"filter rate {hz} Hz does not divide the sample rate {rate} Hz")
        state = dict(state or {})
        x = raw.reshape(b, t * hz, rate // hz, 6).mean(dim=2).float()
        cov, state["cnn"] = self.covariances(x, state.get("cnn"))
        gnss = None
        if block.gnss is not None:  # measured at each second's last filter step
            gnss = torch.full((b, t * hz), float("nan"), dtype=torch.float64, device=x.device)
            gnss[:, hz - 1 :: hz] = block.gnss.double()
        with torch.autocast(device_type=raw.device.type, enabled=False):
            if "filter" not in state:
                state["filter"] = self.initial_state(block.v_start.double(), b, x.device)
                state["v_last"] = block.v_start.double()
            fwd, state["filter"] = self.filter(x.double(), cov.double(), state["filter"], gnss)
        v_end = fwd[:, hz - 1 :: hz]  # (B, T) at each second's end
        v = torch.cat([state["v_last"][:, None], v_end], dim=1)
        state["v_last"] = v_end[:, -1]
        return state, (v[:, 1:] - v[:, :-1]).to(block.features.dtype)

    def initial_state(self, v0: torch.Tensor, b: int, dev) -> dict:
        """Level, moving forward at ``v0`` (B,), zero biases, the configured covariance."""
        c = self.cfg
        dt_ = torch.float64
        v = torch.zeros(b, 3, dtype=dt_, device=dev)
        v[:, 1] = v0
        p0 = torch.tensor(
            [c.init_attitude**2] * 3
            + [c.init_velocity**2] * 3
            + [c.init_gyro_bias**2] * 3
            + [c.init_acc_bias**2] * 3,
            dtype=dt_,
            device=dev,
        )
        return {
            "R": torch.eye(3, dtype=dt_, device=dev).expand(b, 3, 3).clone(),
            "v": v,
            "bg": torch.zeros(b, 3, dtype=dt_, device=dev),
            "ba": torch.zeros(b, 3, dtype=dt_, device=dev),
            "P": torch.diag(p0).expand(b, 12, 12).clone(),
        }

    def filter(
        self, x: torch.Tensor, cov: torch.Tensor, st: dict, gnss: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict]:
        """The EKF over ``(B, N, 6)`` samples from state ``st`` (:meth:`initial_state`);
        forward body velocity ``(B, N)`` and the state after the last sample. ``gnss``
        ``(B, N)``: forward speed measurements (NaN: none at that step)."""
        c = self.cfg
        b, n, _ = x.shape
        dt = 1.0 / c.filter_hz
        dev, dt_ = x.device, x.dtype
        eye3 = torch.eye(3, dtype=dt_, device=dev)
        R, v, bg, ba, P = st["R"], st["v"], st["bg"], st["ba"], st["P"]
        # process noise: R (acc noise) R^T = acc noise for isotropic noise, so Q is diagonal
        Q = torch.diag(
            torch.tensor(
                [c.gyro_noise**2] * 3
                + [c.acc_noise**2] * 3
                + [c.gyro_bias_walk**2] * 3
                + [c.acc_bias_walk**2] * 3,
                dtype=dt_,
                device=dev,
            )
            * dt
        )
        g = torch.tensor(G_WORLD, dtype=dt_, device=dev)
        eye12 = torch.eye(12, dtype=dt_, device=dev)
        eye2 = torch.eye(2, dtype=dt_, device=dev)
        sel = torch.tensor([[1.0, 0, 0], [0, 0, 1.0]], dtype=dt_, device=dev)
        z3 = torch.zeros(b, 3, 3, dtype=dt_, device=dev)
        i3 = eye3.expand(b, 3, 3)
        bias_rows = torch.cat(
            [
                torch.zeros(b, 6, 6, dtype=dt_, device=dev),
                torch.eye(6, dtype=dt_, device=dev)[None].expand(b, 6, 6),
            ],
            dim=2,
        )
        out = []
        for k in range(n):
            w = x[:, k, 3:] - bg
            f = x[:, k, :3] - ba
            # error-state transition, first order: Phi = I + F dt
            Phi = torch.cat(
                [
                    torch.cat([i3 - skew(w) * dt, z3, -i3 * dt, z3], dim=2),
                    torch.cat([-(R @ skew(f)) * dt, i3, z3, -R * dt], dim=2),
                    bias_rows,
                ],
                dim=1,
            )
            # propagation
            v = v + ((R @ f[..., None])[..., 0] + g) * dt
            R = R @ so3_exp(w * dt)
            P = Phi @ P @ Phi.transpose(1, 2) + Q
            # non-holonomic pseudo-measurement: lateral and vertical body velocity are 0
            Rt = R.transpose(1, 2)
            vb = (Rt @ v[..., None])[..., 0]
            H = torch.cat(
                [sel @ skew(vb), sel @ Rt, torch.zeros(b, 2, 6, dtype=dt_, device=dev)], dim=2
            )
            N = cov[:, k, :, None] * eye2  # diag(cov), written so that ONNX exports it
            PHt = P @ H.transpose(1, 2)
            S = H @ PHt + N
            det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
            S_inv = (
                torch.stack(
                    [
                        torch.stack([S[:, 1, 1], -S[:, 0, 1]], -1),
                        torch.stack([-S[:, 1, 0], S[:, 0, 0]], -1),
                    ],
                    dim=-2,
                )
                / det[:, None, None]
            )
            K = PHt @ S_inv
            dx = (K @ (-(sel @ vb[..., None])))[..., 0]
            R = R @ so3_exp(dx[:, 0:3])
            v = v + dx[:, 3:6]
            bg = bg + dx[:, 6:9]
            ba = ba + dx[:, 9:12]
            IKH = eye12 - K @ H
            P = IKH @ P @ IKH.transpose(1, 2) + K @ N @ K.transpose(1, 2)
            if gnss is not None and bool(torch.isfinite(gnss[:, k]).any()):
                R, v, bg, ba, P = self._speed_update(R, v, bg, ba, P, gnss[:, k])
            out.append((R.transpose(1, 2) @ v[..., None])[:, 1, 0])
        return torch.stack(out, dim=1), {"R": R, "v": v, "bg": bg, "ba": ba, "P": P}

    def _speed_update(self, R, v, bg, ba, P, speed):
        """A GNSS speed as a measurement of the forward body velocity ``(R^T v)_y``;
        where ``speed`` is NaN the state is left as it is."""
        b = v.shape[0]
        known = torch.isfinite(speed)
        Rt = R.transpose(1, 2)
        vb = (Rt @ v[..., None])[..., 0]
        fwd = torch.zeros(b, 1, 3, dtype=v.dtype, device=v.device)
        fwd[:, 0, 1] = 1.0
        H = torch.cat(
            [fwd @ skew(vb), fwd @ Rt, torch.zeros(b, 1, 6, dtype=v.dtype, device=v.device)],
            dim=2,
        )
        r = self.cfg.gnss_speed_std**2
        PHt = P @ H.transpose(1, 2)  # (B, 12, 1)
        K = PHt / (H @ PHt + r) * known[:, None, None]
        dx = (K * (torch.nan_to_num(speed) - vb[:, 1])[:, None, None])[..., 0]
        IKH = torch.eye(12, dtype=v.dtype, device=v.device) - K @ H
        P = IKH @ P @ IKH.transpose(1, 2) + r * K @ K.transpose(1, 2)
        return R @ so3_exp(dx[:, 0:3]), v + dx[:, 3:6], bg + dx[:, 6:9], ba + dx[:, 9:12], P
