"""Checks of the rasterizer's inputs (``Renderer`` / ``render()``): one clear ValueError per bad argument."""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.kernels.types import Camera, Gaussians


def check_types(gaussians, camera) -> None:
    if not isinstance(gaussians, Gaussians):
        raise ValueError(f"gaussians: expected lsw.kernels.Gaussians, got {type(gaussians).__name__}")
    if not isinstance(camera, Camera):
        raise ValueError(f"camera: expected lsw.kernels.Camera, got {type(camera).__name__}")


def checked_render_inputs(gaussians, camera, background, pose_delta, device) -> np.ndarray:
    """ValueError unless the parameter arrays have one length and live on ``device``, ``background`` is 3
    finite floats and ``pose_delta`` is None or a (6,) float32 array on ``device``; the background as float64."""
    check_types(gaussians, camera)
    n = len(gaussians)
    for name, a in zip(("means", "log_scales", "quats", "opacity_logits", "colors"), gaussians.params()):
        if a.shape[0] != n:
            raise ValueError(f"gaussians.{name}: length {a.shape[0]} does not match means length {n}")
        if a.device != device:
            raise ValueError(f"gaussians.{name}: on device {a.device}, renderer is on {device}")
    bg = np.asarray(background, dtype=np.float64).reshape(-1)
    if bg.shape != (3,) or not np.all(np.isfinite(bg)):
        raise ValueError(f"background: expected 3 finite floats, got {background!r}")
    check_pose_delta(pose_delta, device)
    return bg


def check_pose_delta(pose_delta, device) -> None:
    if pose_delta is None:
        return
    if not isinstance(pose_delta, wp.array):
        raise ValueError(f"pose_delta: expected a wp.array of 6 float32, got {type(pose_delta).__name__}")
    if pose_delta.dtype != wp.float32 or pose_delta.shape != (6,):
        raise ValueError(f"pose_delta: expected shape (6,) float32, got shape {pose_delta.shape} "
                         f"dtype {getattr(pose_delta.dtype, '__name__', pose_delta.dtype)}")
    if pose_delta.device != device:
        raise ValueError(f"pose_delta: on device {pose_delta.device}, Gaussians are on {device}")


def checked_capacity(capacity) -> int | None:
    """``capacity`` as an int (None stays None); ValueError unless it is a positive integer."""
    if capacity is not None and (int(capacity) != capacity or capacity <= 0):
        raise ValueError(f"capacity: must be a positive integer number of intersections, got {capacity!r}")
    return int(capacity) if capacity is not None else None
