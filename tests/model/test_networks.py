"""DVSE's networks, loss and augmentation: shapes, causality, conventions, mechanics."""

import numpy as np
import pytest
import torch
from scipy import stats
from scipy.spatial.transform import Rotation

from model.augment import augment, rotate_raw
from model.features import per_second_torch
from model.losses import LossConfig, dvse_loss
from model.networks import DVSE, MTN, DVSEConfig, MTNConfig, n_parameters
from model.torch_rotations import euler_xyz_to_matrix, quat_to_matrix, random_rotation
from pipeline import rotations as rot


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_shapes_and_parameter_count():
    model = DVSE()
    out = model(torch.randn(4, 10, 39), torch.rand(4, 1) * 20)
    assert out["dv"].shape == out["v"].shape == (4, 10)
    assert 10_000 < n_parameters(model) < 100_000  # a phone-sized model
    assert MTNConfig().receptive_field == 1 + 3 * 2 * (1 + 2) == 19


@pytest.mark.parametrize(
    "cfg",
    [DVSEConfig(), DVSEConfig(use_noise=False), DVSEConfig(use_mtn=False)],
    ids=["full", "no-noise", "no-mtn"],
)
def test_outputs_never_depend_on_later_seconds(cfg):
    model = DVSE(cfg).eval()
    x = torch.randn(2, 30, 39)
    v_r = torch.tensor([[5.0], [12.0]])
    base = model(x, v_r)["dv"]
    for t in (0, 7, 29):
        y = x.clone()
        y[:, t] += torch.randn(39) * 3
        out = model(y, v_r)["dv"]
        torch.testing.assert_close(out[:, :t], base[:, :t], rtol=0, atol=0)
        if t < 29:
            assert not torch.allclose(out[:, t:], base[:, t:])


def test_velocity_is_v0_plus_cumulative_dv():
    out = DVSE()(torch.randn(3, 12, 39), torch.tensor([[1.0], [2.0], [3.0]]))
    torch.testing.assert_close(out["v"], torch.tensor([[1.0], [2.0], [3.0]]) + out["dv"].cumsum(1))


def test_euler_to_matrix_matches_scipy_and_the_numpy_module():
    angles = torch.rand(200, 3, dtype=torch.float64) * 6 - 3
    R = euler_xyz_to_matrix(angles).numpy()
    np.testing.assert_allclose(
        R, Rotation.from_euler("XYZ", angles.numpy()).as_matrix(), atol=1e-12
    )
    a, b, g = angles.numpy().T
    np.testing.assert_allclose(R, rot.euler_xyz_to_matrix(a, b, g), atol=1e-12)
    q = torch.randn(50, 4, dtype=torch.float64)
    np.testing.assert_allclose(quat_to_matrix(q).numpy(), rot.quat_to_matrix(q.numpy()), atol=1e-12)


def test_torch_random_rotations_are_uniform():
    R = random_rotation(20000, torch.Generator().manual_seed(1), dtype=torch.float64).numpy()
    assert rot.is_rotation(R, atol=1e-9)
    theta = rot.geodesic_angle(np.eye(3), R)
    assert stats.kstest(theta, lambda t: (t - np.sin(t)) / np.pi).pvalue > 1e-3


def test_loss_matching_picks_the_injected_shift():
    truth = torch.randn(64, 11)
    pred = truth.clone()
    label = torch.cat([torch.zeros(64, 1), truth[:, :-1]], dim=1)  # GNSS one second late
    loss, shift = dvse_loss(pred, label)
    assert shift.eq(1).all() and loss < 1e-6
    _, shift = dvse_loss(pred, truth)  # aligned labels: no shift
    assert shift.eq(0).all()
    plain, _ = dvse_loss(pred, label, LossConfig(matching=False))
    assert plain > 0.01  # without matching the delay costs
    mixed = torch.where(torch.arange(64)[:, None] < 32, label, truth)
    _, shift = dvse_loss(pred, mixed)
    assert shift[:32].eq(1).all() and shift[32:].eq(0).all()  # chosen per window


def test_augmentation_rotates_both_sensors_with_one_rotation():
    raw = torch.randn(3, 10, 50, 6, dtype=torch.float64)
    R = random_rotation(3, dtype=torch.float64)
    out = rotate_raw(raw, R)
    for b in range(3):
        torch.testing.assert_close(out[b, ..., :3], raw[b, ..., :3] @ R[b].T)
        torch.testing.assert_close(out[b, ..., 3:], raw[b, ..., 3:] @ R[b].T)
    feats, used = augment(raw, torch.Generator().manual_seed(3))
    assert feats.shape == (3, 10, 39) and used.shape == (3, 3, 3)
    expected = per_second_torch(rotate_raw(raw, used)).float()
    torch.testing.assert_close(feats, expected)
    # norms are invariant: the rotation moved the axes, not the physics
    torch.testing.assert_close(out[..., :3].norm(dim=-1), raw[..., :3].norm(dim=-1))


def _pose_data(g, R_vp, n=256, T=12):
    a_fwd = torch.randn(n, T, generator=g) * 1.5
    a_lat = torch.randn(n, T, generator=g) * 0.8
    f_v = torch.stack([a_lat, a_fwd, torch.full((n, T), 9.81)], dim=-1)  # specific force
    return f_v @ R_vp, a_fwd  # phone frame (R_v_p^T f_v, as row vectors), forward target


def _as_features(preint: torch.Tensor) -> torch.Tensor:
    """Per-second inputs with only the pre-integrated acceleration set."""
    features = torch.zeros(*preint.shape[:-1], 39)
    features[..., 36:39] = preint
    return features


