"""Gauss–Newton tracking (tracking.method: gn), the iteration harness it runs on, and frustum culling."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lsw.config import load_config
from lsw.geometry import invert_pose, make_pose, rotation_angle_deg, se3_exp, so3_exp
from lsw.io.types import Intrinsics
from lsw.kernels import Camera, Gaussians
from lsw.kernels import rasterize as render_mod
from lsw.kernels.rasterize import render
from lsw.slam.frontend.tracking import Tracker
from lsw.slam.harness import StepHarness, capacity_for

from test_tracking import _scene

INTR = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)


def _view(g, c2w):
    out = render(g, Camera(INTR.fx, INTR.fy, INTR.cx, INTR.cy, 64, 48, invert_pose(c2w)))
    a = out.alpha.numpy()
    return (out.color.numpy().astype(np.float32),
            np.where(a > 0.5, out.depth.numpy() / np.maximum(a, 1e-6), 0.0).astype(np.float32))


def _errors(c2w, c2w_true):
    e = invert_pose(c2w_true) @ c2w
    return float(np.linalg.norm(e[:3, 3])), float(rotation_angle_deg(e[:3, :3]))


def _gn_cfg(*extra):
    return load_config("tum", overrides=["tracking.method=gn", "tracking.gn_min_width=16", *extra]).tracking


@pytest.mark.parametrize("perturb", [0.5, 2.0])
def test_gn_recovers_perturbation(device, rng, perturb):
    """From ~1 cm / 0.7° and ~4 cm / 2.8° off, GN ends within 1 mm / 0.05° of the true pose, with at most
    levels × gn_iterations evaluations; the final loss is below the initial one."""
    g = Gaussians.from_numpy(**_scene(rng), device=device)
    c2w_true = make_pose(so3_exp(np.array([0.02, -0.03, 0.01])), np.array([0.05, -0.02, 0.1]))
    rgb, depth = _view(g, c2w_true)
    c2w_init = c2w_true @ se3_exp(perturb * np.array([0.015, -0.01, 0.01, 0.015, -0.01, 0.02]))
    cfg = _gn_cfg()
    tr = Tracker(cfg, INTR, device)
    res = tr.track(g, rgb, depth, c2w_init)
    t, r = _errors(res.c2w, c2w_true)
    assert res.ok and res.loss < res.init_loss
    assert t < 1e-3 and r < 0.05, (t, r)
    assert 1 <= res.iterations <= len(tr._gn.factors) * cfg.gn_iterations


def test_gn_matches_across_modes_and_culling(device, rng, monkeypatch):
    """Eager, fixed-capacity and captured (Warp's APIC on the CPU) evaluations give the same pose; culling
    to the frustum does not change it; a too-small capacity is detected and the evaluation redone."""
    monkeypatch.setattr(render_mod, "_MAX_CPU_PARTS", 1)   # as a captured render: one host thread
    g = Gaussians.from_numpy(**_scene(rng), device=device)
    c2w_true = make_pose(so3_exp(np.array([0.01, -0.02, 0.01])), np.array([0.03, -0.01, 0.05]))
    rgb, depth = _view(g, c2w_true)
    c2w_init = c2w_true @ se3_exp(np.array([0.01, -0.01, 0.005, 0.01, -0.005, 0.01]))
    poses = {}
    for mode in ("eager", "capacity", "graph"):
        tr = Tracker(_gn_cfg(), INTR, device, mode=mode)
        for _ in range(2):                   # the second frame replays the first frame's graphs
            res = tr.track(g, rgb, depth, c2w_init)
        poses[mode] = res.c2w
        if mode == "graph":
            assert tr.n_captures == len(tr._gn.factors), tr.n_captures
        assert tr.n_overflows == 0
    for mode in ("capacity", "graph"):
        assert np.abs(poses[mode] - poses["eager"]).max() < 1e-6, mode
    no_cull = Tracker(_gn_cfg("tracking.cull=false"), INTR, device).track(g, rgb, depth, c2w_init)
    assert np.abs(no_cull.c2w - poses["eager"]).max() < 1e-5
    # overflow: shrink every level's capacity after a first frame → detected, redone, same pose
    tr = Tracker(_gn_cfg(), INTR, device, mode="capacity")
    tr.track(g, rgb, depth, c2w_init)
    for h in tr._gn.harnesses.values():
        h.fixed.set_capacity(16)
    tr._gn.counts = {f: 1 for f in tr._gn.counts}
    res = tr.track(g, rgb, depth, c2w_init)
    assert tr.n_overflows >= 1
    assert np.abs(res.c2w - poses["eager"]).max() < 1e-6


def test_gn_culling_keeps_what_the_camera_sees(device, rng):
    """A submap twice as wide as the view: culling renders fewer Gaussians, same pose."""
    p = _scene(rng)
    far = {k: v.copy() for k, v in p.items()}
    far["means"] = far["means"] + np.array([8.0, 0.0, 0.0], np.float32)    # out of view
    both = {k: np.concatenate([p[k], far[k]]) for k in p}
    g = Gaussians.from_numpy(**both, device=device)
    c2w_true = make_pose(so3_exp(np.array([0.01, -0.02, 0.01])), np.array([0.03, -0.01, 0.05]))
    rgb, depth = _view(g, c2w_true)
    c2w_init = c2w_true @ se3_exp(np.array([0.01, -0.01, 0.005, 0.01, -0.005, 0.01]))
    tr = Tracker(_gn_cfg(), INTR, device)
    res = tr.track(g, rgb, depth, c2w_init)
    gn = tr._gn
    assert gn.n_cap < len(both["means"]) * 0.7
    t, r = _errors(res.c2w, c2w_true)
    assert t < 1e-3 and r < 0.05


def test_gn_failure_is_reported_and_recovered_from_odometry(device, rng):
    """A frame that does not overlap the map fails (ok False, initial pose kept); a bad initial guess with
    an odometry prior is re-initialised from RGB-D odometry."""
    g = Gaussians.from_numpy(**_scene(rng), device=device)
    rgb, depth = _view(g, np.eye(4))
    turned = make_pose(so3_exp(np.array([0.0, np.pi, 0.0])), np.zeros(3))   # looking away from the map
    tr = Tracker(_gn_cfg(), INTR, device)
    res = tr.track(g, rgb, depth, turned)
    assert not res.ok and np.allclose(res.c2w, turned)
    c2w_b = make_pose(so3_exp(np.array([0.0, 0.01, 0.0])), np.array([0.02, 0.0, 0.0]))
    rgb_b, depth_b = _view(g, c2w_b)
    bad = make_pose(so3_exp(np.array([0.0, 0.12, 0.05])), np.array([0.3, -0.15, 0.1]))
    tr = Tracker(_gn_cfg(), INTR, device)
    tr.running_loss = 1e-4            # as if earlier frames tracked with a tiny loss
    res = tr.track(g, rgb_b, depth_b, bad, prev_frame=(rgb, depth), c2w_prev=np.eye(4))
    assert res.ok and res.reinitialised
    t, _ = _errors(res.c2w, c2w_b)
    assert t < 0.01, t


class _CountingStep:
    """A harness step that records how often it ran and renders once per iteration."""

    def __init__(self, g, cam):
        self.g, self.cam, self.calls = g, cam, 0

    def iteration(self, renderer):
        self.calls += 1
        renderer(self.g, self.cam)


def test_harness_modes_overflow_and_capture_failure(device, rng, monkeypatch):
    g = Gaussians.from_numpy(**_scene(rng), device=device)
    cam = Camera(INTR.fx, INTR.fy, INTR.cx, INTR.cy, 64, 48, np.eye(4))
    step = _CountingStep(g, cam)
    eager = StepHarness(device, "eager")
    count = eager.exact_count(step)
    assert count > 0 and eager.status().fits and eager.capacity is None
    h = StepHarness(device, "graph")
    h.begin(count, key=1)
    assert h.capacity == capacity_for(count) and h.capacity >= 1.5 * count
    for _ in range(4):
        h.launch(step)
    st = h.status()
    assert st.fits and st.count == count and h.n_captures == 1
    assert step.calls == 3            # one plain warm-up launch, one captured, then replays
    h.begin(count, key=2)             # a new key drops the graph: captured again
    h.launch(step)
    h.launch(step)
    assert h.n_captures == 2
    # overflow: detected by status(), capacity raised, graph dropped
    h.fixed.set_capacity(16)
    h.invalidate()
    h.launch(step)
    st = h.status()
    assert not st.fits and h.n_overflows == 1 and h.capacity >= 1.5 * count and h.graph is None

    def no_capture(*args, **kwargs):
        raise RuntimeError("capture not supported here")
    monkeypatch.setattr(wp, "ScopedCapture", no_capture)
    b = StepHarness(device, "graph")
    b.begin(count)
    for _ in range(3):
        b.launch(step)
    assert b.mode == "capacity" and b.status().fits


def test_failed_frame_starts_a_new_submap(tmp_path, device):
    """tracking.recovery: a frame that does not fit the map (its depth pushed 1 m back, colour mirrored: the
    jump check fires, odometry cannot explain it) is reported as failed and starts a new submap; the run
    goes on (the next frame may fail again against a map made from that frame). Without recovery the
    failure is only reported."""
    from lsw.io import synthetic as synth
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM
    ds = open_dataset(synth.generate_sequence(tmp_path / "scene", size="tiny", seed=0), max_frames=8)
    frames = list(ds)
    bad = frames[5]
    bad.depth = np.where(bad.depth > 0, bad.depth + 1.0, 0.0).astype(np.float32)
    bad.rgb = np.ascontiguousarray(bad.rgb[:, ::-1])
    cfg = load_config("synthetic", overrides=["loop.enabled=false", "mapping.iterations=15",
                                              "mapping.new_submap_iterations=30", "mapping.keyframe_every=1",
                                              "tracking.jump_residual_ratio=3"])
    assert cfg.tracking.method == "gn" and cfg.tracking.recovery
    slam = SLAM(cfg, ds.intrinsics, device)
    results = [slam.step(f) for f in frames]
    assert all(r.tracked for r in results[1:5])
    assert not results[5].tracked and results[5].new_submap and results[5].submap_id == 1
    assert len(slam.submaps) >= 2 and all(np.all(np.isfinite(r.c2w)) for r in results)
    assert len(results) == len(frames)
    cfg.tracking.recovery = False
    slam = SLAM(cfg, ds.intrinsics, device)
    results = [slam.step(f) for f in frames]
    assert not results[5].tracked and not results[5].new_submap and len(slam.submaps) == 1


def test_depth_only_retry_keeps_a_frame_whose_colour_broke(tmp_path, device):
    """tracking.depth_only_retry: a frame whose colour no longer matches the map (an exposure step to 0.3x:
    the final loss jumps, the failure check fires; odometry cannot fix colour) but whose depth does is
    aligned again on depth alone and kept — tracked, no new submap, its pose error that of its neighbour;
    without the retry it fails and starts a submap."""
    from lsw.io import synthetic as synth
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM
    ds = open_dataset(synth.generate_sequence(tmp_path / "scene", size="tiny", seed=0), max_frames=8)
    over = ["loop.enabled=false", "mapping.iterations=15", "mapping.new_submap_iterations=30",
            "mapping.keyframe_every=1", "tracking.first_pose_from_gt=true"]
    runs = {}
    for retry in ("false", "true"):
        frames = list(ds)
        frames[5].rgb = (0.3 * frames[5].rgb).astype(np.float32)
        cfg = load_config("synthetic", overrides=[*over, f"tracking.depth_only_retry={retry}"])
        assert cfg.tracking.method == "gn" and cfg.tracking.recovery and cfg.tracking.fail_loss_ratio > 0
        slam = SLAM(cfg, ds.intrinsics, device)
        runs[retry] = ([slam.step(f) for f in frames], slam, frames)
    plain, (kept, slam, frames) = runs["false"][0], runs["true"]
    assert not plain[5].tracked and plain[5].new_submap
    assert all(r.tracked for r in kept[1:]) and not any(r.new_submap for r in kept[1:]) and len(slam.submaps) == 1
    assert slam.tracker.depth_only_frames >= 1
    e4, _ = _errors(kept[4].c2w, frames[4].c2w_gt)
    e5, _ = _errors(kept[5].c2w, frames[5].c2w_gt)
    e5_plain, _ = _errors(plain[5].c2w, frames[5].c2w_gt)
    assert abs(e5 - e4) < 0.01 and e5 < e5_plain, (e4, e5, e5_plain)


def test_device_pyramid_matches_host_downscale(device, rng):
    """lsw.kernels.image: the device block downscales give the host functions' results (NaN, 0 and depth
    steps included)."""
    from lsw.kernels.image import downscale_depth, downscale_rgb
    from lsw.slam import submap
    rgb = rng.uniform(0, 1, (50, 66, 3)).astype(np.float32)
    depth = rng.uniform(1.0, 1.02, (50, 66)).astype(np.float32)
    depth[:, 30:] += 1.0                              # a depth step inside some blocks
    depth[rng.uniform(size=depth.shape) < 0.1] = 0.0
    for f in (2, 4):
        h, w = 50 // f, 66 // f
        d_rgb = wp.zeros((h, w), dtype=wp.vec3, device=device)
        d_dep = wp.zeros((h, w), dtype=float, device=device)
        downscale_rgb(wp.array(rgb, dtype=wp.vec3, device=device), f, d_rgb)
        downscale_depth(wp.array(depth, dtype=float, device=device), f, d_dep)
        np.testing.assert_allclose(d_rgb.numpy(), submap.downscale_rgb(rgb, f), atol=1e-6)
        ref = submap.downscale_depth(depth, f)
        assert np.array_equal(d_dep.numpy() > 0, ref > 0)
        np.testing.assert_allclose(d_dep.numpy(), ref, atol=1e-6)


def _quadratic(A, target):
    """An evaluation (H, g, cost, ε) of ½ (δ − δ*)ᵀ A (δ − δ*) at a pose tangent δ."""
    def evaluate(delta):
        r = np.asarray(delta, np.float64) - target
        return A, A @ r, 0.5 * float(r @ A @ r), 0.0
    return evaluate


def test_levenberg_marquardt_converges_and_stops_on_rejections():
    from lsw.slam.align import LevenbergMarquardt
    A = np.diag([4.0, 3.0, 2.0, 1.0, 0.5, 0.25])
    target = np.array([0.02, -0.01, 0.015, 0.01, -0.02, 0.005])
    evaluate, zero = _quadratic(A, target), np.zeros(6)

    lm = LevenbergMarquardt(6, 1e-4, 10, 1e-9, max_rejections=1)
    assert lm.start(evaluate(zero), zero, zero)
    while lm.active:
        p = lm.propose()
        lm.update(evaluate(p[0]))
    np.testing.assert_allclose(lm.delta, target, atol=1e-6)      # se(3) composition: a few steps, not one

    worse = (A, A @ -target, 1e3, 0.0)                            # any evaluation with a higher cost
    lm = LevenbergMarquardt(6, 1e-4, 10, 1e-9, max_rejections=1)
    lm.start(evaluate(zero), zero, zero)
    lm.propose()
    lm.update(worse)
    assert not lm.active and lm.evaluations == 1                  # one rejection ends the level
    np.testing.assert_array_equal(lm.delta, zero)                 # ... at the last kept pose

    lm = LevenbergMarquardt(6, 1e-4, 10, 1e-9, max_rejections=0)  # 0: retry with 10x the damping
    lm.start(evaluate(zero), zero, zero)
    first = np.linalg.norm(lm.propose()[0])
    lm.update(worse)
    assert lm.active and lm.lam == pytest.approx(1e-3)
    assert np.linalg.norm(lm.propose()[0]) < first                # the damped retry is a shorter step


def test_levenberg_marquardt_takes_a_converged_step_without_evaluating_it():
    """take_converged_step: the step below tol that would only have confirmed convergence is taken as is —
    one evaluation less, the same pose to within tol."""
    from lsw.slam.align import LevenbergMarquardt
    A = np.diag([4.0, 3.0, 2.0, 1.0, 0.5, 0.25])
    target = np.array([0.02, -0.01, 0.015, 0.01, -0.02, 0.005])
    evaluate, zero = _quadratic(A, target), np.zeros(6)
    runs = {}
    for take in (False, True):
        lm = LevenbergMarquardt(6, 1e-4, 10, 1e-4, take_converged_step=take)
        lm.start(evaluate(zero), zero, zero)
        while lm.active:
            p = lm.propose()
            if p is None:
                break
            lm.update(evaluate(p[0]))
        runs[take] = lm
    checked, taken = runs[False], runs[True]
    assert checked.unevaluated_steps == 0 and taken.unevaluated_steps == 1
    assert taken.evaluations == checked.evaluations - 1 >= 1
    np.testing.assert_allclose(taken.delta, checked.delta, atol=1e-9)   # the same steps, the last one unverified
    np.testing.assert_allclose(taken.delta, target, atol=1e-4)
    assert not taken.active
