"""Safe image reading (cv2 imported lazily).

Every failure is a one-line error naming the file: FileNotFoundError for a missing file,
ValueError for an empty, unreadable/corrupt file or an unexpected dtype / channel count.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _cv2():
    import cv2

    return cv2


def _imread(path, flags) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image file not found")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: image file is empty")
    cv2 = _cv2()
    # np.fromfile + imdecode: handles non-ASCII paths and never returns a partial image silently
    buf = np.fromfile(str(path), dtype=np.uint8)
    _check_complete(path, buf)
    img = cv2.imdecode(buf, flags)
    if img is None or img.size == 0:
        raise ValueError(f"{path}: cannot decode image (corrupt or unsupported format)")
    return img


def _check_complete(path, buf: np.ndarray) -> None:
    """Reject truncated PNG / JPEG files: decoders fill a truncated image with grey silently."""
    head = buf[:8].tobytes()
    tail = buf[-4096:].tobytes()
    if head.startswith(b"\x89PNG") and b"IEND" not in tail[-64:]:
        raise ValueError(f"{path}: truncated PNG (no IEND chunk at the end)")
    if head.startswith(b"\xff\xd8") and b"\xff\xd9" not in tail:
        raise ValueError(f"{path}: truncated JPEG (no end-of-image marker)")


def read_color(path) -> np.ndarray:
    """Read a colour image -> (H,W,3) float32 RGB in [0,1].

    Accepts 8-bit or 16-bit, 1/3/4 channels (grey is replicated, alpha dropped).
    """
    cv2 = _cv2()
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif img.dtype == np.uint16:
        scale = 1.0 / 65535.0
    else:
        raise ValueError(f"{path}: colour image has dtype {img.dtype}, expected 8- or 16-bit")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise ValueError(f"{path}: colour image has shape {img.shape}, expected (H,W[,1|3|4])")
    out = img.astype(np.float32)
    out *= np.float32(scale)
    return out


def read_depth_raw(path) -> np.ndarray:
    """Read a single-channel depth image as stored (uint16 PNG, or float32 TIFF/EXR) -> (H,W)."""
    cv2 = _cv2()
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2:
        raise ValueError(f"{path}: depth image has shape {img.shape}, expected one channel")
    if img.dtype not in (np.uint16, np.float32):
        raise ValueError(f"{path}: depth image has dtype {img.dtype}, expected uint16 (or float32)")
    return img


def read_depth(path, depth_scale: float, invalid_value: int | None = None) -> np.ndarray:
    """Read a depth image -> (H,W) float32 metres = stored / depth_scale, 0 = invalid.

    NaN, inf and negative values become 0, as does ``invalid_value`` (e.g. 65535 in 7-Scenes).
    """
    if not (depth_scale > 0 and np.isfinite(depth_scale)):
        raise ValueError(f"{path}: depth_scale must be a positive number, got {depth_scale!r}")
    raw = read_depth_raw(path)
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    bad = ~np.isfinite(depth) | (depth < 0)
    if invalid_value is not None and raw.dtype == np.uint16:
        bad |= raw == invalid_value
    depth[bad] = 0.0
    return depth


def image_size(path) -> tuple[int, int]:
    """(width, height) of an image file (decodes it)."""
    cv2 = _cv2()
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    return int(img.shape[1]), int(img.shape[0])
