"""Differentiable rotation helpers for the networks (PyTorch twins of pipeline.rotations).

Conventions are those of :mod:`pipeline.rotations` (tests check both agree): the paper's
``R = Rx(alpha) Ry(beta) Rz(gamma)``, quaternions ``(w, x, y, z)``, Haar-uniform random
rotations from normalised 4-D Gaussians.
"""

from __future__ import annotations

import torch


def euler_xyz_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` angles (alpha, beta, gamma) to ``(..., 3, 3)`` ``Rx Ry Rz``."""
    a, b, g = angles.unbind(-1)
    ca, sa, cb, sb, cg, sg = a.cos(), a.sin(), b.cos(), b.sin(), g.cos(), g.sin()
    rows = [
        [cb * cg, -cb * sg, sb],
        [ca * sg + sa * sb * cg, ca * cg - sa * sb * sg, -sa * cb],
        [sa * sg - ca * sb * cg, sa * cg + ca * sb * sg, ca * cb],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def random_rotation(
    n: int, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """``n`` rotation matrices uniform on SO(3)."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return quat_to_matrix(q).to(dtype)


def skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` vectors to ``(..., 3, 3)`` cross-product matrices: ``skew(a) @ b = a x b``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    rows = [[o, -z, y], [z, o, -x], [-y, x, o]]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rodrigues: ``(..., 3)`` rotation vectors to ``(..., 3, 3)`` matrices (series near 0)."""
    theta2 = (phi * phi).sum(-1, keepdim=True)[..., None]
    theta = theta2.clamp(min=1e-24).sqrt()
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, theta.sin() / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - theta.cos()) / theta2.clamp(min=1e-24))
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand_as(K)
    return eye + a * K + b * (K @ K)
