"""Rigid-body and pinhole-camera maths on the host (NumPy, float64).

Conventions (used across lsw):
- Poses are 4x4 float64 homogeneous matrices. ``c2w`` maps camera to world, ``T_cw`` world to camera.
- se(3) tangent vectors are 6-vectors ordered **translation first**: ``xi = (rho, phi)``, and
  ``se3_exp(xi)`` is the 4x4 matrix ``[[Exp(phi), V(phi) rho], [0, 1]]``.
- Quaternions are ``(w, x, y, z)``; a quaternion does not need to be normalised on input.
- Pinhole cameras: OpenCV axes, the centre of pixel (u, v) at image coordinates (u, v) exactly.
"""
from __future__ import annotations

import math

import numpy as np

_EPS = 1e-12


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3,3) cross-product matrix [v]x."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] -> rotation matrix (3,3) (Rodrigues)."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta**2 * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3,3) -> rotation vector (3,) [rad], robust near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos_t = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    theta = float(np.arccos(cos_t))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w * (1.0 + theta**2 / 6.0)
    if np.pi - theta < 1e-4:
        # near pi: axis from the symmetric part
        B = 0.5 * (R + np.eye(3))
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / np.sqrt(max(B[k, k], _EPS))
        axis /= np.linalg.norm(axis)
        if axis @ w < 0:
            axis = -axis
        return axis * theta
    return w * (theta / (2.0 * np.sin(theta)))


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """V(phi) (3,3): the matrix with se3_exp translation = V(phi) @ rho."""
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * K
            + (theta - np.sin(theta)) / theta**3 * K @ K)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Tangent (6,) = (rho, phi), translation first -> 4x4 pose."""
    xi = np.asarray(xi, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[3:])
    T[:3, 3] = so3_left_jacobian(xi[3:]) @ xi[:3]
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """4x4 pose -> tangent (6,) = (rho, phi)."""
    T = np.asarray(T, dtype=np.float64)
    phi = so3_log(T[:3, :3])
    rho = np.linalg.solve(so3_left_jacobian(phi), T[:3, 3])
    return np.concatenate([rho, phi])


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (exact, no general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3,3) rotation and (3,) translation -> 4x4 pose."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Quaternion(s) (..., 4) as (w, x, y, z), normalised here -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) as (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, M in enumerate(flat):
        tr = M[0, 0] + M[1, 1] + M[2, 2]
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q = [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
        elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
            s = np.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2]) * 2
            q = [(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
        elif M[1, 1] > M[2, 2]:
            s = np.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2]) * 2
            q = [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1]) * 2
            q = [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = -q if q[0] < 0 else q
    return out.reshape(R.shape[:-2] + (4,))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) wxyz quaternions: rotation a after b."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to a 3x3 matrix, via SVD with det = +1."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rigid_error(T: np.ndarray) -> float:
    """How far a 4x4 matrix is from a rigid transform: max of |R^T R - I|, |det R - 1|, |last row - e4|."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return float("inf")
    R = T[:3, :3]
    return float(max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0),
                     np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max()))


def check_rigid(T: np.ndarray, name: str = "pose", tol: float = 1e-4) -> np.ndarray:
    """Return T as float64 (4,4) or raise ValueError naming ``name`` if it is not a finite rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains non-finite values")
    err = rigid_error(T)
    if err > tol:
        raise ValueError(f"{name}: not a rigid transform (orthonormality/det error {err:.2e} > {tol:.0e})")
    return T


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    return float(np.degrees(np.linalg.norm(so3_log(R))))


def scale_pinhole(fx: float, fy: float, cx: float, cy: float, width: int, height: int, scale) -> tuple:
    """(fx, fy, cx, cy, width, height) of the image resampled by ``scale`` = output size / input size (a
    float, or (sx, sy)); 1/f for a box downscale by the integer factor f.

    The one intrinsics-scaling rule of lsw (``Intrinsics.scaled``, ``Camera.from_intrinsics``): with pixel
    centres at integer coordinates, output pixel u' covers input pixels u'/s − ½ … u'/s + 1/s − ½, so
    f' = f·s and c' = (c + ½)·s − ½ (for f = 2: input pixels 2u', 2u'+1, centre 2u' + ½). Size:
    floor(W·s) × floor(H·s) (at least 1), the size ``lsw.slam.submap.downscale_rgb`` /
    ``downscale_depth`` produce for s = 1/f (the last W mod f columns are dropped, which moves no pixel).
    A scale of exactly 1 returns the values unchanged (bit for bit)."""
    sx, sy = (scale, scale) if np.isscalar(scale) else scale
    sx, sy = float(sx), float(sy)
    if not (sx > 0 and sy > 0 and math.isfinite(sx) and math.isfinite(sy)):
        raise ValueError(f"scale: must be finite and > 0, got {scale!r}")

    def axis(f, c, n, s):
        if s == 1.0:
            return float(f), float(c), int(n)
        return f * s, (c + 0.5) * s - 0.5, max(1, int(math.floor(n * s + 1e-6)))

    fx, cx, width = axis(fx, cx, width, sx)
    fy, cy, height = axis(fy, cy, height, sy)
    return fx, fy, cx, cy, width, height
