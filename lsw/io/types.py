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


@dataclass(frozen=True)
class ColorCamera:
    """The colour camera of an RGB-D sensor whose colour and depth are two cameras (Kinect v1,
    RealSense without alignment, ...). The depth camera is the SLAM camera (its
    :class:`Intrinsics` are a dataset's ``intrinsics``); this is the other one.

    intrinsics: pinhole model of the colour image as stored (its own size, focal length, centre);
    T_color_depth: (4,4) float64 rigid transform taking a point in depth-camera coordinates
        (OpenCV axes, metres) to colour-camera coordinates: ``p_c = R p_d + t``;
    source: where the values come from (a file, a published estimate, ``lsw calibrate``), for logs.

    A dataset whose colour is already registered to depth has no ColorCamera (``None``).
    """

    intrinsics: Intrinsics
    T_color_depth: np.ndarray = field(default_factory=lambda: np.eye(4))
    source: str = ""

    def __post_init__(self):
        if not isinstance(self.intrinsics, Intrinsics):
            raise ValueError(f"ColorCamera.intrinsics: expected Intrinsics, got {type(self.intrinsics).__name__}")
        T = np.array(self.T_color_depth, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"ColorCamera.T_color_depth: expected a finite 4x4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6 or \
                np.abs(T[3] - [0, 0, 0, 1]).max() > 0:
            raise ValueError("ColorCamera.T_color_depth: not a rigid transform (rotation not orthonormal "
                             "or last row not 0 0 0 1)")
        T.setflags(write=False)
        object.__setattr__(self, "T_color_depth", T)

    @property
    def baseline(self) -> float:
        """Distance between the two camera centres [m]."""
        R, t = self.T_color_depth[:3, :3], self.T_color_depth[:3, 3]
        return float(np.linalg.norm(R.T @ t))


@dataclass
class Frame:
    """One RGB-D frame.

    index: position in the dataset (0..len-1, after stride/max_frames);
    timestamp: seconds (TUM) or the source frame number for datasets without timestamps;
    rgb: (H,W,3) float32 in [0,1]; depth: (H,W) float32 metres, 0 = invalid;
    c2w_gt: (4,4) float64 camera-to-world ground truth or None;
    source: the file the colour came from (for messages), "" if none;
    color_valid: (H,W) bool or None — for colour registered from another camera
        (:mod:`lsw.io.color_registration`), where the colour is a real observation of the pixel (it has a
        depth measurement, lies inside the colour image and is not occluded there); None: all of it.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    c2w_gt: np.ndarray | None = None
    source: str = field(default="", compare=False)
    color_valid: np.ndarray | None = field(default=None, compare=False, repr=False)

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
        if self.color_valid is not None:
            self.color_valid = np.asarray(self.color_valid, dtype=bool)
            if self.color_valid.shape != self.depth.shape:
                raise ValueError(f"Frame {self.index}: color_valid shape {self.color_valid.shape} != depth shape "
                                 f"{self.depth.shape}")

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])
