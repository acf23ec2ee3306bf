"""RGB-D odometry between two frames (OpenCV 5 ``cv2.Odometry``): the tracker's re-initialisation and
recovery prior."""
from __future__ import annotations

import logging

import numpy as np

from lsw.geometry import invert_pose

log = logging.getLogger(__name__)

def rgbd_odometry(rgb_src, depth_src, rgb_dst, depth_dst, intr) -> np.ndarray | None:
    """Relative camera motion T (4,4) with ``c2w_dst = c2w_src @ T``, from OpenCV 5 ``cv2.Odometry``
    (RGB + depth, OdometryType_RGB_DEPTH); None when it fails or is not finite. Images as in Frame."""
    try:
        import cv2
    except ImportError:  # pragma: no cover
        return None
    K = np.asarray(intr.K, dtype=np.float32)
    try:
        settings = cv2.OdometrySettings()
        settings.setCameraMatrix(K)
        odo = cv2.Odometry(cv2.OdometryType_RGB_DEPTH, settings, cv2.OdometryAlgoType_COMMON)
        g_src = (cv2.cvtColor((np.clip(rgb_src, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY))
        g_dst = (cv2.cvtColor((np.clip(rgb_dst, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY))
        ok, Rt = odo.compute(np.ascontiguousarray(depth_src, np.float32), g_src,
                             np.ascontiguousarray(depth_dst, np.float32), g_dst)
    except cv2.error as exc:
        log.warning("cv2.Odometry failed: %s", str(exc).splitlines()[0] if str(exc) else exc)
        return None
    if not ok or Rt is None or not np.all(np.isfinite(Rt)):
        return None
    # Rt maps points of src into dst: p_dst = Rt p_src  →  T_dst←src; c2w_dst = c2w_src @ inv(Rt)
    return invert_pose(np.asarray(Rt, dtype=np.float64))
