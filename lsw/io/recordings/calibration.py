"""The cameras of a recording: depth intrinsics (the SLAM camera), whether colour is registered to depth,
the colour camera (:class:`lsw.io.types.ColorCamera`) when it is not, and the depth units.

- intrinsics: the depth stream's CameraInfo (the colour one for a registered depth without its own);
- registered: the depth topic's name says so (``aligned_depth_to_color``, ``depth_registered``), the two
  CameraInfos share a frame_id, or there is no colour CameraInfo at all (nothing to tell them apart);
- ``T_color_depth``: RealSense SDK files: the streams' extrinsics topics
  ``/device_0/sensor_N/<Stream>_0/tf/<group>`` (``geometry_msgs/Transform`` from the group's reference
  stream to that stream: p_stream = R p_ref + t), so T_color_depth = T_color_ref · T_depth_ref⁻¹;
  ROS bags: the ``/tf_static`` (or ``/tf``) tree between the two CameraInfo frame_ids;
- depth units: RealSense ``/device_0/sensor_N/option/Depth Units/value`` (also spelt ``Depth_Units``;
  metres per unit), else ``input.depth_scale``, else millimetres.
"""
from __future__ import annotations

import logging
import re

import numpy as np

from lsw.io.recordings.messages import camera_model, pose_of, stamp_of, transform_of
from lsw.io.recordings.streams import is_registered_name
from lsw.io.types import ColorCamera, Intrinsics

log = logging.getLogger("lsw.io")

_RS_TF = re.compile(r"^/device_\d+/sensor_\d+/(?P<stream>[A-Za-z]+_\d+)/tf/(?:ref_)?(?P<group>\d+)$")
_RS_UNITS = re.compile(r"^/device_\d+/sensor_\d+/option/Depth[ _]Units/value$")


def read_camera(source, topic, what):
    """The CameraModel of the first message of a CameraInfo topic (None for no topic)."""
    if topic is None:
        return None
    msg = source.first(topic)
    if msg is None:
        raise ValueError(f"{source.path}: {what} CameraInfo topic {topic} has no message")
    return camera_model(msg, f"{source.path} {topic}")


def intrinsics_of(cam) -> Intrinsics:
    return Intrinsics(cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], cam.width, cam.height)


def is_registered(streams, depth_cam, color_cam) -> bool:
    if is_registered_name(streams.depth) or color_cam is None or depth_cam is None:
        return True
    return bool(depth_cam.frame_id) and depth_cam.frame_id.lstrip("/") == color_cam.frame_id.lstrip("/")


def realsense_depth_units(source) -> float | None:
    """Metres per depth unit of a RealSense SDK file (None if it records none)."""
    for topic in source.topics:
        if _RS_UNITS.match(topic):
            msg = source.first(topic)
            value = float(getattr(msg, "data", np.nan)) if msg is not None else np.nan
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{source.path}: {topic} holds depth units {value}, expected > 0 (metres)")
            return value
    return None


def _realsense_extrinsics(source, depth_topic, rgb_topic):
    def stream_of(topic):
        parts = topic.strip("/").split("/")
        return parts[2] if len(parts) > 2 else None
    found = {}
    for topic in source.topics:
        m = _RS_TF.match(topic)
        if m:
            msg = source.first(topic)
            if msg is not None:
                found[m.group("stream")] = (m.group("group"), transform_of(msg))
    d, c = found.get(stream_of(depth_topic)), found.get(stream_of(rgb_topic))
    if d is None or c is None:
        return None
    if d[0] != c[0]:
        raise ValueError(f"{source.path}: the depth and colour extrinsics refer to different groups ({d[0]}, {c[0]})")
    return c[1] @ np.linalg.inv(d[1])


def _tf_tree(source):
    """child frame -> (parent frame, T_parent_child) from /tf_static (then /tf) of ``source``."""
    edges = {}
    for topic in ("/tf_static", "/tf"):
        info = source.topics.get(topic)
        if info is None or not info.msgtype.endswith("TFMessage"):
            continue
        for _, msg in source.all(topic):
            for t in msg.transforms:
                child = t.child_frame_id.lstrip("/")
                if child not in edges:
                    edges[child] = (t.header.frame_id.lstrip("/"), transform_of(t.transform))
        if edges:
            break
    return edges


def _to_root(frame, edges):
    T, seen = np.eye(4), set()
    while frame in edges and frame not in seen:
        seen.add(frame)
        parent, T_pc = edges[frame]
        T = T_pc @ T
        frame = parent
    return frame, T


def tf_extrinsics(source, depth_frame: str, color_frame: str):
    """T_color_depth from the TF tree between two frame ids, or None if they are not connected."""
    edges = _tf_tree(source)
    rd, T_rd = _to_root(depth_frame.lstrip("/"), edges)
    rc, T_rc = _to_root(color_frame.lstrip("/"), edges)
    if rd != rc:
        return None
    return np.linalg.inv(T_rc) @ T_rd


def color_camera_of(source, streams, depth_cam, color_cam, realsense: bool) -> ColorCamera:
    """The ColorCamera of unregistered streams (extrinsics as the module doc says; identity with a
    logged warning when the recording has none)."""
    T, where = None, ""
    if realsense:
        T, where = _realsense_extrinsics(source, streams.depth, streams.rgb), "RealSense stream extrinsics"
    if T is None and depth_cam.frame_id and color_cam.frame_id:
        T, where = tf_extrinsics(source, depth_cam.frame_id, color_cam.frame_id), "tf"
    if T is None:
        log.warning("%s: no extrinsics between depth (%s) and colour (%s): identity assumed", source.path,
                    depth_cam.frame_id or streams.depth, color_cam.frame_id or streams.rgb)
        T, where = np.eye(4), "identity (the recording holds no extrinsics)"
    R = T[:3, :3]
    u, _, vt = np.linalg.svd(R)            # re-orthonormalise float32-quantised rotations
    T = T.copy()
    T[:3, :3] = u @ vt
    return ColorCamera(intrinsics_of(color_cam), T, f"{source.path} ({streams.color_info}; {where})")


def gt_poses(source, topic: str, child_frame: str, header: bool = False):
    """(times [ns] (M,), poses (M,4,4)) of a ground-truth topic, in time order: its header stamps when
    ``header`` (the frames are on header stamps) and every pose has one, else its log times (with a
    warning when ``header`` asked for stamps)."""
    if topic not in source.topics:
        raise ValueError(f"{source.path}: input.gt_topic {topic!r} is not in the bag (topics: "
                         f"{', '.join(source.topics)})")
    logs, stamps, poses = [], [], []
    for t, msg in source.all(topic):
        try:
            T = pose_of(msg, child_frame)
        except ValueError as exc:
            raise ValueError(f"{source.path}: input.gt_topic {topic}: {exc}") from None
        if T is not None and np.all(np.isfinite(T)):
            logs.append(t)
            stamps.append(stamp_of(msg, child_frame))
            poses.append(T)
    if not poses:
        extra = f" for child frame {child_frame!r} (set input.gt_frame)" if topic.endswith("tf") or child_frame else ""
        raise ValueError(f"{source.path}: input.gt_topic {topic} holds no usable pose{extra}")
    times = stamps if header and min(stamps) > 0 else logs
    if header and times is logs:
        log.warning("%s: the frames are on header stamps but %d of %d poses of %s have none: the poses' log "
                    "times are used", source.path, sum(1 for s in stamps if s <= 0), len(stamps), topic)
    order = np.argsort(np.array(times), kind="stable")
    return np.array(times, dtype=np.int64)[order], np.stack(poses)[order]
