"""Tracking: constant-motion init, inlier mask, pose recovery on a tiny rendered scene."""
from __future__ import annotations

import numpy as np
import pytest

from lsw.geometry import invert_pose, make_pose, rotation_angle_deg, se3_exp, so3_exp
from lsw.kernels import rasterize as render_mod
from lsw.slam.frontend.tracking import constant_motion, inlier_mask


def test_constant_motion_extrapolates_one_step():
    T0 = make_pose(so3_exp(np.array([0.1, -0.2, 0.05])), np.array([0.3, 0.1, -0.2]))
    step = se3_exp(np.array([0.02, -0.01, 0.03, 0.01, 0.02, -0.015]))
    T1 = T0 @ step
    T2 = constant_motion(T1, T0)
    # T2 = T1 T0^-1 T1 : the world-frame motion T1 T0^-1 applied again
    np.testing.assert_allclose(T2, T1 @ invert_pose(T0) @ T1, atol=1e-12)
    # no second pose: stay
    np.testing.assert_allclose(constant_motion(T1, None), T1)
    # pure translation along x keeps going
    A, B = make_pose(np.eye(3), [0, 0, 0]), make_pose(np.eye(3), [0.1, 0, 0])
    np.testing.assert_allclose(constant_motion(B, A)[:3, 3], [0.2, 0, 0], atol=1e-12)


def test_inlier_mask_drops_gross_errors_and_invalid_depth():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 2, (48, 64)).astype(np.float32)
    depth[0, :10] = 0.0
    rendered = depth + rng.normal(0, 0.001, depth.shape).astype(np.float32)
    rendered[5, 5] = depth[5, 5] + 1.0   # gross outlier
    m = inlier_mask(rendered, depth, 50.0)
    assert m[5, 5] == 0 and m[0, :10].sum() == 0
    assert m.sum() >= depth.size - 12
    assert inlier_mask(rendered, np.zeros_like(depth), 50.0).sum() == 0


def _scene(rng, n=2500):
    """Textured back wall (z≈2), a box in front (z≈1.3), floor: enough structure for 6-DoF."""
    wall = np.stack([rng.uniform(-1.6, 1.6, n), rng.uniform(-1.2, 1.2, n), 2.0 + 0.02 * rng.normal(size=n)], 1)
    m = n // 3
    box = np.stack([rng.uniform(-0.4, 0.2, m), rng.uniform(-0.3, 0.3, m), rng.uniform(1.2, 1.4, m)], 1)
    floor = np.stack([rng.uniform(-1.5, 1.5, m), np.full(m, 0.8), rng.uniform(0.8, 2.0, m)], 1)
    means = np.concatenate([wall, box, floor]).astype(np.float32)
    k = len(means)
    colors = rng.uniform(0, 1, (k, 3)).astype(np.float32)
    colors[: n] = np.where((np.floor(wall[:, :1] * 4) + np.floor(wall[:, 1:2] * 4)) % 2 == 0, 0.9, 0.15) * \
        np.array([1.0, 0.6, 0.3], np.float32)
    return dict(means=means, log_scales=np.full((k, 3), np.log(0.05), np.float32),
                quats=np.tile(np.array([1, 0, 0, 0], np.float32), (k, 1)),
                opacity_logits=np.full(k, 2.0, np.float32), colors=colors)


def test_tracking_recovers_small_perturbation(device, rng):
    from lsw.config import load_config
    from lsw.io.types import Intrinsics
    from lsw.kernels import Gaussians
    from lsw.slam.frontend.tracking import Tracker

    params = _scene(rng)
    g = Gaussians.from_numpy(**params, device=device)
    intr = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    c2w_true = make_pose(so3_exp(np.array([0.02, -0.03, 0.01])), np.array([0.05, -0.02, 0.1]))
    from lsw.kernels import Camera
    from lsw.kernels.rasterize import render
    out = render(g, Camera(intr.fx, intr.fy, intr.cx, intr.cy, 64, 48, invert_pose(c2w_true)))
    rgb = out.color.numpy().astype(np.float32)
    alpha = out.alpha.numpy()
    depth = np.where(alpha > 0.5, out.depth.numpy() / np.maximum(alpha, 1e-6), 0.0).astype(np.float32)
    assert (depth > 0).mean() > 0.9
    # perturb by ~2 cm and ~1.5 degrees
    c2w_init = c2w_true @ se3_exp(np.array([0.015, -0.01, 0.01, 0.015, -0.01, 0.02]))
    cfg = load_config("tum-paper", overrides=["tracking.iterations=80", "tracking.lambda_color=0.6"]).tracking
    res = Tracker(cfg, intr, device).track(g, rgb, depth, c2w_init)
    err0 = invert_pose(c2w_true) @ c2w_init
    err = invert_pose(c2w_true) @ res.c2w
    t0, r0 = np.linalg.norm(err0[:3, 3]), rotation_angle_deg(err0[:3, :3])
    t1, r1 = np.linalg.norm(err[:3, 3]), rotation_angle_deg(err[:3, :3])
    assert res.ok and np.all(np.isfinite(res.c2w))
    assert res.loss < res.init_loss
    assert t1 < 0.3 * t0 and r1 < 0.3 * r0, (t0, t1, r0, r1)