def test_mtn_learns_a_fixed_phone_pose():
    """Fed pre-integrated acceleration of a phone in a known pose, a briefly trained MTN
    learns that pose's projection onto the forward axis: on fresh data of the same pose it
    gives the forward acceleration, and a car at rest (gravity alone) reads ~0 forward.

    (The full rotation is not identifiable from the forward component alone, so the check
    is on what the forward speed observes.)"""
    g = torch.Generator().manual_seed(5)
    R_vp = torch.from_numpy(rot.euler_xyz_to_matrix(0.9, -0.4, 2.1)).float()  # phone->vehicle
    preint, a_fwd = _pose_data(g, R_vp)
    mtn = MTN(MTNConfig())
    opt = torch.optim.Adam(mtn.parameters(), lr=3e-3)
    for _ in range(250):
        R = mtn(_as_features(preint))
        loss = ((R[..., 1, :] * preint).sum(-1) - a_fwd).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        test_preint, test_fwd = _pose_data(torch.Generator().manual_seed(6), R_vp)
        err = (
            ((mtn(_as_features(test_preint))[..., 1, :] * test_preint).sum(-1) - test_fwd)
            .abs()
            .mean()
        )
        identity_err = (test_preint[..., 1] - test_fwd).abs().mean()  # no rotation at all
        rest = (torch.tensor([0.0, 0.0, 9.81]) @ R_vp).expand(1, 12, 3)
        rest_fwd = (mtn(_as_features(rest))[..., 1, :] * rest).sum(-1).abs().max()
    assert err < 0.1 * identity_err and err < 0.15
    assert rest_fwd < 0.3  # gravity does not leak into the forward axis


def test_an_untrained_dvse_integrates_its_calibrated_forward_axis():
    """The residual start: R = I and N = 0, so dv is the forward pre-integration of the
    calibrated frame; the paper's variant (uncalibrated) starts the same way."""
    features = _as_features(torch.randn(3, 12, 3) + torch.tensor([0.0, 0.0, 9.81]))
    features[..., :36] = torch.rand(3, 12, 36)
    for cfg in (DVSEConfig(), DVSEConfig(calibrate=False)):
        out = DVSE(cfg)(features, torch.full((3, 1), 10.0))
        torch.testing.assert_close(out["dv"], features[..., 37])


def test_input_scaling_is_fitted_and_kept_with_the_weights():
    model = DVSE()
    features = torch.randn(64, 10, 39) * 3 + 5
    model.fit_inputs(features)
    scaled = model.noise.scale(features[..., :36])
    assert scaled.mean().abs() < 1e-4 and (scaled.std(dim=(0, 1)) - 1).abs().max() < 1e-2
    state = model.state_dict()
    assert {"noise.scale.mean", "noise.scale.std", "mtn.scale.mean", "mtn.scale.std"} <= set(state)
    fresh = DVSE()
    fresh.load_state_dict(state)
    torch.testing.assert_close(fresh.noise.scale(features[..., :36]), scaled)


def test_the_loss_supervises_every_output():
    """Where the aligned term wins the matching, every second of the window gets a
    gradient, the first included (the paper's index left it unsupervised, and the
    evaluation integrated it)."""
    labels = torch.randn(4, 10, generator=torch.Generator().manual_seed(0))
    for cfg in (LossConfig(), LossConfig(matching=False)):
        dv_hat = (labels + 0.1).requires_grad_(True)
        loss, shift = dvse_loss(dv_hat, labels, cfg)
        loss.backward()
        assert (shift == 0).all()
        assert (dv_hat.grad.abs() > 0).all(), cfg


def test_the_mtns_turn_is_the_squared_angle_of_its_rotation_and_the_loss_weighs_it():
    """``turn`` (the pose prior's term) is 3 - tr R = 2 - 2 cos θ, about θ² for small
    angles; zero for an untrained DVSE (R = I); absent without the MTN."""
    x, v_r = torch.randn(3, 10, 39), torch.rand(3, 1) * 20
    model = DVSE()
    assert torch.equal(model(x, v_r)["turn"], torch.zeros(3))
    assert "turn" not in DVSE(DVSEConfig(use_mtn=False))(x, v_r)
    theta = 0.1
    with torch.no_grad():
        model.mtn.fc[-1].bias.copy_(torch.tensor([theta, 0.0, 0.0]))  # Euler xyz: about x
    out = model(x, v_r)
    torch.testing.assert_close(out["turn"], torch.full((3,), 2 - 2 * np.cos(theta)))
    assert abs(float(out["turn"][0].detach()) - theta**2) < 1e-4
    labels = torch.randn(3, 10)
    plain, _ = dvse_loss(out["dv"], labels, LossConfig(), out["turn"])
    weighed, _ = dvse_loss(out["dv"], labels, LossConfig(pose_prior=0.5), out["turn"])
    torch.testing.assert_close(weighed - plain, 0.5 * out["turn"].mean())


def test_parts_switches_networks_off_for_a_block_and_always_puts_them_back():
    model = DVSE().eval()
    noise, mtn, turns = model.noise, model.mtn, model.turns
    assert noise is not None and mtn is not None and turns is not None
    with model.parts(noise=None, mtn=None) as m:
        assert m is model and model.noise is None and model.mtn is None
        assert model.turns is turns
    assert (model.noise, model.mtn, model.turns) == (noise, mtn, turns)
    with pytest.raises(RuntimeError, match="inside"), model.parts(turns=None):
        raise RuntimeError("inside")
    assert model.turns is turns
    with pytest.raises(ValueError, match="no part"), model.parts(gru=None):
        pass
    assert dict(model.named_children()).keys() >= {"noise", "mtn"}
