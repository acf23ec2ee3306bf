"""Records shared by the loaders and the SLAM core: camera intrinsics and one RGB-D frame.

Conventions: OpenCV pinhole camera (x right, y down, z forward), pixel centres at integer
coordinates, metres; colour float32 RGB in [0, 1]; depth float32 metres with 0 = invalid;
poses 4x4 float64 camera-to-world.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height`` pixels.

    Raises ValueError unless fx, fy > 0, cx, cy finite and width, height positive integers.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"Intrinsics.{name}: expected a number, got {getattr(self, name)!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"Intrinsics.{name}: must be finite, got {v}")
            object.__setattr__(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Intrinsics: focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer() or int(v) <= 0:
                raise ValueError(f"Intrinsics.{name}: must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))

    @property
    def K(self) -> np.ndarray:
        """(3,3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor) -> "Intrinsics":
        """Intrinsics of the image resized by ``factor`` = output size / input size (a float, or
        (sx, sy)); ``1 / f`` for a box downscale by the integer factor f.

        ``lsw.geometry.scale_pinhole``, the one scaling rule: pixel centres at integer coordinates,
        so f' = f·s, c' = (c + 0.5)·s − 0.5; size floor(W·s) × floor(H·s) (what
        ``lsw.slam.submap.downscale_rgb`` / ``downscale_depth`` make for s = 1/f).
        """
        from lsw.geometry import scale_pinhole
        try:
            return Intrinsics(*scale_pinhole(self.fx, self.fy, self.cx, self.cy, self.width, self.height, factor))
        except ValueError as exc:
            raise ValueError(f"Intrinsics.scaled: {exc}") from None

    def cropped(self, border: int) -> "Intrinsics":
        """Intrinsics after removing ``border`` pixels on every side."""
        b = int(border)
        if b < 0 or 2 * b >= min(self.width, self.height):
            raise ValueError(f"Intrinsics.cropped: border {border} is invalid for {self.width}x{self.height}")
        return Intrinsics(self.fx, self.fy, self.cx - b, self.cy - b, self.width - 2 * b, self.height - 2 * b)


@dataclass
class Frame:
    """One RGB-D frame.

    index: position in the dataset (0..len-1, after stride/max_frames);
    timestamp: seconds (TUM) or the source frame number for datasets without timestamps;
    rgb: (H,W,3) float32 in [0,1]; depth: (H,W) float32 metres, 0 = invalid;
    c2w_gt: (4,4) float64 camera-to-world ground truth or None;
    source: the file the colour came from (for messages), "" if none.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    c2w_gt: np.ndarray | None = None
    source: str = field(default="", compare=False)

    def __post_init__(self):
        self.rgb = np.asarray(self.rgb, dtype=np.float32)
        self.depth = np.asarray(self.depth, dtype=np.float32)
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise ValueError(f"Frame {self.index}: rgb must be (H,W,3), got {self.rgb.shape}")
        if self.depth.shape != self.rgb.shape[:2]:
            raise ValueError(f"Frame {self.index}: depth shape {self.depth.shape} != rgb shape {self.rgb.shape[:2]}")
        if self.c2w_gt is not None:
            self.c2w_gt = np.asarray(self.c2w_gt, dtype=np.float64)
            if self.c2w_gt.shape != (4, 4):
                raise ValueError(f"Frame {self.index}: c2w_gt must be (4,4), got {self.c2w_gt.shape}")

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])
