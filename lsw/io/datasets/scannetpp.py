"""ScanNet++ DSLR undistorted export, the layout LoopSplat's ScanNetPP loader reads.

Supported layout (one scene folder; nothing else — no iPhone stream, no raw fisheye images):

- ``dslr/nerfstudio/transforms_undistorted.json``: top-level pinhole ``fl_x, fl_y, cx, cy, w, h``
  and lists ``frames`` (train) / ``test_frames`` (test) of ``{"file_path": NAME,
  "transform_matrix": 4x4}`` (nerfstudio / OpenGL convention);
- ``dslr/undistorted_images/NAME`` (colour) and ``dslr/undistorted_depths/NAME`` with the
  extension replaced by ``.png`` (16-bit, 1000 units per metre, rendered from the laser scan);
- optional ``dslr/train_test_lists.json`` (``{"train": [...], "test": [...]}``) giving the
  frame order; without it the order of the json lists is used.

Poses are converted as LoopSplat does: ``c2w = P @ M @ P.T`` with ``P = diag(1, -1, -1, 1)``.
``split`` is "train" (default, LoopSplat's ``use_train_split``), "test" or "all" (train then
test). ``image_scale`` resizes colour (bilinear) and depth (nearest) and scales the intrinsics;
LoopSplat's configs use 0.5 (1752x1168 -> 876x584). Timestamps are positions in the split.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lsw.io.datasets.base import FrameRecord, RGBDDataset
from lsw.io.text_file import read_text_file
from lsw.io.types import Intrinsics

SCANNETPP_DEPTH_SCALE = 1000.0
_P = np.diag([1.0, -1.0, -1.0, 1.0])
_MAX_JSON_BYTES = 256 << 20   # the transforms of ~10^5 frames


def _load_json(path):
    path = Path(path)
    text = read_text_file(path, _MAX_JSON_BYTES, "a ScanNet++ index", missing=f"{path}: file not found")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise ValueError(f"{path}: not valid JSON (nested too deeply)") from None
    except ValueError as e:   # e.g. an integer of more than 4300 digits
        raise ValueError(f"{path}: not valid JSON ({e})") from None


class ScanNetPPDataset(RGBDDataset):
    kind = "scannetpp"

    def __init__(self, root, *, stride=1, max_frames=None, crop=0, split="train", image_scale=1.0,
                 depth_scale=None, max_consecutive_bad=10, color_camera=None):
        root = Path(root)
        dslr = root / "dslr"
        tpath = dslr / "nerfstudio" / "transforms_undistorted.json"
        meta = _load_json(tpath)
        if not isinstance(meta, dict):
            raise ValueError(f"{tpath}: expected a JSON object")
        if split not in ("train", "test", "all"):
            raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
        try:
            K = Intrinsics(meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"], meta["w"], meta["h"])
        except KeyError as e:
            raise ValueError(f"{tpath}: missing key {e}") from None
        except (ValueError, TypeError, OverflowError) as e:   # TypeError: a list / null / object for a number
            raise ValueError(f"{tpath}: bad camera intrinsics ({e})") from None
        keys = {"train": ["frames"], "test": ["test_frames"], "all": ["frames", "test_frames"]}[split]
        lists_path = dslr / "train_test_lists.json"
        lists = _load_json(lists_path) if lists_path.is_file() else None
        if lists is not None and not (isinstance(lists, dict) and all(
                isinstance(lists.get(k, []), list) and all(isinstance(n, str) for n in lists.get(k, []))
                for k in ("train", "test"))):
            raise ValueError(f"{lists_path}: expected {{\"train\": [names], \"test\": [names]}}")
        records = []
        for key in keys:
            frames = meta.get(key, [])
            if not isinstance(frames, list):
                raise ValueError(f"{tpath}: {key!r} must be a list")
            by_name = {}
            for f in frames:
                if not isinstance(f, dict) or "file_path" not in f or "transform_matrix" not in f:
                    raise ValueError(f"{tpath}: every entry of {key!r} needs file_path and transform_matrix")
                by_name[str(f["file_path"])] = f
            names = list(by_name)
            if lists is not None:
                names = list(lists.get("train" if key == "frames" else "test", []))
            for name in names:
                if name not in by_name:
                    raise ValueError(f"{lists_path}: {name} is not in {tpath.name} {key!r}")
                try:
                    M = np.array(by_name[name]["transform_matrix"], dtype=np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"{tpath}: transform_matrix of {name} is not numeric") from None
                if M.shape != (4, 4):
                    raise ValueError(f"{tpath}: transform_matrix of {name} has shape {M.shape}, expected 4x4")
                depth_name = str(Path(name).with_suffix(".png"))
                records.append(FrameRecord(dslr / "undistorted_images" / name, dslr / "undistorted_depths" / depth_name,
                                           float(len(records)), _P @ M @ _P.T))
        if not (isinstance(image_scale, (int, float)) and image_scale > 0):
            raise ValueError(f"image_scale must be > 0, got {image_scale!r}")
        self.image_scale = float(image_scale)
        self._full = K
        if self.image_scale != 1.0:
            K = K.scaled(self.image_scale)
        super().__init__(root, records, K, depth_scale or SCANNETPP_DEPTH_SCALE, stride=stride,
                         max_frames=max_frames, crop=crop, max_consecutive_bad=max_consecutive_bad,
                         color_camera=color_camera)

    def _image_transform(self):
        return f"resizes its images (image_scale {self.image_scale:g})" if self.image_scale != 1.0 else None

    def _adjust(self, rgb, depth, rec):
        k = self.source_intrinsics
        if self.image_scale == 1.0:
            return rgb, depth
        import cv2

        if rgb.shape[:2] == (self._full.height, self._full.width):
            rgb = cv2.resize(rgb, (k.width, k.height), interpolation=cv2.INTER_LINEAR)
        if depth.shape == (self._full.height, self._full.width):
            depth = cv2.resize(depth, (k.width, k.height), interpolation=cv2.INTER_NEAREST)
        return rgb, depth