def test_rgbd_odometry_on_real_frames(shared_dir):
    """The re-initialisation odometry (OpenCV 5 cv2.Odometry) on two real 7-Scenes frames 5 apart."""
    from lsw.io.datasets import open_dataset
    from lsw.slam.frontend.odometry import rgbd_odometry
    root = shared_dir / "data" / "7scenes-redkitchen-150-199"
    if not root.is_dir():
        pytest.skip("7-Scenes frames not present")
    ds = open_dataset(root)
    a, b = ds[0], ds[5]
    rel = rgbd_odometry(a.rgb, a.depth, b.rgb, b.depth, ds.intrinsics)
    assert rel is not None and np.all(np.isfinite(rel))
    gt = invert_pose(a.c2w_gt) @ b.c2w_gt
    err = invert_pose(gt) @ rel
    assert np.linalg.norm(err[:3, 3]) < 0.03 and rotation_angle_deg(err[:3, :3]) < 1.5
    # featureless input: no pose rather than a wrong one
    flat = np.zeros_like(a.depth)
    assert rgbd_odometry(a.rgb, flat, b.rgb, flat, ds.intrinsics) is None


def test_bad_init_triggers_odometry_reinit(device, rng):
    """An initial loss far above the running level re-initialises from RGB-D odometry; the pose
    stays finite and ends nearer the truth than the bad initial guess."""
    from lsw.config import load_config
    from lsw.io.types import Intrinsics
    from lsw.kernels import Camera, Gaussians
    from lsw.kernels.rasterize import render
    from lsw.slam.frontend.tracking import Tracker

    g = Gaussians.from_numpy(**_scene(rng), device=device)
    intr = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)

    def view(c2w):
        out = render(g, Camera(intr.fx, intr.fy, intr.cx, intr.cy, 64, 48, invert_pose(c2w)))
        a = out.alpha.numpy()
        return (out.color.numpy().astype(np.float32),
                np.where(a > 0.5, out.depth.numpy() / np.maximum(a, 1e-6), 0.0).astype(np.float32))

    c2w_a = np.eye(4)
    c2w_b = make_pose(so3_exp(np.array([0.0, 0.01, 0.0])), np.array([0.02, 0.0, 0.0]))
    rgb_a, depth_a = view(c2w_a)
    rgb_b, depth_b = view(c2w_b)
    bad = make_pose(so3_exp(np.array([0.0, 0.12, 0.05])), np.array([0.3, -0.15, 0.1]))
    cfg = load_config("tum-paper", overrides=["tracking.iterations=20"]).tracking
    tr = Tracker(cfg, intr, device)
    tr.running_loss = 1e-4            # as if earlier frames tracked with a tiny loss
    res = tr.track(g, rgb_b, depth_b, bad, prev_frame=(rgb_a, depth_a), c2w_prev=c2w_a)
    assert np.all(np.isfinite(res.c2w))
    assert res.reinitialised
    e_bad = np.linalg.norm((invert_pose(c2w_b) @ bad)[:3, 3])
    e = np.linalg.norm((invert_pose(c2w_b) @ res.c2w)[:3, 3])
    assert e < 0.2 * e_bad, (e, e_bad)


