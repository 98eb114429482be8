"""Rotation helpers: the one module that owns rotation conventions (NumPy).

Conventions (see ARCHITECTURE.md):

* ``R_a_b`` maps vectors expressed in frame ``b`` to frame ``a``; ``R_v_p`` maps
  phone-frame vectors to the vehicle frame.
* Euler angles follow the paper: ``R = Rx(alpha) @ Ry(beta) @ Rz(gamma)``.
* Quaternions are ``(w, x, y, z)`` with ``w >= 0`` where a canonical sign is needed.
* Every function is vectorised over leading axes: angles of shape ``(...)`` give
  matrices of shape ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "apply",
    "axis_angle_to_matrix",
    "euler_xyz_to_matrix",
    "geodesic_angle",
    "is_rotation",
    "matrix_to_euler_xyz",
    "matrix_to_quat",
    "quat_to_matrix",
    "random_rotation",
    "random_unit_quaternion",
    "rot_x",
    "rot_y",
    "rot_z",
    "zxy_to_matrix",
]


def _stack(rows: list[list[np.ndarray]]) -> np.ndarray:
    """3x3 nested lists of equally shaped arrays to one ``(..., 3, 3)`` array."""
    shape = np.broadcast_shapes(*(np.shape(x) for r in rows for x in r))
    out = np.empty((*shape, 3, 3))
    for i, r in enumerate(rows):
        for j, x in enumerate(r):
            out[..., i, j] = x
    return out


def rot_x(a: np.ndarray | float) -> np.ndarray:
    """Rotation by ``a`` radians about x (right-handed)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack([[o, z, z], [z, c, -s], [z, s, c]])


def rot_y(b: np.ndarray | float) -> np.ndarray:
    """Rotation by ``b`` radians about y (right-handed)."""
    b = np.asarray(b, dtype=float)
    c, s = np.cos(b), np.sin(b)
    o, z = np.ones_like(b), np.zeros_like(b)
    return _stack([[c, z, s], [z, o, z], [-s, z, c]])


def rot_z(g: np.ndarray | float) -> np.ndarray:
    """Rotation by ``g`` radians about z (right-handed)."""
    g = np.asarray(g, dtype=float)
    c, s = np.cos(g), np.sin(g)
    o, z = np.ones_like(g), np.zeros_like(g)
    return _stack([[c, -s, z], [s, c, z], [z, z, o]])


def euler_xyz_to_matrix(alpha, beta, gamma) -> np.ndarray:
    """The paper's ``R = Rx(alpha) Ry(beta) Rz(gamma)``."""
    return rot_x(alpha) @ rot_y(beta) @ rot_z(gamma)


def zxy_to_matrix(yaw, pitch, roll) -> np.ndarray:
    """Attitude ``Rz(yaw) @ Rx(pitch) @ Ry(roll)`` in closed form (vehicle to world)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    return _stack(
        [
            [cy * cr - sy * sp * sr, -sy * cp, cy * sr + sy * sp * cr],
            [sy * cr + cy * sp * sr, cy * cp, sy * sr - cy * sp * cr],
            [-cp * sr, sp, cp * cr],
        ]
    )


def matrix_to_euler_xyz(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`euler_xyz_to_matrix`, with ``beta`` in ``[-pi/2, pi/2]``.

    For ``R = Rx Ry Rz``: ``R[0, 2] = sin(beta)``, ``R[0, 0] = cos(beta) cos(gamma)``,
    ``R[0, 1] = -cos(beta) sin(gamma)``, ``R[1, 2] = -sin(alpha) cos(beta)``,
    ``R[2, 2] = cos(alpha) cos(beta)``.
    """
    R = np.asarray(R, dtype=float)
    beta = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    alpha = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    gamma = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    return alpha, beta, gamma


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` to rotation matrix (normalises first)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return _stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_vector_to_matrix(q_vec: np.ndarray) -> np.ndarray:
    """The rotation of a unit quaternion given by its vector part ``(x, y, z)`` with
    ``w >= 0`` (as the lake stores the true pose: ``truth_qx`` ...), ``(..., 3)`` to
    ``(..., 3, 3)``."""
    q_vec = np.asarray(q_vec, dtype=float)
    w = np.sqrt(np.clip(1.0 - (q_vec * q_vec).sum(axis=-1, keepdims=True), 0.0, None))
    return quat_to_matrix(np.concatenate([w, q_vec], axis=-1))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Uses the numerically stable branch per element (largest diagonal term).
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    which = np.argmax(cand, axis=-1)
    q = np.empty((m.shape[0], 4))
    for k in range(4):
        sel = which == k
        if not np.any(sel):
            continue
        r = m[sel]
        if k == 0:
            s = np.sqrt(1.0 + tr[sel]) * 2
            q[sel] = np.stack(
                [
                    0.25 * s,
                    (r[:, 2, 1] - r[:, 1, 2]) / s,
                    (r[:, 0, 2] - r[:, 2, 0]) / s,
                    (r[:, 1, 0] - r[:, 0, 1]) / s,
                ],
                axis=-1,
            )
        elif k == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[sel] = np.stack(
                [
                    (r[:, 2, 1] - r[:, 1, 2]) / s,
                    0.25 * s,
                    (r[:, 0, 1] + r[:, 1, 0]) / s,
                    (r[:, 0, 2] + r[:, 2, 0]) / s,
                ],
                axis=-1,
            )
        elif k == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[sel] = np.stack(
                [
                    (r[:, 0, 2] - r[:, 2, 0]) / s,
                    (r[:, 0, 1] + r[:, 1, 0]) / s,
                    0.25 * s,
                    (r[:, 1, 2] + r[:, 2, 1]) / s,
                ],
                axis=-1,
            )
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[sel] = np.stack(
                [
                    (r[:, 1, 0] - r[:, 0, 1]) / s,
                    (r[:, 0, 2] + r[:, 2, 0]) / s,
                    (r[:, 1, 2] + r[:, 2, 1]) / s,
                    0.25 * s,
                ],
                axis=-1,
            )
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(*shape, 4)


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rodrigues' formula; ``axis`` of shape ``(..., 3)`` need not be unit length."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.asarray(angle, dtype=float)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    K = _stack([[zero, -z, y], [z, zero, -x], [-y, x, zero]])
    s = np.sin(angle)[..., None, None]
    c = (1 - np.cos(angle))[..., None, None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + s * K + c * (K @ K)


def random_unit_quaternion(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Unit quaternions uniform on S^3 (hence rotations uniform on SO(3), Haar measure).

    A 4-D standard normal vector is isotropic, so its direction is uniform on S^3.
    """
    size = (4,) if n is None else (n, 4)
    q = rng.standard_normal(size)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Rotation matrices uniform on SO(3)."""
    return quat_to_matrix(random_unit_quaternion(rng, n))


def apply(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R @ v`` for stacks: ``R (..., 3, 3)``, ``v (..., 3)``."""
    return np.einsum("...ij,...j->...i", R, v)


def is_rotation(R: np.ndarray, atol: float = 1e-9) -> bool:
    """True when every matrix is orthonormal with determinant +1."""
    R = np.asarray(R, dtype=float)
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max() <= atol
    return bool(ortho and np.abs(np.linalg.det(R) - 1.0).max() <= atol)


def geodesic_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle (radians) of the rotation taking ``R1`` to ``R2``."""
    rel = np.swapaxes(R1, -1, -2) @ R2
    tr = rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2]
    return np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0))
