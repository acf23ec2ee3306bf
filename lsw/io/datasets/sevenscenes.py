"""Microsoft 7-Scenes frame folders.

Layout: one folder of ``frame-NNNNNN.color.png`` (or ``.jpg``), ``frame-NNNNNN.depth.png``
(16-bit millimetres; 0 = no measurement, 65535 = invalid -> 0) and ``frame-NNNNNN.pose.txt``
(4x4 camera-to-world, metres), optional ``camera-intrinsics.txt`` (3x3 K); default
fx = fy = 585, cx = 320, cy = 240 at 640x480. A ``seq-XX`` folder of the original dataset has
exactly this layout.

Colour and depth come from two cameras and are **not registered** (edges are 10-25 px apart).
This loader returns them as stored, both with the one K above — the approximation every
7-Scenes RGB-D SLAM evaluation makes; expect colour/depth misalignment at edges. No
timestamps: the timestamp is the frame number / 30 (the sensor rate, 30 Hz).
"""
from __future__ import annotations

import re
from pathlib import Path

from lsw.io.datasets.base import (FrameRecord, RGBDDataset, first_image_size, intrinsics_from_K, read_matrix,
                                  try_read_pose)
from lsw.io.types import Intrinsics

SEVENSCENES_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")


class SevenScenesDataset(RGBDDataset):
    kind = "7scenes"
    depth_invalid_value = 65535

    def __init__(self, root, *, stride=1, max_frames=None, crop=0, intrinsics=None, depth_scale=1000.0,
                 max_consecutive_bad=10):
        root = Path(root)
        by_num = {}
        for p in sorted(root.iterdir()) if root.is_dir() else []:
            m = _COLOR.match(p.name)
            if m and (int(m.group(1)) not in by_num or m.group(2) == "png"):  # png wins over jpg
                by_num[int(m.group(1))] = (int(m.group(1)), m.group(1), p)
        if not by_num:
            raise ValueError(f"{root}: no frame-NNNNNN.color.png|jpg files")
        found = sorted(by_num.values())
        records = []
        for num, digits, p in found:
            pose_path = root / f"frame-{digits}.pose.txt"
            c2w, err = try_read_pose(pose_path)
            records.append(FrameRecord(p, root / f"frame-{digits}.depth.png", num / 30.0, c2w, err))
        if intrinsics is not None:
            K = intrinsics if isinstance(intrinsics, Intrinsics) else Intrinsics(**intrinsics)
        elif (root / "camera-intrinsics.txt").is_file():
            kp = root / "camera-intrinsics.txt"
            w, h = first_image_size([r.rgb_path for r in records], "colour image")
            K = intrinsics_from_K(read_matrix(kp, (3, 3), "intrinsics"), w, h, str(kp))
        else:
            K = SEVENSCENES_INTRINSICS
        super().__init__(root, records, K, depth_scale, stride=stride, max_frames=max_frames, crop=crop,
                         max_consecutive_bad=max_consecutive_bad)
