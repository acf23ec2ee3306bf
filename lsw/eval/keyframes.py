"""The keyframes stored in a run's submaps, rendered from their own submap, and their image metrics.

    rows = evaluate_keyframes(slam)     # per keyframe: keyframe, submap, psnr, ssim, depth_l1 (m)

A stored keyframe image is the tracked image (``slam.intrinsics``) box-downscaled by the submap's
``keyframe_scale`` (finished submaps keep smaller copies, ``Submap.finish``); its camera is
``Camera.from_intrinsics(slam.intrinsics, T_cw, submap.keyframe_scale)``, the same one the report
(``lsw.eval.report.views_from_slam``) and ``lsw.eval.global_map.render_views`` use.
"""
from __future__ import annotations

import numpy as np

from lsw.geometry import invert_pose


def keyframe_camera(intrinsics, submap, k: int):
    """lsw.kernels.Camera of keyframe ``k`` of ``submap`` (submap-local pose, stored image size)."""
    from lsw.kernels import Camera
    cam = Camera.from_intrinsics(intrinsics, invert_pose(submap.keyframe_c2w[k]), scale=submap.keyframe_scale)
    h, w = np.shape(submap.keyframe_depth[k])[:2]
    if (cam.height, cam.width) != (h, w):
        raise ValueError(f"submap {submap.id} keyframe {k}: stored image {w}x{h} is not the {intrinsics.width}x"
                         f"{intrinsics.height} camera at keyframe_scale {submap.keyframe_scale} "
                         f"({cam.width}x{cam.height})")
    return cam


def render_keyframe(gaussians, intrinsics, submap, k: int):
    """RenderOutput of keyframe ``k`` of ``submap`` from ``gaussians`` (lsw.kernels.Gaussians, submap-local)."""
    from lsw.kernels.rasterize import render
    return render(gaussians, keyframe_camera(intrinsics, submap, k))


def evaluate_keyframes(slam) -> list[dict]:
    """Render every stored keyframe of ``slam`` (an lsw.slam.system.SLAM: ``submaps``, ``intrinsics``,
    ``device``) from its submap; per keyframe: keyframe (frame index), submap (id), psnr, ssim, depth_l1
    (m: the accumulated render depth Σ T_i α_i z_i against the stored input depth over valid pixels), the
    scores of every lsw evaluation (lsw.eval.views.image_scores: SSIM scikit-image's, on the device). Uses the
    images stored with the submap (finished submaps may hold downsampled copies)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    from lsw.eval.views import host_scores, render_ssim
    from lsw.kernels import Gaussians

    def scores(kf, sm_id, col, dep, rgb, depth, ssim):
        h = host_scores(col, dep, rgb, depth)
        return {"keyframe": int(kf), "submap": sm_id, "psnr": h["psnr"], "ssim": ssim, "depth_l1": h["depth_l1"]}

    # renders and SSIM (lsw.eval.views.render_ssim) on this thread (one device queue), PSNR and depth L1 in
    # a small pool beside it: same values, in keyframe order
    futures = []
    with ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)), thread_name_prefix="lsw-kf") as pool:
        for sm in slam.submaps:
            host = sm.host_gaussians()
            if len(host["means"]) == 0 or not sm.keyframe_ids:
                continue
            g = Gaussians.from_numpy(host["means"], host["log_scales"], host["quats"], host["opacity_logits"],
                                     host["colors"], device=slam.device)
            for k, (kf, depth) in enumerate(zip(sm.keyframe_ids, sm.keyframe_depth)):
                rgb = sm.keyframe_color(k)
                out = render_keyframe(g, slam.intrinsics, sm, k)
                col = np.clip(out.color.numpy(), 0, 1).astype(np.float32)
                ssim = render_ssim(col, rgb, slam.device)
                futures.append(pool.submit(scores, kf, sm.id, col, out.depth.numpy(), rgb, depth, ssim))
        return [f.result() for f in futures]
