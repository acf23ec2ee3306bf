"""Microsoft 7-Scenes frame folders.

Layout: one folder of ``frame-NNNNNN.color.png`` (or ``.jpg``), ``frame-NNNNNN.depth.png``
(16-bit millimetres; 0 = no measurement, 65535 = invalid -> 0) and ``frame-NNNNNN.pose.txt``
(4x4 camera-to-world, metres), optional ``camera-intrinsics.txt`` (3x3 K); default
fx = fy = 585, cx = 320, cy = 240 at 640x480. A ``seq-XX`` folder of the original dataset has
exactly this layout.

Colour and depth come from two cameras and are **not registered** (edges are 10-25 px apart).
The K above is the depth camera's (the SLAM camera: the KinectFusion reference poses follow it).
By default the colour is registered onto the depth camera (:mod:`lsw.io.color_registration`) with
``SEVENSCENES_COLOR_CAMERA``, the published estimate: colour focal length 525.5 px (the
structure-from-motion pseudo ground truth of Brachmann, Humenberger, Rother, Sattler, "On the
Limits of Pseudo Ground Truth in Visual Camera Re-localisation", ICCV 2021; published estimates
range 525-533 px), principal point at the image centre, the colour camera's centre 2.56 cm from
the depth camera's along camera x (the depth-to-colour offset of the same work, 2.56 cm mostly along
x; its 0.67 deg rotation is left out, its axis is not published). The direction, colour centre at
+x of the depth camera (``T_color_depth`` translation -0.0256 m in x), is what ``lsw calibrate``
finds on redkitchen frames 0-499 (f = 525.4 px, colour centre 3.0 cm at +x, 0.6 cm at -y; see
docs/camera-model.md); it applies to 640x480 frames (other sizes: registered unless a file says otherwise).
A ``color_camera.yaml`` in the folder replaces it; ``color_camera="registered"``
(``--set input.color_camera=registered``) treats colour and depth as one camera with this K, the
approximation of the usual 7-Scenes RGB-D SLAM evaluations. No timestamps: the timestamp is the
frame number / 30 (the sensor rate, 30 Hz).
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from lsw.io.datasets.base import (FrameRecord, RGBDDataset, first_image_size, intrinsics_from_K, read_matrix,
                                  try_read_pose)
from lsw.io.types import ColorCamera, Intrinsics

log = logging.getLogger("lsw.io")
SEVENSCENES_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
SEVENSCENES_COLOR_CAMERA = ColorCamera(
    Intrinsics(525.5, 525.5, 319.5, 239.5, 640, 480),
    np.array([[1.0, 0.0, 0.0, -0.0256], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]),
    "7-Scenes published estimate (Brachmann et al., ICCV 2021: colour f 525.5 px, 2.56 cm along x; "
    "direction from lsw calibrate)")
_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")


class SevenScenesDataset(RGBDDataset):
    kind = "7scenes"
    depth_invalid_value = 65535
    default_color_camera = SEVENSCENES_COLOR_CAMERA

    def _default_color_camera(self, intrinsics):
        k = SEVENSCENES_COLOR_CAMERA.intrinsics
        if (intrinsics.width, intrinsics.height) == (k.width, k.height):
            return SEVENSCENES_COLOR_CAMERA
        log.info("%s: %dx%d frames, not the Kinect's %dx%d: colour taken as registered (no default colour camera)",
                 self.root, intrinsics.width, intrinsics.height, k.width, k.height)
        return None

    def __init__(self, root, *, stride=1, max_frames=None, crop=0, intrinsics=None, depth_scale=1000.0,
                 max_consecutive_bad=10, color_camera=None):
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
            w, h = first_image_size([r.rgb_path for r in records], "colour image")   # 7-Scenes: the same size
            K = intrinsics_from_K(read_matrix(kp, (3, 3), "intrinsics"), w, h, str(kp))
        else:
            K = SEVENSCENES_INTRINSICS
        super().__init__(root, records, K, depth_scale, stride=stride, max_frames=max_frames, crop=crop,
                         max_consecutive_bad=max_consecutive_bad,
                         color_camera=color_camera)
