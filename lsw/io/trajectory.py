"""TUM trajectory text files: one ``t tx ty tz qx qy qz qw`` line per pose (camera-to-world).

Written with Python's shortest round-trip float repr (exact on reading back), single spaces, no
trailing spaces, atomically; readable by evo (``evo_ape tum gt.txt est.txt``).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from lsw.geometry import make_pose, quat_to_rotmat, rigid_error, rotmat_to_quat
from lsw.io.atomic import atomic_open


def _fmt(x: float) -> str:
    return repr(float(x))


def write_tum_trajectory(path, timestamps, c2w, rigid_tol: float = 1e-3) -> Path:
    """Write (N,) timestamps [s] and (N,4,4) c2w poses as a TUM trajectory; returns the Path.

    ValueError if shapes disagree, a value is not finite or a pose is not rigid (never writes a NaN).
    """
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    P = np.asarray(c2w, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"write_tum_trajectory({path}): c2w must be (N,4,4), got {P.shape}")
    if len(t) != len(P):
        raise ValueError(f"write_tum_trajectory({path}): {len(t)} timestamps for {len(P)} poses")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"write_tum_trajectory({path}): timestamps contain non-finite values")
    lines = []
    for k in range(len(P)):
        err = rigid_error(P[k])
        if not math.isfinite(err):
            raise ValueError(f"write_tum_trajectory({path}): pose {k} is not finite")
        if err > rigid_tol:
            raise ValueError(f"write_tum_trajectory({path}): pose {k} is not rigid (error {err:.2e})")
        w, x, y, z = rotmat_to_quat(P[k, :3, :3])
        tx, ty, tz = P[k, :3, 3]
        lines.append(" ".join(_fmt(v) for v in (t[k], tx, ty, tz, x, y, z, w)))
    with atomic_open(path, "w") as f:
        f.write("".join(line + "\n" for line in lines))
    return Path(path)


def read_tum_trajectory(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (timestamps (N,) float64, c2w (N,4,4) float64).

    '#' comments and blank lines are ignored; commas are accepted as separators. Malformed or
    non-finite lines and zero quaternions raise ValueError naming the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: trajectory file not found")
    ts, poses = [], []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 values (t tx ty tz qx qy qz qw), got {len(parts)}")
        try:
            v = np.array(parts, dtype=np.float64)
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value") from None
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{path}:{lineno}: non-finite value")
        q = np.array([v[7], v[4], v[5], v[6]])
        if np.linalg.norm(q) < 1e-12:
            raise ValueError(f"{path}:{lineno}: zero quaternion")
        ts.append(v[0])
        poses.append(make_pose(quat_to_rotmat(q), v[1:4]))
    return np.array(ts, dtype=np.float64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)
