"""TUM RGB-D loader (also the layout the lsw synthetic generator writes).

Layout: ``rgb.txt`` and ``depth.txt`` ("timestamp path" per line, '#' comments),
optional ``groundtruth.txt`` ("timestamp tx ty tz qx qy qz qw"), images under ``rgb/`` and
``depth/`` (16-bit PNG, 5000 units per metre).

- Association as LoopSplat: for each colour timestamp the nearest depth within ``max_dt_depth``
  (0.02 s) and, if there is a ground truth, the nearest pose within ``max_dt_pose`` (0.08 s);
  colour frames without such a pose are dropped (``require_pose=False`` keeps them with
  ``c2w_gt=None``).
- A line whose timestamp does not increase over the previous line of its file is skipped
  with a logged warning.
- Intrinsics: ``intrinsics.yaml`` in the folder if present (keys fx, fy, cx, cy, width,
  height, optional depth_scale; no distortion), else ``calibration.txt`` (``fx fy cx cy``, the ETH3D
  SLAM benchmark's convention) or ``camera-intrinsics.txt`` (a 3x3 K) with the size of the first colour
  image (no distortion, depth 5000 units per metre), else the Freiburg camera named by the folder
  (freiburg1/2/3 or fr1/fr2/fr3) or by ``camera=``; fr1/fr2 are undistorted with OpenCV
  (bilinear for colour, nearest for depth; same K after undistortion). ``crop`` removes a
  border of pixels on every side (intrinsics shifted accordingly).
"""
from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import numpy as np

from lsw.geometry import make_pose, quat_to_rotmat
from lsw.io.datasets.base import FrameRecord, RGBDDataset
from lsw.io.types import Intrinsics

log = logging.getLogger("lsw.io")

# fx, fy, cx, cy and (k1, k2, p1, p2, k3), as in the LoopSplat / TUM configs
FREIBURG = {
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), None),
}
TUM_DEPTH_SCALE = 5000.0
_YAML_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


