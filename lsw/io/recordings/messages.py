"""ROS messages (as rosbags deserialises them, ROS 1 and ROS 2 field spellings) -> NumPy.

- :func:`decode_color`: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, 8UC1, 8UC3, rgb16,
  bgr16, mono16) or ``CompressedImage`` (JPEG / PNG) -> (H,W,3) float32 RGB in [0,1];
- :func:`decode_depth`: ``Image`` 16UC1 / mono16 (stored units) or 32FC1 (metres), or ``CompressedImage``
  in image_transport's ``compressedDepth`` format (a 12-byte header — int32 format, float32 depth
  quantisation a, b — then a 16-bit PNG: depth units for 16UC1, inverse depth for 32FC1, where
  depth = a / (v - b), v = 0 invalid) -> (stored array, "units" | "metres");
- :func:`camera_model`: ``CameraInfo`` -> :class:`CameraModel`;
- :func:`pose_of`: a pose / odometry / transform message -> (4,4) float64; :func:`stamp_of`: its
  header stamp [ns];
- :func:`header_stamp_ns`: the header stamp from the first bytes of a serialised message (no decoding).

Sizes are checked before any array is shaped (a message declaring more pixels than it carries is
refused); every error is a ValueError naming ``source`` (file, topic and message number).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from lsw.geometry import make_pose, quat_to_rotmat
from lsw.io import images

# encoding -> (channels, dtype); colour channel order handled in decode_color
_RAW = {"rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "rgba8": (4, np.uint8), "bgra8": (4, np.uint8),
        "mono8": (1, np.uint8), "8uc1": (1, np.uint8), "8uc3": (3, np.uint8), "rgb16": (3, np.uint16),
        "bgr16": (3, np.uint16), "mono16": (1, np.uint16), "16uc1": (1, np.uint16), "32fc1": (1, np.float32)}
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "8uc3", "rgb16", "bgr16")
DEPTH_ENCODINGS = ("16uc1", "mono16", "32fc1")
_PNG = b"\x89PNG\r\n\x1a\n"


def is_compressed(msg) -> bool:
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def image_kind(msg) -> tuple[str | None, str]:
    """("color" | "depth" | None, description) of an Image / CompressedImage message from its encoding."""
    if is_compressed(msg):
        fmt = str(msg.format).lower()
        if "compresseddepth" in fmt:
            return "depth", f"compressedDepth ({msg.format})"
        if any(w in fmt for w in ("jpeg", "jpg", "png")) or fmt == "":
            return "color", f"compressed ({msg.format or 'jpeg'})"
        return None, f"compressed ({msg.format}: unknown format)"
    enc = str(msg.encoding).lower()
    desc = f"{msg.width}x{msg.height} {msg.encoding}"
    if enc in DEPTH_ENCODINGS:
        return "depth", desc
    if enc in COLOR_ENCODINGS:
        return "color", desc
    return None, desc + " (unknown encoding)"


def _raw_array(msg, source) -> np.ndarray:
    enc = str(msg.encoding).lower()
    if enc not in _RAW:
        raise ValueError(f"{source}: unknown image encoding {msg.encoding!r} (known: "
                         f"{', '.join(sorted(_RAW))})")
    ch, dtype = _RAW[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h <= 0 or w <= 0 or step < w * ch * item or data.size < step * (h - 1) + w * ch * item:
        raise ValueError(f"{source}: image declares {w}x{h} {msg.encoding} (step {step}) but carries "
                         f"{data.size} bytes")
    if data.size < step * h:
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[:step * h].reshape(h, step)[:, :w * ch * item]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<") if item > 1 else np.dtype(dtype)
    arr = np.ascontiguousarray(rows).view(dt).reshape(h, w, ch) if ch > 1 else \
        np.ascontiguousarray(rows).view(dt).reshape(h, w)
    return arr.astype(dtype, copy=False)


def decode_color(msg, source) -> np.ndarray:
    """Colour Image / CompressedImage -> (H,W,3) float32 RGB in [0,1] (8-bit values exactly as
    ``lsw.io.images.read_color`` gives them)."""
    if is_compressed(msg):
        fmt = str(msg.format).lower()
        img = images.decode_image(np.asarray(msg.data, dtype=np.uint8), source)
        if img.ndim == 3 and img.shape[2] >= 3 and "compressed rgb" in fmt:
            img = img[:, :, [2, 1, 0] + ([3] if img.shape[2] == 4 else [])]   # stored RGB, not OpenCV's BGR
        return images.color_from_bgr(img, source)
    enc = str(msg.encoding).lower()
    arr = _raw_array(msg, source)          # an unknown encoding is refused here
    if enc not in COLOR_ENCODINGS:
        raise ValueError(f"{source}: encoding {msg.encoding!r} is not a colour encoding "
                         f"({', '.join(COLOR_ENCODINGS)})")
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    rgb = arr[:, :, :3] if enc.startswith("rgb") else arr[:, :, 2::-1]      # bgr8, bgra8, 8UC3, bgr16
    if rgb.dtype == np.uint8:
        return images.unpack_color(rgb)       # the values read_color gives an 8-bit file
    out = rgb.astype(np.float32)
    out *= np.float32(1.0 / 65535.0)
    return out


def decode_depth(msg, source) -> tuple[np.ndarray, str]:
    """Depth Image / CompressedImage -> (array as stored, "units") for 16-bit depth or (float32
    metres, "metres") for 32FC1 / an inverse-depth compressedDepth image."""
    if is_compressed(msg):
        return _compressed_depth(msg, source)
    enc = str(msg.encoding).lower()
    if enc not in DEPTH_ENCODINGS:
        raise ValueError(f"{source}: encoding {msg.encoding!r} is not a depth encoding (16UC1, mono16, 32FC1)")
    arr = _raw_array(msg, source)
    return arr, ("metres" if enc == "32fc1" else "units")


def _compressed_depth(msg, source) -> tuple[np.ndarray, str]:
    fmt = str(msg.format).lower()
    data = bytes(np.asarray(msg.data, dtype=np.uint8))
    if "rvl" in fmt:
        raise ValueError(f"{source}: compressedDepth RVL is not supported (only the PNG variant)")
    if data[12:20] == _PNG:
        header, png = data[:12], data[12:]
    elif data[:8] == _PNG:
        header, png = None, data
    else:
        raise ValueError(f"{source}: compressedDepth data holds no PNG (format {msg.format!r})")
    img = images.decode_image(np.frombuffer(png, np.uint8), source)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise ValueError(f"{source}: compressedDepth PNG is {img.dtype} with shape {img.shape}, expected 16-bit grey")
    if not fmt.startswith("32fc1"):
        return img, "units"
    if header is None:
        raise ValueError(f"{source}: 32FC1 compressedDepth without its 12-byte quantisation header")
    a, b = struct.unpack("<ff", header[4:12])
    v = img.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(v > 0, np.float32(a) / (v - np.float32(b)), np.float32(0)).astype(np.float32)
    return depth, "metres"


@dataclass(frozen=True)
class CameraModel:
    """A CameraInfo: K (3,3), distortion model and coefficients D, image size, frame id."""
    K: np.ndarray
    D: np.ndarray
    model: str
    width: int
    height: int
    frame_id: str

    @property
    def distorted(self) -> bool:
        return bool(self.D.size and np.any(self.D != 0))


DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")
# other spellings of the same models (the RealSense SDK names its intrinsics models in CameraInfo)
_MODEL_ALIASES = {"brown_conrady": "plumb_bob", "brown conrady": "plumb_bob", "radtan": "plumb_bob"}


def camera_model(msg, source) -> CameraModel:
    """CameraInfo (ROS 1 ``K, D`` or ROS 2 ``k, d``) -> CameraModel; ValueError naming ``source``."""
    K = np.asarray(getattr(msg, "K", getattr(msg, "k", None)), dtype=np.float64)
    D = np.asarray(getattr(msg, "D", getattr(msg, "d", [])), dtype=np.float64).reshape(-1)
    if K.size != 9 or not np.all(np.isfinite(K)) or not np.all(np.isfinite(D)):
        raise ValueError(f"{source}: CameraInfo K must be 9 finite numbers")
    K = K.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{source}: CameraInfo has no calibration (K = {K.reshape(-1).tolist()})")
    model = str(msg.distortion_model or ("plumb_bob" if D.size else "none"))
    model = _MODEL_ALIASES.get(model.lower(), model)
    cam = CameraModel(K, D, model, int(msg.width), int(msg.height), str(msg.header.frame_id))
    if cam.distorted and model not in DISTORTION_MODELS:
        raise ValueError(f"{source}: distortion model {model!r} is not supported (lsw undistorts "
                         f"{' and '.join(DISTORTION_MODELS)} with OpenCV); rectify the images first")
    return cam


def _rigid(t, q) -> np.ndarray:
    quat = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
    n = np.linalg.norm(quat)
    if not (np.isfinite(n) and n > 1e-12):
        return np.full((4, 4), np.nan)
    return make_pose(quat_to_rotmat(quat / n), np.array([t.x, t.y, t.z], dtype=np.float64))


def transform_of(tf) -> np.ndarray:
    """geometry_msgs/Transform -> (4,4): maps child-frame coordinates to parent-frame coordinates."""
    return _rigid(tf.translation, tf.rotation)


def pose_of(msg, child_frame: str = ""):
    """(4,4) float64 pose of a PoseStamped, PoseWithCovarianceStamped, Odometry, Pose, TransformStamped,
    Transform or TFMessage (the transform whose child_frame_id is ``child_frame``, or the only one), or
    None when a TFMessage holds no such transform."""
    if hasattr(msg, "transforms"):
        tfs = [t for t in msg.transforms if not child_frame or t.child_frame_id.lstrip("/") == child_frame.lstrip("/")]
        if len(tfs) != 1:
            return None
        return transform_of(tfs[0].transform)
    node = msg
    while hasattr(node, "pose"):
        node = node.pose
    if hasattr(node, "position"):
        return _rigid(node.position, node.orientation)
    if hasattr(msg, "transform"):
        return transform_of(msg.transform)
    if hasattr(msg, "translation"):
        return transform_of(msg)
    raise ValueError(f"message type {type(msg).__name__} carries no pose")


POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "nav_msgs/msg/Odometry", "geometry_msgs/msg/TransformStamped", "tf2_msgs/msg/TFMessage",
              "geometry_msgs/msg/Pose", "geometry_msgs/msg/Transform")


def header_stamp_ns(head, ros1: bool) -> int:
    """header.stamp [ns] of a serialised message whose first field is a std_msgs/Header (Image,
    CompressedImage, CameraInfo, PoseStamped, Odometry ...) from its first 16 bytes ``head``; 0 when they
    hold no valid stamp. ROS 1: ``uint32 seq, uint32 secs, uint32 nsecs``; ROS 2 (CDR): a 4-byte
    encapsulation header (its 2nd byte odd: little-endian), then ``int32 sec, uint32 nanosec``."""
    head = bytes(head[:16])
    if len(head) < 12:
        return 0
    if ros1:
        sec, nsec = struct.unpack_from("<II", head, 4)
    else:
        sec, nsec = struct.unpack_from("<iI" if head[1] & 1 else ">iI", head, 4)
    if sec < 0 or nsec >= 1_000_000_000:
        return 0
    return sec * 1_000_000_000 + nsec


def _stamp(header) -> int:
    stamp = header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_of(msg, child_frame: str = "") -> int:
    """header.stamp [ns] of a deserialised message (of a TFMessage: of the transform ``pose_of`` takes);
    0 when it has none."""
    if hasattr(msg, "transforms"):
        tfs = [t for t in msg.transforms if not child_frame or t.child_frame_id.lstrip("/") == child_frame.lstrip("/")]
        return _stamp(tfs[0].header) if len(tfs) == 1 else 0
    return _stamp(msg.header) if hasattr(msg, "header") else 0
