"""One intrinsics-scaling rule (lsw.geometry.scale_pinhole: f·s, (c + 0.5)·s − 0.5, floor(W·s)) behind
Intrinsics.scaled and Camera.from_intrinsics, and a downsampled keyframe rendered through every path
(run metrics, report views, global-map rendering and refinement, lsw eval) giving the same image."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lsw.eval.global_map import camera_for_image, image_scale, render_views, to_device
from lsw.eval.keyframes import evaluate_keyframes, keyframe_camera, render_keyframe
from lsw.eval.report import views_from_slam
from lsw.eval.run_eval import _render_acc
from lsw.geometry import invert_pose, make_pose, so3_exp
from lsw.io.types import Intrinsics
from lsw.eval.metrics import psnr
from lsw.kernels import Camera, Gaussians, render
from lsw.slam.submap import Submap, downscale_rgb

W, H, F = 62, 47, 3          # not multiples of F: the stored keyframe is 20x15, scale 1/3 (not 20/62)
INTR = Intrinsics(50.0, 51.0, 30.2, 23.4, W, H)


def test_one_scaling_rule():
    s = INTR.scaled(1.0 / F)
    assert (s.width, s.height) == (W // F, H // F) == downscale_rgb(np.zeros((H, W, 3), np.float32), F).shape[1::-1]
    assert s.fx == pytest.approx(50.0 / 3) and s.cx == pytest.approx((30.2 + 0.5) / 3 - 0.5)
    assert s.cy == pytest.approx((23.4 + 0.5) / 3 - 0.5)
    cam = Camera.from_intrinsics(INTR, np.eye(4), 1.0 / F)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (s.fx, s.fy, s.cx, s.cy, s.width, s.height)
    assert Camera.from_intrinsics(s, np.eye(4)) == cam                       # scale once = scale the intrinsics
    assert INTR.scaled(1.0) == INTR                                          # scale 1: bit for bit
    c1 = Camera.from_intrinsics(INTR, np.eye(4))
    assert (c1.fx, c1.fy, c1.cx, c1.cy, c1.width, c1.height) == (50.0, 51.0, 30.2, 23.4, W, H)
    half = INTR.scaled(0.5).scaled(0.5)                                      # composes: 1/2 · 1/2 = 1/4
    quarter = INTR.scaled(0.25)
    assert (half.cx, half.cy, half.width, half.height) == pytest.approx((quarter.cx, quarter.cy, 15, 11))
    k = Intrinsics(500, 510, 319.5, 239.5, 640, 480).scaled((0.5, 0.25))    # per axis
    assert (k.cx, k.cy, k.width, k.height) == (159.5, 59.5, 320, 120)        # image centres stay centres
    assert image_scale(INTR, W // F, H // F) == 1.0 / F and image_scale(INTR, W, H) == 1.0
    with pytest.raises(ValueError):
        INTR.scaled(0.0)


def _scene(device):
    rng = np.random.default_rng(3)
    n = 300
    means = np.c_[rng.uniform(-0.9, 0.9, n), rng.uniform(-0.7, 0.7, n), rng.uniform(1.8, 2.6, n)]
    host = {"means": means.astype(np.float32), "log_scales": np.log(rng.uniform(0.05, 0.12, (n, 3))).astype(np.float32),
            "quats": rng.normal(size=(n, 4)).astype(np.float32),
            "opacity_logits": rng.uniform(0.5, 3.0, n).astype(np.float32),
            "colors": rng.uniform(0.0, 1.0, (n, 3)).astype(np.float32)}
    c2w = make_pose(so3_exp(np.array([0.03, -0.02, 0.01])), np.array([0.02, -0.01, 0.05]))
    g = to_device(host, device)
    full = render(g, Camera.from_intrinsics(INTR, invert_pose(c2w)))
    rgb, depth = full.color.numpy(), full.depth.numpy()
    sm = Submap(id=0, gaussians=host, keyframe_ids=[7], keyframe_c2w=[c2w], keyframe_rgb=[rgb],
                keyframe_depth=[depth])
    sm.finish(max_side=21)                    # ceil(62 / 21) = 3: keyframes stored box-downscaled by 3
    assert sm.keyframe_scale == pytest.approx(1.0 / F) and sm.keyframe_rgb[0].shape == (H // F, W // F, 3)
    slam = SimpleNamespace(submaps=[sm], intrinsics=INTR, device=device, loop_closer=None, loop_reports=[])
    return slam, sm, g, c2w, rgb


def test_downsampled_keyframe_same_image_on_every_path(device):
    slam, sm, g, c2w, _ = _scene(device)
    h, w = sm.keyframe_depth[0].shape
    ref = np.clip(render_keyframe(g, INTR, sm, 0).color.numpy(), 0, 1)           # evaluate_keyframes
    cams = {"keyframes": keyframe_camera(INTR, sm, 0),
            "refine (camera_for_image)": camera_for_image(INTR, w, h, c2w),
            "lsw eval at run.downscale": Camera.from_intrinsics(INTR.scaled(sm.keyframe_scale), invert_pose(c2w))}
    for name, cam in cams.items():
        assert cam == cams["keyframes"], name
    images = {"report views": views_from_slam(slam)[0]["render"],
              "global_map.render_views": np.clip(render_views(g, INTR, c2w, scale=sm.keyframe_scale)[0], 0, 1),
              "lsw eval": np.clip(_render_acc(g, INTR.scaled(1.0 / F), c2w)[0], 0, 1)}
    for name, img in images.items():
        assert img.shape == ref.shape == (h, w, 3), name
        assert np.array_equal(img, ref), name
    rows = evaluate_keyframes(slam)
    assert [(r["keyframe"], r["submap"]) for r in rows] == [(7, 0)]
    assert rows[0]["psnr"] == psnr(ref.astype(np.float32), sm.keyframe_color(0))    # the same render
    if min(h, w) >= 11:   # SSIM on the device: the SciPy (scikit-image) definition to float32 precision
        from lsw.eval.metrics import ssim
        assert abs(rows[0]["ssim"] - ssim(ref.astype(np.float32), sm.keyframe_color(0))) <= 2e-5
    else:
        assert np.isnan(rows[0]["ssim"])


def _centroid(alpha):
    v, u = np.mgrid[:alpha.shape[0], :alpha.shape[1]]
    return np.array([(alpha * u).sum(), (alpha * v).sum()]) / alpha.sum()


def test_downsampled_render_sits_where_the_box_filter_puts_it(device):
    """A Gaussian rendered at full resolution and box-downscaled by 3 has its centroid at
    (x − 1) / 3 (linear filter): the 1/3-scale camera of the rule renders it there; the old c·s
    scaling (s = 20/62 from the image widths) was a third of a pixel and more off."""
    g = Gaussians.from_numpy(np.array([[0.35, -0.25, 2.0]]), np.log(np.full((1, 3), 0.08)), np.array([[1.0, 0, 0, 0]]),
                             np.array([3.0]), np.ones((1, 3)), device=device)
    full = render(g, Camera.from_intrinsics(INTR, np.eye(4))).alpha.numpy()
    assert full[:, W - W % F:].max() < 1e-6 and full[H - H % F:].max() < 1e-6     # not in the dropped border
    want = _centroid(downscale_rgb(full[..., None], F)[..., 0])
    assert np.allclose(want, (_centroid(full) - 1.0) / F, atol=2e-3)   # up to the sampling within a block
    got = _centroid(render(g, Camera.from_intrinsics(INTR, np.eye(4), 1.0 / F)).alpha.numpy())
    w, h = W // F, H // F
    s = w / W
    old_cam = Camera(INTR.fx * s, INTR.fy * s, INTR.cx * s, INTR.cy * s, w, h, np.eye(4))
    old = _centroid(render(g, old_cam).alpha.numpy())
    assert np.abs(got - want).max() < 0.01, (got, want)
    assert np.abs(old - want).max() > 0.1, (old, want)
