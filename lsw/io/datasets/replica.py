"""Replica in the NICE-SLAM layout (as used by LoopSplat).

Layout: ``results/frame%06d.jpg`` (colour), ``results/depth%06d.png`` (16-bit, 6553.5 units
per metre), ``traj.txt`` with one camera-to-world 4x4 per line (16 numbers, row-major), line k
for frame k. Default intrinsics fx=fy=600, cx=599.5, cy=339.5 at 1200x680 (override with
``intrinsics=``, an :class:`Intrinsics` or a dict of its fields). Timestamps are frame numbers.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lsw.io.datasets.base import FrameRecord, RGBDDataset, sorted_files
from lsw.io.types import Intrinsics

REPLICA_INTRINSICS = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
REPLICA_DEPTH_SCALE = 6553.5


def read_traj_txt(path) -> np.ndarray:
    """traj.txt -> (N,4,4) float64; ValueError naming file and line if a line has not 16 numbers."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: trajectory file not found")
    poses = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 16:
            raise ValueError(f"{path}:{lineno}: expected 16 numbers, got {len(parts)}")
        try:
            poses.append(np.array(parts, dtype=np.float64).reshape(4, 4))
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value") from None
    return np.array(poses).reshape(-1, 4, 4)


class ReplicaDataset(RGBDDataset):
    kind = "replica"

    def __init__(self, root, *, stride=1, max_frames=None, crop=0, intrinsics=None, depth_scale=None,
                 max_consecutive_bad=10, color_camera=None):
        root = Path(root)
        res = root / "results"
        colors = sorted_files(res, ["frame*.jpg", "frame*.png"])
        depths = {int(re.findall(r"\d+", p.stem)[-1]): p for p in sorted_files(res, ["depth*.png"])}
        if not colors:
            raise ValueError(f"{res}: no frame*.jpg colour images")
        traj = root / "traj.txt"
        poses = read_traj_txt(traj) if traj.is_file() else None
        records = []
        for p in colors:
            num = int(re.findall(r"\d+", p.stem)[-1])
            c2w = None
            if poses is not None:
                if num >= len(poses):
                    raise ValueError(f"{traj}: has {len(poses)} poses but {p.name} needs pose {num}")
                c2w = poses[num]
            # a missing depth file is reported when the frame is read
            records.append(FrameRecord(p, depths.get(num, res / f"depth{num:06d}.png"), float(num), c2w))
        if intrinsics is None:
            K = REPLICA_INTRINSICS
        else:
            K = intrinsics if isinstance(intrinsics, Intrinsics) else Intrinsics(**intrinsics)
        super().__init__(root, records, K, depth_scale or REPLICA_DEPTH_SCALE, stride=stride,
                         max_frames=max_frames, crop=crop, max_consecutive_bad=max_consecutive_bad,
                         color_camera=color_camera)