def test_capacity_mode_matches_eager(device, rng, monkeypatch):
    """The fixed-capacity iteration path, and that iteration captured and replayed ("graph"; on the CPU
    Warp's APIC capture), give the same pose as the eager path, with learning-rate decay and inlier-mask
    refresh on; a too-small capacity is detected and the frame is re-run eagerly with the same result."""
    # one host thread per CPU render (a captured render always uses one): the same summation order
    monkeypatch.setattr(render_mod, "_MAX_CPU_PARTS", 1)
    from lsw.config import load_config
    from lsw.io.types import Intrinsics
    from lsw.kernels import Camera, Gaussians
    from lsw.kernels.rasterize import render
    from lsw.slam.frontend.tracking import Tracker

    g = Gaussians.from_numpy(**_scene(rng), device=device, requires_grad=True)
    intr = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    c2w_true = make_pose(so3_exp(np.array([0.01, -0.02, 0.01])), np.array([0.03, -0.01, 0.05]))
    out = render(g, Camera(intr.fx, intr.fy, intr.cx, intr.cy, 64, 48, invert_pose(c2w_true)))
    a = out.alpha.numpy()
    rgb = out.color.numpy().astype(np.float32)
    depth = np.where(a > 0.5, out.depth.numpy() / np.maximum(a, 1e-6), 0.0).astype(np.float32)
    c2w_init = c2w_true @ se3_exp(np.array([0.01, -0.01, 0.005, 0.01, -0.005, 0.01]))
    cfg = load_config("tum-paper", overrides=["tracking.iterations=12", "tracking.lr_final_factor=0.3",
                                        "tracking.inlier_refresh_every=5"]).tracking
    eager = Tracker(cfg, intr, device, mode="eager")
    fixed = Tracker(cfg, intr, device, mode="capacity")
    r_e = eager.track(g, rgb, depth, c2w_init)
    r_f = fixed.track(g, rgb, depth, c2w_init)
    assert r_e.ok and r_f.ok and r_e.loss < r_e.init_loss
    assert np.abs(r_e.c2w - r_f.c2w).max() < 1e-6, np.abs(r_e.c2w - r_f.c2w).max()
    assert abs(r_e.loss - r_f.loss) <= 1e-5 * abs(r_e.loss)
    assert fixed.n_overflows == 0 and fixed._harness.capacity >= fixed._last_count
    # the captured iteration (on the CPU: Warp's APIC capture/replay), reused for a second frame
    graph = Tracker(cfg, intr, device, mode="graph")
    for _ in range(2):
        r_g = graph.track(g, rgb, depth, c2w_init)
        assert graph.mode == "graph" and graph.n_captures == 1
        assert np.abs(r_e.c2w - r_g.c2w).max() < 1e-6, np.abs(r_e.c2w - r_g.c2w).max()
    # the learning-rate decay reaches the device array the Adam step reads
    step = fixed._step
    np.testing.assert_allclose(step.opt.groups[0].lr_arr.numpy(),
                               step.lr_base.numpy() * 0.3 ** (12 / 11), rtol=1e-5)
    # a failing capture: logged, the harness runs plain fixed-capacity launches, the frame is still tracked

    def no_capture(*args, **kwargs):
        raise RuntimeError("capture not supported here")
    import warp as wp
    monkeypatch.setattr(wp, "ScopedCapture", no_capture)
    broken = Tracker(cfg, intr, device, mode="graph")
    r_b = broken.track(g, rgb, depth, c2w_init)
    assert broken._harness.mode == "capacity" and np.abs(r_e.c2w - r_b.c2w).max() < 1e-6
    monkeypatch.undo()
    monkeypatch.setattr(render_mod, "_MAX_CPU_PARTS", 1)
    # overflow: force a tiny capacity → detected, frame re-run eagerly, capacity grown for the next frame
    h = fixed._harness
    h.fixed.set_capacity(16)
    keep = h.begin
    h.begin = lambda count=0, key=None: h.status_max.zero_()   # keep the tiny capacity for this frame
    r_o = fixed.track(g, rgb, depth, c2w_init)
    assert fixed.n_overflows == 1 and h.capacity >= 1.5 * fixed._last_count
    assert np.abs(r_o.c2w - r_e.c2w).max() < 1e-6
    h.begin = keep
    r_n = fixed.track(g, rgb, depth, c2w_init)
    assert h.capacity >= 1.5 * fixed._last_count and fixed.n_overflows == 1
    assert np.abs(r_n.c2w - r_e.c2w).max() < 1e-6


def test_camera_frame_copy_renders_like_world_frame(device, rng):
    """The tracker renders camera-frame copies of the Gaussians (μ' = Rμ + t, q' = q_R ⊗ q; padding rows
    behind the camera) with the identity camera: same image as the world-frame Gaussians at T_cw."""
    from lsw.config import load_config
    from lsw.io.types import Intrinsics
    from lsw.kernels import Camera, Gaussians
    from lsw.kernels.rasterize import render
    from lsw.slam.frontend.tracking_step import TrackingStep

    p = _scene(rng)
    k = len(p["means"])
    p["log_scales"] = np.log(rng.uniform(0.01, 0.08, (k, 3))).astype(np.float32)   # anisotropic, rotated
    p["quats"] = rng.normal(size=(k, 4)).astype(np.float32)
    g = Gaussians.from_numpy(**p, device=device)
    intr = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    T_cw = invert_pose(make_pose(so3_exp(np.array([0.1, -0.2, 0.15])), np.array([0.1, -0.05, 0.2])))
    ref = render(g, Camera(intr.fx, intr.fy, intr.cx, intr.cy, 64, 48, T_cw))
    z = np.zeros((48, 64), np.float32)
    kept = {}
    for cull in (False, True):       # culled to the frustum (margin 0): the same image from fewer Gaussians
        cfg = load_config("tum-paper", overrides=[f"tracking.cull={str(cull).lower()}", "tracking.cull_margin=0"]).tracking
        step = TrackingStep(cfg, intr, device, pad=True)
        step.load_frame(g, T_cw, np.zeros((48, 64, 3), np.float32), z, z)
        assert step.n_cap > step.n                     # padded
        kept[cull] = step.n
        got = render(step.g, step.cam)
        for a, b in ((ref.color, got.color), (ref.depth, got.depth), (ref.alpha, got.alpha)):
            assert np.abs(a.numpy() - b.numpy()).max() < 1e-4
    assert kept[False] == k and 0 < kept[True] < k, kept
    assert ref.alpha.numpy().mean() > 0.3
