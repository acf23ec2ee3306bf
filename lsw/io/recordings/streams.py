"""Which topics of a bag lsw uses, and why (``lsw inspect`` prints the reasons).

Without names in the config (``input.rgb_topic`` ...), topics are found by message type:

- images: every ``sensor_msgs/Image`` and ``CompressedImage`` topic; its first message tells colour
  (rgb8, bgr8, mono8, JPEG / PNG ...) from depth (16UC1, 32FC1, compressedDepth). Among several, the
  preferred depth is one registered to colour (``aligned_depth_to_color``, ``depth_registered``), then a
  raw (lossless) over a compressed one, then a name saying ``depth``, then the most messages; colour
  prefers raw, names saying ``color`` / ``rgb``, never ``infra`` / ``ir`` / ``fisheye``, then the most
  messages. RealSense SDK files: ``/device_N/sensor_M/Depth_K/image/data`` and ``Color_K/image/data``.
- camera info: the ``sensor_msgs/CameraInfo`` topic beside the image (``.../camera_info`` in the image's
  namespace or a parent of it; RealSense: ``.../info/camera_info``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

from lsw.io.recordings.messages import image_kind

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
REALSENSE_IMAGE = re.compile(r"^/device_\d+/sensor_\d+/(Depth|Color|Infrared|Confidence)_\d+/image/data$")
_REGISTERED = ("aligned_depth_to_color", "depth_registered", "aligned_depth", "registered")
_NOT_COLOR = ("infra", "/ir", "_ir", "fisheye", "confidence")


@dataclass
class ImageTopic:
    """An image topic: name, kind ("color" / "depth" / None), what its first message says, count."""
    name: str
    kind: str | None
    description: str
    count: int
    compressed: bool


@dataclass
class Streams:
    """The topics lsw uses (None where absent) and the reason for each choice (topic -> text)."""
    rgb: str
    depth: str
    color_info: str | None
    depth_info: str | None
    images: list = field(default_factory=list)
    reasons: dict = field(default_factory=dict)


def is_realsense(topics) -> bool:
    return any(REALSENSE_IMAGE.match(t) for t in topics)


def survey_images(source) -> list[ImageTopic]:
    """Every image topic of ``source`` (a BagSource) with the kind its first message says."""
    out = []
    for name, info in source.topics.items():
        if info.msgtype not in IMAGE_TYPES or info.count == 0:
            continue
        msg = source.first(name)
        kind, desc = image_kind(msg) if msg is not None else (None, "no message")
        out.append(ImageTopic(name, kind, desc, info.count, info.msgtype.endswith("CompressedImage")))
    return out


def _depth_rank(t: ImageTopic):
    n = t.name.lower()
    return (any(w in n for w in _REGISTERED), not t.compressed, "depth" in n, t.count)


def _color_rank(t: ImageTopic):
    n = t.name.lower()
    return (not t.compressed, "color" in n or "rgb" in n, t.count)


def _pick(images, kind, named, rank, what, topics, path):
    if named:
        if named not in topics:
            raise ValueError(f"{path}: input.{what}_topic {named!r} is not in the bag (topics: "
                             f"{', '.join(topics) or 'none'})")
        return named, f"named by input.{what}_topic"
    cands = [t for t in images if t.kind == kind]
    if kind == "color":
        cands = [t for t in cands if not any(w in t.name.lower() for w in _NOT_COLOR)] or []
    if not cands:
        listing = ", ".join(f"{n} ({i.msgtype})" for n, i in topics.items()) or "none"
        raise ValueError(f"{path}: no {'depth' if kind == 'depth' else 'colour'} image topic (topics: {listing})")
    best = max(cands, key=rank)
    label = "colour" if kind == "color" else kind
    why = f"the only {label} image topic" if len(cands) == 1 else \
        f"preferred over {', '.join(c.name for c in cands if c is not best)}"
    return best.name, why


def info_topic_for(image: str, topics: dict) -> str | None:
    """The CameraInfo topic beside ``image``: ``camera_info`` (or ``info/camera_info``) in the image's
    namespace or the nearest parent that has one."""
    parts = image.strip("/").split("/")
    for n in range(len(parts) - 1, 0, -1):
        base = "/" + "/".join(parts[:n])
        for cand in (f"{base}/camera_info", f"{base}/info/camera_info"):
            if cand in topics and topics[cand].msgtype == INFO_TYPE:
                return cand
    return None


def select_streams(source, opts) -> Streams:
    """The colour, depth and camera-info topics of ``source`` for the InputConfig-like ``opts``."""
    topics = source.topics
    images = survey_images(source)
    rgb, why_rgb = _pick(images, "color", opts.rgb_topic, _color_rank, "rgb", topics, source.path)
    depth, why_depth = _pick(images, "depth", opts.depth_topic, _depth_rank, "depth", topics, source.path)
    reasons = {rgb: why_rgb, depth: why_depth}
    infos = {}
    for what, named, image in (("color_info", opts.color_info_topic, rgb), ("depth_info", opts.depth_info_topic, depth)):
        if named:
            if named not in topics:
                raise ValueError(f"{source.path}: input.{what}_topic {named!r} is not in the bag")
            infos[what] = named
            reasons[named] = f"named by input.{what}_topic"
        else:
            infos[what] = info_topic_for(image, topics)
            if infos[what]:
                reasons.setdefault(infos[what], f"the CameraInfo beside {image}")
    return Streams(rgb, depth, infos["color_info"], infos["depth_info"], images, reasons)


def is_registered_name(depth_topic: str) -> bool:
    """Whether a depth topic's name says it is registered to colour (aligned_depth_to_color, ...)."""
    n = depth_topic.lower()
    return any(w in n for w in _REGISTERED)
