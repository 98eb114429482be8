"""AI-IMU's filter: with perfect measurements it tracks a known speed, and the
non-holonomic constraint keeps a lateral accelerometer error out of the speed."""

import torch

from model.baselines.aiimu import AIIMU
from model.torch_rotations import skew, so3_exp
from pipeline.constants import GRAVITY


def _drive(lateral_bias=0.0, b=1, t=12, rate=50):
    tt = torch.arange(t * rate, dtype=torch.float64) / rate
    a = torch.sin(tt / 2)  # forward acceleration, m/s^2
    raw = torch.zeros(b, t * rate, 6, dtype=torch.float64)
    raw[..., 1] = a
    raw[..., 2] = GRAVITY  # level: the specific force at rest points up (the filter's g)
    raw[..., 0] += lateral_bias
    truth = 10 + torch.cumsum(a, 0) / rate
    return raw.reshape(b, t, rate, 6).float(), truth[rate - 1 :: rate]


def _run(raw):
    with torch.no_grad():
        return AIIMU().eval()(
            torch.zeros(raw.shape[0], raw.shape[1], 39), torch.tensor([[10.0]]), raw
        )


def test_tracks_a_known_speed_with_perfect_measurements():
    raw, truth = _drive()
    out = _run(raw)
    assert torch.allclose(out["v"][0].double(), truth, atol=0.02)
    assert torch.allclose(out["dv"].sum(1), out["v"][:, -1] - 10.0, atol=1e-4)


def test_the_constraint_rejects_a_lateral_accelerometer_error():
    raw, truth = _drive(lateral_bias=0.5)
    filtered = _run(raw)["v"][0].double()
    # plain integration drifts sideways by 0.5 m/s^2 x t: its speed error grows to 1.6 m/s
    lateral = 0.5 * torch.arange(1, 13, dtype=torch.float64)
    naive = (truth**2 + lateral**2).sqrt()
    assert (filtered - truth).abs().max() < 0.1 * (naive - truth).abs().max()


def test_so3_exp_matches_the_matrix_exponential():
    phi = torch.tensor([[0.3, -0.2, 0.5], [1e-9, 0.0, 0.0]], dtype=torch.float64)
    expected = torch.linalg.matrix_exp(skew(phi))
    assert torch.allclose(so3_exp(phi), expected, atol=1e-12)
