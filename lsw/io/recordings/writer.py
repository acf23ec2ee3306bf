"""Write an RGB-D dataset as a recording (ROS 1 bag, ROS 2 sqlite3 / MCAP bag, RealSense SDK topic
layout) with rosbags' writers: to share a sequence with ROS tools, and the recordings the tests and
``scripts/bench_recordings.py`` read back.

    write_bag(open_dataset("scene"), "scene.bag")                       # ROS 1, raw rgb8 + 16UC1
    write_bag(ds, "scene_mcap", storage="mcap", color="jpeg", depth="compressedDepth")
    write_bag(ds, "rs.bag", layout="realsense")                         # /device_0/sensor_0/Depth_0/...

Layouts: ``ros`` (``/camera/color/image_raw`` [+ ``/compressed``], ``/camera/aligned_depth_to_color/image_raw``
— or with ``registered=False`` ``/camera/depth/image_rect_raw`` and a ``/tf_static`` between the optical
frames — their ``camera_info``, ground truth ``/ground_truth/pose`` as PoseStamped); ``realsense`` (the
SDK's ``/device_0/sensor_0/Depth_0/image/data`` [+ ``/metadata``], ``.../info`` [StreamInfo],
``.../info/camera_info``, ``.../tf/0``, ``/device_0/sensor_0/option/Depth_Units/value``,
``/device_0/sensor_1/Color_0/...``, ``/file_version``, ``/device_0/info`` and the sensors' ``info``:
enough for the RealSense SDK's own player, ``rs.config.enable_device_from_file``). Colour
``rgb8`` / ``bgr8`` / ``mono8`` / ``jpeg`` / ``png``; depth ``16UC1`` (units of ``depth_scale`` per
metre: default millimetres, the ROS convention, or the dataset's own scale for the RealSense layout,
which records its depth units), ``32FC1`` (metres) or ``compressedDepth`` (16-bit PNG behind the 12-byte header). Message times
are the frame timestamps + ``t0`` seconds. Written messages hold the frames' values exactly for the
lossless encodings (8-bit colour and 16-bit depth recovered from the float frames).
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from lsw.geometry import rotmat_to_quat
from lsw.io.recordings.bag import require_rosbags

# what the SDK's player needs to know of the device (librealsense ros_reader: device, sensor and stream info)
_RS_DEVICE = (("Name", "Intel RealSense D435 (lsw write_bag)"), ("Serial Number", "000000000000"),
              ("Firmware Version", "05.12.07.100"), ("Physical Port", "none"), ("Debug Op Code", "15"),
              ("Advanced Mode", "YES"), ("Product Id", "0B07"), ("Camera Locked", "YES"),
              ("Usb Type Descriptor", "3.2"), ("Product Line", "D400"))
_T_COLOR_DEPTH = np.array([[1.0, 0, 0, -0.015], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])


class _Out:
    """One writer (ROS 1 or ROS 2) with its typestore; ``add(topic, type)`` and ``put(topic, t_ns, msg)``."""

    def __init__(self, path: Path, storage: str, compression: str = "none", chunk_bytes: int | None = None):
        require_rosbags(path, "rosbags.typesys")
        from rosbags.typesys import Stores, get_typestore
        self.ros1 = storage == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:     # not in rosbags' ROS 1 store
            from rosbags.typesys import get_types_from_msg
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        if self.ros1:
            from rosbags.rosbag1 import Writer
            self.w = Writer(path)
            if compression != "none":
                self.w.set_compression(Writer.CompressionFormat[compression.upper()])
            if chunk_bytes:
                self.w.chunk_threshold = int(chunk_bytes)
        else:
            from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer(path, version=8, storage_plugin=plugin)
            if compression != "none":      # MCAP: zstd chunks (rosbags' storage compression)
                self.w.set_compression(CompressionMode.STORAGE, CompressionFormat[compression.upper()])
        self.w.open()
        self.mcap_chunk_bytes = chunk_bytes if storage == "mcap" else None
        self.conns = {}
        self.T = self.ts.types

    def header(self, t_ns: int, frame: str):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9))
        H = self.T["std_msgs/msg/Header"]
        return H(seq=0, stamp=stamp, frame_id=frame) if self.ros1 else H(stamp=stamp, frame_id=frame)

    def put(self, topic: str, t_ns: int, msg) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msg.__msgtype__, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msg.__msgtype__) if self.ros1 else self.ts.serialize_cdr(msg, msg.__msgtype__)
        self.w.write(self.conns[topic], int(t_ns), data)
        pending = getattr(getattr(self.w, "storage", None), "chunk", None)   # rosbags' McapWriter (1 MiB chunks)
        if self.mcap_chunk_bytes and pending is not None and pending.bio.tell() > self.mcap_chunk_bytes:
            self.w.storage.close_chunk()

    def close(self) -> None:
        self.w.close()


def _camera_info(out: _Out, t_ns, frame, K, width, height, D=None):
    T = out.T
    D = np.zeros(5) if D is None else np.asarray(D, dtype=np.float64)
    P = np.zeros(12)
    P[[0, 2, 5, 6, 10]] = K[0, 0], K[0, 2], K[1, 1], K[1, 2], 1.0
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    mats = {"D": D, "K": np.asarray(K, dtype=np.float64).reshape(-1), "R": np.eye(3).reshape(-1), "P": P}
    if not out.ros1:
        mats = {k.lower(): v for k, v in mats.items()}
    return T["sensor_msgs/msg/CameraInfo"](header=out.header(t_ns, frame), height=height, width=width,
                                           distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **mats)


def _image(out: _Out, t_ns, frame, arr: np.ndarray, encoding: str):
    h, w = arr.shape[:2]
    data = np.ascontiguousarray(arr).view(np.uint8).reshape(-1)
    return out.T["sensor_msgs/msg/Image"](header=out.header(t_ns, frame), height=h, width=w, encoding=encoding,
                                          is_bigendian=0, step=data.size // h, data=data)


def _compressed(out: _Out, t_ns, frame, data: bytes, fmt: str):
    return out.T["sensor_msgs/msg/CompressedImage"](header=out.header(t_ns, frame), format=fmt,
                                                    data=np.frombuffer(data, dtype=np.uint8))


def _color_message(out, t_ns, frame, rgb, color):
    import cv2
    u8 = np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    if color == "rgb8":
        return _image(out, t_ns, frame, u8, "rgb8")
    if color == "bgr8":
        return _image(out, t_ns, frame, u8[:, :, ::-1], "bgr8")
    if color == "mono8":
        return _image(out, t_ns, frame, u8[:, :, 0], "mono8")
    ext = {"jpeg": ".jpg", "png": ".png"}[color]
    ok, buf = cv2.imencode(ext, u8[:, :, ::-1])
    return _compressed(out, t_ns, frame, buf.tobytes(), f"rgb8; {color} compressed bgr8")


def _depth_message(out, t_ns, frame, depth, kind, scale):
    import cv2
    if kind == "32FC1":
        return _image(out, t_ns, frame, depth.astype(np.float32), "32FC1")
    units = np.rint(depth.astype(np.float64) * scale)
    raw = np.where((units > 0) & (units < 65535), units, 0).astype(np.uint16)
    if kind == "16UC1":
        return _image(out, t_ns, frame, raw, "16UC1")
    ok, buf = cv2.imencode(".png", raw)
    header = struct.pack("<iff", 0, 0.0, 0.0)
    return _compressed(out, t_ns, frame, header + buf.tobytes(), "16UC1; compressedDepth png")


def _transform(out, T):
    q = rotmat_to_quat(T[:3, :3])      # (w, x, y, z)
    Tr = out.T
    return Tr["geometry_msgs/msg/Transform"](
        translation=Tr["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        rotation=Tr["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))


def _pose_stamped(out, t_ns, c2w):
    Tr = out.T
    tf = _transform(out, c2w)
    pose = Tr["geometry_msgs/msg/Pose"](position=Tr["geometry_msgs/msg/Point"](x=tf.translation.x, y=tf.translation.y,
                                                                                z=tf.translation.z),
                                        orientation=tf.rotation)
    return Tr["geometry_msgs/msg/PoseStamped"](header=out.header(t_ns, "world"), pose=pose)


def _topics(layout: str, registered: bool, color: str) -> dict:
    if layout == "realsense":
        d, c = "/device_0/sensor_0/Depth_0", "/device_0/sensor_1/Color_0"
        return {"rgb": f"{c}/image/data", "depth": f"{d}/image/data", "rgb_info": f"{c}/info/camera_info",
                "depth_info": f"{d}/info/camera_info", "rgb_frame": "", "depth_frame": "", "gt": "/ground_truth/pose"}
    rgb = "/camera/color/image_raw" + ("/compressed" if color in ("jpeg", "png") else "")
    dns = "/camera/aligned_depth_to_color" if registered else "/camera/depth"
    dimg = f"{dns}/image_raw" if registered else f"{dns}/image_rect_raw"
    return {"rgb": rgb, "depth": dimg, "rgb_info": "/camera/color/camera_info", "depth_info": f"{dns}/camera_info",
            "rgb_frame": "camera_color_optical_frame",
            "depth_frame": "camera_color_optical_frame" if registered else "camera_depth_optical_frame",
            "gt": "/ground_truth/pose"}


def _static(out: _Out, layout: str, registered: bool, scale: float) -> None:
    """Once, before the frames: RealSense file version, depth units and extrinsics; or /tf_static."""
    Tr = out.T
    if layout == "realsense":
        from rosbags.typesys import get_types_from_msg
        out.ts.register(get_types_from_msg("uint32 fps\nstring encoding\nbool is_recommended",
                                           "realsense_msgs/msg/StreamInfo"))
        KV, SI = Tr["diagnostic_msgs/msg/KeyValue"], Tr["realsense_msgs/msg/StreamInfo"]
        out.put("/file_version", 1, Tr["std_msgs/msg/UInt32"](data=4))
        for key, value in _RS_DEVICE:
            out.put("/device_0/info", 1, KV(key=key, value=value))
        for sensor, name, stream, enc in ((0, "Stereo Module", "Depth_0", "mono16"), (1, "RGB Camera", "Color_0", "rgb8")):
            out.put(f"/device_0/sensor_{sensor}/info", 1, KV(key="Name", value=name))
            out.put(f"/device_0/sensor_{sensor}/{stream}/info", 1, SI(fps=30, encoding=enc, is_recommended=True))
        out.put("/device_0/sensor_0/option/Depth_Units/value", 1, Tr["std_msgs/msg/Float32"](data=1.0 / scale))
        out.put("/device_0/sensor_0/option/Depth_Units/description", 1,
                Tr["std_msgs/msg/String"](data="Number of meters represented by a single depth unit"))
        out.put("/device_0/sensor_0/Depth_0/tf/0", 1, _transform(out, np.eye(4)))
        out.put("/device_0/sensor_1/Color_0/tf/0", 1, _transform(out, _T_COLOR_DEPTH))
    elif not registered:
        tfs = []
        for child, T in (("camera_depth_optical_frame", np.eye(4)),
                         ("camera_color_optical_frame", np.linalg.inv(_T_COLOR_DEPTH))):
            tfs.append(Tr["geometry_msgs/msg/TransformStamped"](header=out.header(1, "camera_link"),
                                                                child_frame_id=child, transform=_transform(out, T)))
        out.put("/tf_static", 1, Tr["tf2_msgs/msg/TFMessage"](transforms=tfs))


def write_bag(dataset, out, *, storage: str = "ros1", layout: str = "ros", color: str = "rgb8",
              depth: str = "16UC1", depth_scale: float | None = None, registered: bool = True, gt: bool = True,
              t0: float = 1.0, distortion=None, max_frames: int | None = None, compression: str = "none",
              chunk_bytes: int | None = None, log_delay_s: float = 0.0, seed: int = 0) -> Path:
    """Write ``dataset`` (an RGBDDataset) to ``out`` (a ``.bag`` file for storage "ros1", else a ROS 2 bag
    folder with "sqlite3" or "mcap" storage); see the module doc. ``distortion``: plumb_bob coefficients
    written into both CameraInfos (the images are written as they are); ``compression`` ("none"; ROS 1
    "bz2", "lz4"; MCAP "zstd") and ``chunk_bytes`` (default 1 MiB): the ROS 1 / MCAP chunks;
    ``log_delay_s``: each per-frame message's log time is its header stamp plus a delay drawn uniformly
    from [0, log_delay_s) (transport jitter; ``seed``), the frame's messages written in log-time order.
    Returns the path."""
    if storage not in ("ros1", "sqlite3", "mcap") or layout not in ("ros", "realsense"):
        raise ValueError(f"write_bag: storage must be ros1 / sqlite3 / mcap and layout ros / realsense, got "
                         f"{storage!r}, {layout!r}")
    out = Path(out)
    scale = float(depth_scale or (dataset.depth_scale if layout == "realsense" else 1000.0))
    names = _topics(layout, registered, color)
    w = _Out(out, storage, compression, chunk_bytes)
    rng = np.random.default_rng(seed)
    try:
        _static(w, layout, registered, scale)
        for n, frame in enumerate(dataset):
            if max_frames is not None and n >= max_frames:
                break
            t_ns = int(round((frame.timestamp + t0) * 1e9))
            msgs = _frame_messages(w, dataset.intrinsics, names, frame, t_ns, layout, color, depth, scale, distortion,
                                   gt)
            delays = rng.uniform(0.0, log_delay_s, len(msgs)) if log_delay_s > 0 else np.zeros(len(msgs))
            for delay, (topic, msg) in sorted(zip((int(d * 1e9) for d in delays), msgs), key=lambda m: m[0]):
                w.put(topic, t_ns + delay, msg)
    finally:
        w.close()
    return out


def _frame_messages(w, K, names, frame, t_ns, layout, color, depth, scale, distortion, gt) -> list:
    """(topic, message) of one frame, every header stamped ``t_ns``."""
    msgs = [(names[f"{key}_info"], _camera_info(w, t_ns, frame_id, K.K, K.width, K.height, distortion))
            for key, frame_id in (("rgb", names["rgb_frame"]), ("depth", names["depth_frame"]))]
    msgs.append((names["rgb"], _color_message(w, t_ns, names["rgb_frame"], frame.rgb, color)))
    msgs.append((names["depth"], _depth_message(w, t_ns, names["depth_frame"], frame.depth, depth, scale)))
    if layout == "realsense":          # the SDK's per-frame metadata (its player expects one)
        for stream in (names["rgb"], names["depth"]):
            msgs.append((stream.replace("/data", "/metadata"), w.T["diagnostic_msgs/msg/KeyValue"](
                key="frame_timestamp", value=f"{t_ns / 1e6:.3f}")))
    if gt and frame.c2w_gt is not None:
        msgs.append((names["gt"], _pose_stamped(w, t_ns, frame.c2w_gt)))
    return msgs
