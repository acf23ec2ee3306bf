"""A RealSense camera (or a RealSense SDK recording played by the SDK) as a frame source, through
``pyrealsense2`` (the optional extra ``lsw[realsense]``, imported lazily).

    cam = RealSenseCamera(width=640, height=480, fps=30, align=True)           # the connected camera
    cam = RealSenseCamera(playback="walk.bag")                                  # the SDK plays a file
    for frame in FrameGrabber(cam.read, realtime=cam.realtime): ...            # lsw.io.live

Streams: colour rgb8 and depth z16 at the same size and rate. ``align=True``: the SDK maps depth onto
the colour camera (``rs.align(rs.stream.color)``): the SLAM camera is the colour camera and there is
no ColorCamera; ``align=False``: the depth camera is the SLAM camera and ``color_camera`` is the
colour stream's ColorCamera (intrinsics and the SDK's depth-to-colour extrinsics). Depth is
``z16 · depth_scale`` metres (the sensor's depth units). A file plays as fast as it is read
(``set_real_time(False)``), so no frame is dropped.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lsw.io.types import ColorCamera, Frame, Intrinsics


def require_realsense(feature: str = "--camera realsense"):
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise ImportError(f"{feature} needs the optional realsense extra (pyrealsense2 is not installed): "
                          f"pip install \"lsw[realsense]\"") from None
    return rs


def _intrinsics(profile) -> tuple[Intrinsics, np.ndarray, str]:
    k = profile.as_video_stream_profile().get_intrinsics()
    return Intrinsics(k.fx, k.fy, k.ppx, k.ppy, k.width, k.height), np.array(k.coeffs, dtype=np.float64), str(k.model)


class RealSenseCamera:
    """See the module doc. ``intrinsics`` (the SLAM camera), ``color_camera`` (None when aligned),
    ``depth_scale`` (metres per unit), ``realtime`` (False for a file), ``read() -> Frame | None``."""

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30, align: bool = True, playback=None):
        try:
            rs = require_realsense()
        except ImportError as exc:
            raise ValueError(str(exc)) from None
        self._rs = rs
        self.realtime = playback is None
        self._pipe = rs.pipeline()
        cfg = rs.config()
        if playback is not None:
            path = Path(playback)
            if not path.is_file():
                raise FileNotFoundError(f"--camera-file {path}: no such file")
            cfg.enable_device_from_file(str(path), repeat_playback=False)
            cfg.enable_all_streams()
        else:
            cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
            cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        try:
            profile = self._pipe.start(cfg)
        except RuntimeError as exc:
            where = f"{playback}" if playback is not None else "the RealSense camera"
            raise ValueError(f"{where}: the RealSense SDK cannot start it ({exc})") from None
        if playback is not None:
            profile.get_device().as_playback().set_real_time(False)
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        color_p = profile.get_stream(rs.stream.color)
        depth_p = profile.get_stream(rs.stream.depth)
        K_c, _, _ = _intrinsics(color_p)
        K_d, _, _ = _intrinsics(depth_p)
        self._align = rs.align(rs.stream.color) if align else None
        self.intrinsics = K_c if align else K_d
        self.color_camera = None
        if not align:
            e = depth_p.get_extrinsics_to(color_p)
            T = np.eye(4)
            T[:3, :3] = np.array(e.rotation, dtype=np.float64).reshape(3, 3).T   # column-major in the SDK
            T[:3, 3] = e.translation
            self.color_camera = ColorCamera(K_c, T, "RealSense SDK (stream extrinsics)")
        self.source = str(playback) if playback is not None else "realsense"

    def read(self) -> Frame | None:
        """The next colour + depth frame (blocking), or None when a played file has ended."""
        ok, frames = self._pipe.try_wait_for_frames(5000 if self.realtime else 1000)
        if not ok:
            if not self.realtime:
                return None              # the file has ended
            raise ValueError("the RealSense camera delivered no frame for 5 s")
        if self._align is not None:
            frames = self._align.process(frames)
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            return None if not self.realtime else self.read()
        rgb = np.asanyarray(color.get_data()).astype(np.float32) * np.float32(1.0 / 255.0)
        d = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        valid = None
        if self.color_camera is not None:     # unregistered streams: colour registered onto the depth camera
            from lsw.io.color_registration import register_color
            rgb, valid = register_color(rgb, d, self.intrinsics, self.color_camera)
        t = float(frames.get_timestamp()) * 1e-3
        return Frame(index=0, timestamp=t, rgb=rgb, depth=d, source=self.source, color_valid=valid)

    def close(self) -> None:
        try:
            self._pipe.stop()
        except RuntimeError:
            pass
