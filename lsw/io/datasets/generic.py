"""Generic RGB-D folder: ``rgb/`` and ``depth/`` with intrinsics given by the caller.

- Images: ``rgb/*.png|jpg`` and ``depth/*.png|tif|tiff|exr`` sorted by the last number in the
  name (then by name); paired by file stem when both folders have the same stems, else by
  position when they have the same count (else ValueError).
- Intrinsics: options ``fx, fy, cx, cy, depth_scale`` (stored depth units per metre) — all
  required (a float32 TIFF/EXR depth is divided by depth_scale too: pass 1 for metres) —
  or an ``intrinsics.yaml`` in the folder (same keys as the TUM loader, with
  depth_scale). Width and height come from the first depth image (the intrinsics are the depth
  camera's; a ``color_camera.yaml`` describes a colour camera of another size).
- Poses (optional): ``poses=PATH`` or, if present, ``groundtruth.txt`` — a TUM trajectory
  ("t tx ty tz qx qy qz qw") with exactly one line per frame, in order (its timestamps are
  used) — or a ``pose/`` folder of per-frame 4x4 camera-to-world text files named like the
  colour images (``pose/STEM.txt``). Without poses ``c2w_gt`` is None and timestamps are
  positions.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lsw.io.datasets.base import FrameRecord, RGBDDataset, first_image_size, sorted_files, try_read_pose
from lsw.io.datasets.tum import load_intrinsics_yaml, read_tum_list, tum_vector_to_c2w
from lsw.io.types import Intrinsics

_RGB = ["*.png", "*.jpg", "*.jpeg"]
_DEPTH = ["*.png", "*.tif", "*.tiff", "*.exr"]


class GenericDataset(RGBDDataset):
    kind = "generic"

    def __init__(self, root, *, fx=None, fy=None, cx=None, cy=None, depth_scale=None, poses=None, stride=1,
                 max_frames=None, crop=0, max_consecutive_bad=10, color_camera=None):
        root = Path(root)
        rgbs = sorted_files(root / "rgb", _RGB)
        depths = sorted_files(root / "depth", _DEPTH)
        if not rgbs:
            raise ValueError(f"{root / 'rgb'}: no colour images (*.png, *.jpg)")
        if not depths:
            raise ValueError(f"{root / 'depth'}: no depth images (*.png, *.tif, *.exr)")
        if [p.stem for p in rgbs] == [p.stem for p in depths] or len(rgbs) == len(depths):
            pairs = list(zip(rgbs, depths))
        elif {p.stem for p in rgbs} <= {p.stem for p in depths}:
            dmap = {p.stem: p for p in depths}
            pairs = [(p, dmap[p.stem]) for p in rgbs]
        else:
            raise ValueError(f"{root}: cannot pair {len(rgbs)} colour with {len(depths)} depth images "
                             f"(neither the same stems nor the same count)")
        opts = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "depth_scale": depth_scale}
        yaml_path = root / "intrinsics.yaml"
        if all(v is None for v in opts.values()) and yaml_path.is_file():
            K_yaml, scale = load_intrinsics_yaml(yaml_path)
            if scale is None:
                raise ValueError(f"{yaml_path}: a generic folder needs depth_scale in intrinsics.yaml")
            K = K_yaml
        else:
            missing = [k for k, v in opts.items() if v is None]
            if missing:
                raise ValueError(f"{root}: a generic RGB-D folder needs the intrinsics option(s) {', '.join(missing)} "
                                 f"(fx, fy, cx, cy in pixels, depth_scale in stored units per metre)")
            w, h = first_image_size([p[1] for p in pairs], "depth image")   # the depth camera's (= colour if registered)
            K = Intrinsics(fx, fy, cx, cy, w, h)
            scale = depth_scale

        traj = Path(poses) if poses is not None else (root / "groundtruth.txt")
        records = []
        if traj.is_file():
            stamps, rows = read_tum_list(traj, 7, "pose list")
            if len(stamps) != len(pairs):
                raise ValueError(f"{traj}: has {len(stamps)} poses for {len(pairs)} frames (need one per frame)")
            for (rp, dp), t, row in zip(pairs, stamps, rows):
                try:
                    v = np.array(row, dtype=np.float64)
                except ValueError:
                    raise ValueError(f"{traj}: non-numeric pose values {' '.join(row)}") from None
                records.append(FrameRecord(rp, dp, float(t), tum_vector_to_c2w(v)))
        elif poses is not None and not Path(poses).is_dir():
            raise FileNotFoundError(f"{poses}: pose file or folder not found")
        else:
            pose_dir = Path(poses) if poses is not None else root / "pose"
            for k, (rp, dp) in enumerate(pairs):
                c2w, err = try_read_pose(pose_dir / f"{rp.stem}.txt") if pose_dir.is_dir() else (None, None)
                records.append(FrameRecord(rp, dp, float(k), c2w, err))
        super().__init__(root, records, K, scale, stride=stride, max_frames=max_frames, crop=crop,
                         max_consecutive_bad=max_consecutive_bad,
                         color_camera=color_camera)
