"""Batched SO(3) maps of the pose-graph solver: (N,3) tangents and (N,3,3) rotations at once."""
from __future__ import annotations

import numpy as np

from lsw.slam.pgo.graph import rotmat_to_quat_b


def skew_b(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def so3_exp_b(phi: np.ndarray) -> np.ndarray:
    """Rotation vectors (M,3) -> rotation matrices (M,3,3) (Rodrigues, Taylor near 0)."""
    th2 = np.einsum("mi,mi->m", phi, phi)
    th = np.sqrt(th2)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    K = skew_b(phi)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def so3_log_b(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (M,3,3) -> rotation vectors (M,3); robust near 0 and near π."""
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    w = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=-1)
    s = np.sqrt(np.einsum("mi,mi->m", w, w))                      # sin θ
    th = np.arctan2(s, np.clip((tr - 1.0) * 0.5, -1.0, 1.0))      # accurate for all θ, unlike arccos
    small = th < 1e-6
    f = np.where(small, 1.0 + th**2 / 6.0, th / np.where(small, 1.0, s))
    out = w * f[:, None]
    near_pi = np.pi - th < 1e-4
    if np.any(near_pi):  # axis from the symmetric part (sin θ ≈ 0 makes w useless)
        for m in np.flatnonzero(near_pi):
            B = 0.5 * (R[m] + np.eye(3))
            k = int(np.argmax(np.diag(B)))
            axis = B[:, k] / np.sqrt(max(B[k, k], 1e-12))
            axis /= np.linalg.norm(axis)
            if axis @ w[m] < 0:
                axis = -axis
            out[m] = axis * th[m]
    return out


def so3_right_jacobian_inv_b(phi: np.ndarray) -> np.ndarray:
    """Jr⁻¹(φ) (M,3,3): Log(Exp(φ) Exp(δ)) ≈ φ + Jr⁻¹(φ) δ."""
    th2 = np.einsum("mi,mi->m", phi, phi)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    # 1/θ² − (1 + cos θ)/(2θ sin θ) = 1/θ² − 1/(2θ tan(θ/2)), finite up to θ = π
    c = np.where(small, 1.0 / 12.0 + th2 / 720.0, 1.0 / ths**2 - 1.0 / (2.0 * ths * np.tan(0.5 * ths)))
    K = skew_b(phi)
    return np.eye(3) + 0.5 * K + c[:, None, None] * (K @ K)


def _quat_vec_b(R: np.ndarray) -> np.ndarray:
    """Vector part (x, y, z) of the unit quaternion (w >= 0) of each rotation (M,3,3)."""
    return rotmat_to_quat_b(R)[:, 1:]