def read_tum_list(path, n_values: int, what: str):
    """Parse a TUM list file -> (timestamps (N,), rows list of N tuples of n_values strings/floats).

    Comment ('#') and blank lines are ignored; malformed lines raise ValueError naming file and
    line; lines whose timestamp does not increase are skipped with a warning.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} file not found")
    stamps, rows = [], []
    last = -math.inf
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < 1 + n_values:
            raise ValueError(f"{path}:{lineno}: expected {1 + n_values} fields, got {len(parts)}")
        try:
            t = float(parts[0])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: timestamp {parts[0]!r} is not a number") from None
        if not math.isfinite(t):
            raise ValueError(f"{path}:{lineno}: timestamp is not finite")
        if t <= last:
            log.warning("%s:%d: timestamp %.6f does not increase (previous %.6f); line skipped", path, lineno, t, last)
            continue
        last = t
        stamps.append(t)
        rows.append(parts[1:1 + n_values])
    return np.array(stamps, dtype=np.float64), rows


def nearest(sorted_stamps: np.ndarray, t: float) -> tuple[int, float]:
    """Index of the stamp nearest to t in a sorted array and the absolute difference."""
    j = int(np.searchsorted(sorted_stamps, t))
    cands = [k for k in (j - 1, j) if 0 <= k < len(sorted_stamps)]
    k = min(cands, key=lambda k: abs(sorted_stamps[k] - t))
    return k, abs(float(sorted_stamps[k]) - t)


def load_intrinsics_yaml(path) -> tuple[Intrinsics, float | None]:
    """Read an intrinsics.yaml (safe_load) -> (Intrinsics, depth_scale or None); ValueError naming the file."""
    from lsw.config_support import read_yaml_file

    path = Path(path)
    data = read_yaml_file(path)     # safe_load with size / nesting / alias bounds, errors naming the file
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping with keys {', '.join(_YAML_KEYS)}")
    missing = [k for k in _YAML_KEYS if k not in data]
    if missing:
        raise ValueError(f"{path}: missing key(s) {', '.join(missing)}")
    extra = sorted(set(data) - set(_YAML_KEYS) - {"depth_scale"})
    if extra:
        log.warning("%s: ignoring unknown key(s) %s", path, ", ".join(map(str, extra)))
    for k in list(_YAML_KEYS) + ["depth_scale"]:
        v = data.get(k)
        if k in data and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ValueError(f"{path}: {k} must be a number, got {v!r}")
    try:
        K = Intrinsics(*(data[k] for k in _YAML_KEYS))
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    ds = data.get("depth_scale")
    if ds is not None and not (math.isfinite(ds) and ds > 0):
        raise ValueError(f"{path}: depth_scale must be > 0, got {ds}")
    return K, (float(ds) if ds is not None else None)


TEXT_INTRINSICS = ("calibration.txt", "camera-intrinsics.txt")


def text_intrinsics(root) -> Intrinsics:
    """Intrinsics from ``calibration.txt`` (one line ``fx fy cx cy``: the ETH3D SLAM benchmark) or
    ``camera-intrinsics.txt`` (a 3x3 K, e.g. 3DMatch / 7-Scenes exports); the image size from the first
    colour image listed in ``rgb.txt``. ValueError naming the file."""
    from lsw.io.datasets.base import first_image_size, intrinsics_from_K, read_matrix
    root = Path(root)
    _, rows = read_tum_list(root / "rgb.txt", 1, "rgb list")
    size = first_image_size([root / r[0] for r in rows], "colour image")
    path = root / "calibration.txt"
    if path.is_file():
        fx, fy, cx, cy = read_matrix(path, (4,), "calibration (fx fy cx cy)")
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    else:
        path = root / "camera-intrinsics.txt"
        K = read_matrix(path, (3, 3), "camera intrinsics (3x3 K)")
        if abs(K[0, 1]) > 1e-9 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
            raise ValueError(f"{path}: not a pinhole K (expected [[fx 0 cx] [0 fy cy] [0 0 1]])")
    return intrinsics_from_K(K, *size, source=path)


def camera_from_name(name: str) -> str | None:
    m = re.search(r"(?:freiburg|fr)([123])(?![0-9])", name.lower())
    return f"fr{m.group(1)}" if m else None


class TUMDataset(RGBDDataset):
    kind = "tum"

    def __init__(self, root, *, stride=1, max_frames=None, crop=0, camera=None, intrinsics=None,
                 depth_scale=None, undistort=True, max_dt_depth=0.02, max_dt_pose=0.08,
                 require_pose=True, max_consecutive_bad=10, color_camera=None):
        root = Path(root)
        self._maps = None
        self.distortion = None
        yaml_path = root / "intrinsics.yaml"
        yaml_scale = None
        if intrinsics is not None:
            K = intrinsics if isinstance(intrinsics, Intrinsics) else Intrinsics(**intrinsics)
        elif yaml_path.is_file():
            K, yaml_scale = load_intrinsics_yaml(yaml_path)
        elif any((root / n).is_file() for n in TEXT_INTRINSICS):
            K = text_intrinsics(root)
        else:
            cam = camera or camera_from_name(root.resolve().name)
            if cam not in FREIBURG:
                raise ValueError(f"{root}: cannot tell the TUM camera (folder name has no freiburg1/2/3 and there "
                                 f"is no intrinsics.yaml, calibration.txt or camera-intrinsics.txt); pass "
                                 f"camera='fr1'|'fr2'|'fr3' or intrinsics")
            (fx, fy, cx, cy), dist = FREIBURG[cam]
            K = Intrinsics(fx, fy, cx, cy, 640, 480)
            if undistort and dist is not None:
                self.distortion = np.array(dist, dtype=np.float64)
        scale = depth_scale if depth_scale is not None else (yaml_scale or TUM_DEPTH_SCALE)

        t_rgb, rgb_rows = read_tum_list(root / "rgb.txt", 1, "rgb list")
        t_depth, depth_rows = read_tum_list(root / "depth.txt", 1, "depth list")
        if len(t_rgb) == 0 or len(t_depth) == 0:
            raise ValueError(f"{root}: rgb.txt or depth.txt lists no frames")
        gt_path = root / "groundtruth.txt"
        t_pose, poses = None, None
        if gt_path.is_file():
            t_pose, pose_rows = read_tum_list(gt_path, 7, "ground truth")
            poses = []
            for row in pose_rows:
                try:
                    v = np.array(row, dtype=np.float64)
                except ValueError:
                    raise ValueError(f"{gt_path}: non-numeric pose values {' '.join(row)}") from None
                poses.append(tum_vector_to_c2w(v))
            if len(t_pose) == 0:
                t_pose = None
        records = []
        no_depth = no_pose = 0
        for t, row in zip(t_rgb, rgb_rows):
            j, dt = nearest(t_depth, t)
            if dt > max_dt_depth:
                no_depth += 1
                continue
            c2w = None
            if t_pose is not None:
                k, dtp = nearest(t_pose, t)
                if dtp <= max_dt_pose:
                    c2w = poses[k]
                elif require_pose:
                    no_pose += 1
                    continue
            records.append(FrameRecord(root / row[0], root / depth_rows[j][0], float(t), c2w))
        if no_depth or no_pose:
            log.info("%s: dropped %d colour frames without depth within %.3f s and %d without a pose within %.3f s",
                     root, no_depth, max_dt_depth, no_pose, max_dt_pose)
        super().__init__(root, records, K, scale, stride=stride, max_frames=max_frames, crop=crop,
                         max_consecutive_bad=max_consecutive_bad,
                         color_camera=color_camera)

    def _image_transform(self):
        return "undistorts its images (Freiburg 1/2 camera)" if self.distortion is not None else None

    def _adjust(self, rgb, depth, rec):
        if self.distortion is None:
            return rgb, depth
        import cv2

        k = self.source_intrinsics
        if rgb.shape[:2] != (k.height, k.width) or depth.shape != (k.height, k.width):
            return rgb, depth  # the size check in the base class reports it
        if self._maps is None:
            self._maps = cv2.initUndistortRectifyMap(k.K, self.distortion, None, k.K, (k.width, k.height),
                                                     cv2.CV_32FC1)
        mx, my = self._maps
        rgb = cv2.remap(rgb, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        depth = cv2.remap(depth, mx, my, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return np.clip(rgb, 0.0, 1.0), depth


def tum_vector_to_c2w(v) -> np.ndarray:
    """(7,) tx ty tz qx qy qz qw -> (4,4) c2w (NaN-filled if the quaternion has zero or non-finite norm)."""
    v = np.asarray(v, dtype=np.float64)
    q = np.array([v[6], v[3], v[4], v[5]])
    n = np.linalg.norm(q)
    if not (np.isfinite(n) and n > 1e-12) or not np.all(np.isfinite(v[:3])):
        return np.full((4, 4), np.nan)
    return make_pose(quat_to_rotmat(q), v[:3])
