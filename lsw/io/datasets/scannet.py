"""ScanNet exported frames (the output of the ScanNet ``SensReader``), as used by LoopSplat.

Layout: ``color/N.jpg``, ``depth/N.png`` (16-bit, 1000 units per metre), ``pose/N.txt``
(4x4 camera-to-world), ``intrinsic/intrinsic_depth.txt`` (4x4 or 3x3 K of the depth camera)
or, if absent, ``intrinsic/intrinsic_color.txt`` (scaled to the depth size).
The colour image is resized (bilinear) to the depth size, so frames come at the depth
resolution with depth intrinsics. Frames whose pose file holds -inf/NaN (ScanNet marks lost
tracking so) are dropped when the dataset is opened, with one logged warning. Timestamps are
frame numbers.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from lsw.io.datasets.base import (FrameRecord, RGBDDataset, first_image_size, intrinsics_from_K, read_matrix,
                                  sorted_files, try_read_pose)

log = logging.getLogger("lsw.io")
SCANNET_DEPTH_SCALE = 1000.0


class ScanNetDataset(RGBDDataset):
    kind = "scannet"

    def __init__(self, root, *, stride=1, max_frames=None, crop=0, depth_scale=None, max_consecutive_bad=10,
                 color_camera=None):
        root = Path(root)
        colors = sorted_files(root / "color", ["*.jpg", "*.png"])
        if not colors:
            raise ValueError(f"{root / 'color'}: no colour images")
        records, dropped = [], []
        for p in colors:
            pose_path = root / "pose" / f"{p.stem}.txt"
            c2w, err = try_read_pose(pose_path)
            if c2w is not None and not np.all(np.isfinite(c2w)):
                dropped.append(pose_path)
                continue
            records.append(FrameRecord(p, root / "depth" / f"{p.stem}.png", float(int(p.stem))
                                       if p.stem.isdecimal() else float(len(records)), c2w, err))
        if dropped:
            log.warning("%s: dropped %d frames with non-finite poses (first: %s)", root, len(dropped), dropped[0])
        if not records:
            raise ValueError(f"{root}: no frame has a finite pose")
        # the depth size comes from the first readable depth image
        depth_w, depth_h = first_image_size([r.depth_path for r in records], "depth image")
        k_depth = root / "intrinsic" / "intrinsic_depth.txt"
        k_color = root / "intrinsic" / "intrinsic_color.txt"
        if k_depth.is_file():
            K = intrinsics_from_K(_read_K(k_depth), depth_w, depth_h, str(k_depth))
        elif k_color.is_file():
            cw, ch = first_image_size([r.rgb_path for r in records], "colour image")
            K = intrinsics_from_K(_read_K(k_color), cw, ch, str(k_color)).scaled((depth_w / cw, depth_h / ch))
            K = type(K)(K.fx, K.fy, K.cx, K.cy, depth_w, depth_h)
        else:
            raise FileNotFoundError(f"{root / 'intrinsic'}: neither intrinsic_depth.txt nor intrinsic_color.txt found")
        super().__init__(root, records, K, depth_scale or SCANNET_DEPTH_SCALE, stride=stride,
                         max_frames=max_frames, crop=crop, max_consecutive_bad=max_consecutive_bad,
                         color_camera=color_camera)

    def _adjust(self, rgb, depth, rec):
        if rgb.shape[:2] != depth.shape:
            import cv2

            rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_LINEAR)
        return rgb, depth


def _read_K(path) -> np.ndarray:
    vals = Path(path).read_text(encoding="utf-8", errors="replace").split()
    n = len(vals)
    if n not in (9, 16):
        raise ValueError(f"{path}: expected a 3x3 or 4x4 matrix, got {n} numbers")
    return read_matrix(path, (3, 3) if n == 9 else (4, 4), "intrinsics")
