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
* output: the forward body velocity ``(R^T v)_y`` at each second's end; the filter starts
  each window level, with ``v = (0, V_r, 0)`` and zero biases (no state carries across
  windows: the protocol's chunked rollout restarts it, so it has no time to converge; the
  paper notes AI-IMU's convergence time too).

The filter runs in float64 (its covariance algebra is fragile in float32) under autocast
off; the CNN is the only learned part.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from model.networks import CausalConv
from model.rotation import skew, so3_exp

G_WORLD = (0.0, 0.0, -9.81)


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


class AIIMU(nn.Module):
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

    def covariances(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, N, 6)`` filter-rate IMU to ``(B, N, 2)`` measurement variances."""
        z = self.cnn(x.transpose(1, 2)).transpose(1, 2)
        nominal = x.new_tensor([self.cfg.cov_lat, self.cfg.cov_up])
        return nominal * 10 ** (self.cfg.beta * torch.tanh(z))

    def forward(self, features: torch.Tensor, v_r: torch.Tensor, raw=None) -> dict:
        if raw is None:
            raise ValueError("AI-IMU needs the raw samples (batch, seconds, rate, 6)")
        b, t, rate, _ = raw.shape
        hz = self.cfg.filter_hz
        if rate % hz:
            raise ValueError(f"filter rate {hz} Hz does not divide the sample rate {rate} Hz")
        x = raw.reshape(b, t * hz, rate // hz, 6).mean(dim=2).float()
        cov = self.covariances(x)
        with torch.autocast(device_type=raw.device.type, enabled=False):
            fwd = self.filter(x.double(), cov.double(), v_r.double().reshape(b))
        v_end = fwd[:, hz - 1 :: hz].to(features.dtype)  # (B, T) at each second's end
        v = torch.cat([v_r.reshape(b, 1).to(v_end.dtype), v_end], dim=1)
        return {"dv": v[:, 1:] - v[:, :-1], "v": v_end}

    def filter(self, x: torch.Tensor, cov: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
        """The EKF over ``(B, N, 6)`` samples; forward body velocity ``(B, N)``."""
        c = self.cfg
        b, n, _ = x.shape
        dt = 1.0 / c.filter_hz
        dev, dt_ = x.device, x.dtype
        eye3 = torch.eye(3, dtype=dt_, device=dev)
        R = eye3.expand(b, 3, 3).clone()
        v = torch.zeros(b, 3, dtype=dt_, device=dev)
        v[:, 1] = v0
        bg = torch.zeros(b, 3, dtype=dt_, device=dev)
        ba = torch.zeros(b, 3, dtype=dt_, device=dev)
        p0 = torch.tensor(
            [c.init_attitude**2] * 3
            + [c.init_velocity**2] * 3
            + [c.init_gyro_bias**2] * 3
            + [c.init_acc_bias**2] * 3,
            dtype=dt_,
            device=dev,
        )
        P = torch.diag(p0).expand(b, 12, 12).clone()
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
            out.append((R.transpose(1, 2) @ v[..., None])[:, 1, 0])
        return torch.stack(out, dim=1)
