"""Submap trigger, expansion sampling, and a short end-to-end SLAM run with outputs."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lsw.geometry import make_pose, so3_exp
from lsw.config import load_config
from lsw.io import synthetic as synth
from lsw.slam.frontend.mapping import backproject, expansion_candidates, neighbour_radius, sample_new_gaussians
from lsw.slam.submap import (Submap, downscale_depth, downscale_rgb, gaussians_on_surface,
                             should_start_new_submap)


class _Intr:
    fx = fy = 50.0
    cx, cy, width, height = 31.5, 23.5, 64, 48


def test_motion_trigger_thresholds():
    cfg = load_config("tum").submaps
    sm = Submap(id=0)
    assert not should_start_new_submap(sm, np.eye(4), 5, cfg)          # no keyframe yet
    sm.add_keyframe(0, np.eye(4), np.zeros((2, 2, 3), np.float32), np.zeros((2, 2), np.float32))
    assert not should_start_new_submap(sm, make_pose(np.eye(3), [0.3, 0.3, 0.0]), 10, cfg)   # 0.42 m
    assert should_start_new_submap(sm, make_pose(np.eye(3), [0.4, 0.35, 0.0]), 10, cfg)      # 0.53 m
    assert not should_start_new_submap(sm, make_pose(so3_exp([0, math.radians(45), 0]), [0, 0, 0]), 10, cfg)
    assert should_start_new_submap(sm, make_pose(so3_exp([0, math.radians(55), 0]), [0, 0, 0]), 10, cfg)


def test_interval_trigger():
    cfg = load_config("scannet").submaps
    sm = Submap(id=0, first_frame=10)
    sm.add_keyframe(10, np.eye(4), np.zeros((2, 2, 3), np.float32), np.zeros((2, 2), np.float32))
    far = make_pose(np.eye(3), [5.0, 0, 0])
    assert not should_start_new_submap(sm, far, 59, cfg)     # motion is ignored
    assert should_start_new_submap(sm, np.eye(4), 60, cfg)


def test_finish_moves_to_host_and_downsamples():
    sm = Submap(id=3, gaussians={"means": np.zeros((2, 3), np.float32), "log_scales": np.zeros((2, 3), np.float32),
                                 "quats": np.zeros((2, 4), np.float32), "opacity_logits": np.zeros(2, np.float32),
                                 "colors": np.zeros((2, 3), np.float32)})
    d = np.arange(48 * 64, dtype=np.float32).reshape(48, 64)
    sm.add_keyframe(0, np.eye(4), np.ones((48, 64, 3), np.float32), d)
    sm.finish(max_side=32)
    assert sm.finished and len(sm) == 2
    assert sm.keyframe_rgb[0].shape == (24, 32, 3) and sm.keyframe_depth[0].shape == (24, 32)
    np.testing.assert_array_equal(sm.keyframe_depth[0], downscale_depth(d, 2))
    assert sm.keyframe_scale == 0.5


def test_finished_keyframes_keep_8bit_colour_as_uint8_bit_for_bit(tmp_path):
    """8-bit colour as read_color makes it is stored as uint8 once the submap is finished and reads back
    bit for bit (keyframe_color, keyframe_images); other colour stays float32 (checkpoints keep the stored
    arrays: tests/test_checkpoint.py)."""
    import cv2

    from lsw.io.images import pack_color, read_color
    rng = np.random.default_rng(0)
    q = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), q[:, :, ::-1])
    rgb = read_color(tmp_path / "c.png")
    smooth = rng.random((12, 16, 3)).astype(np.float32)                 # not 8-bit values
    assert pack_color(smooth) is smooth and pack_color(np.full((2, 2, 3), 1.5, np.float32)).dtype == np.float32
    sm = Submap(id=0, gaussians={k: np.zeros((1,) + sh, np.float32) for k, sh in
                                 (("means", (3,)), ("log_scales", (3,)), ("quats", (4,)), ("opacity_logits", ()),
                                  ("colors", (3,)))})
    sm.add_keyframe(0, np.eye(4), rgb, np.ones((12, 16), np.float32))
    sm.add_keyframe(1, np.eye(4), smooth, np.ones((12, 16), np.float32))
    sm.finish(max_side=640)
    assert sm.keyframe_rgb[0].dtype == np.uint8 and sm.keyframe_rgb[1].dtype == np.float32
    assert sm.keyframe_color(0).dtype == np.float32
    np.testing.assert_array_equal(sm.keyframe_color(0).view(np.uint32), rgb.view(np.uint32))
    np.testing.assert_array_equal(sm.keyframe_color(1), smooth)
    np.testing.assert_array_equal(sm.keyframe_images(0, 1)[0], rgb)
    np.testing.assert_array_equal(sm.keyframe_images(0, 2)[0], downscale_rgb(rgb, 2))


def test_backproject_inverts_projection():
    depth = np.full((48, 64), 2.0, np.float32)
    c2w = make_pose(so3_exp([0.1, 0.2, 0.0]), [0.5, 0.0, 1.0])
    pix = np.array([0, 63, 48 * 64 - 1, 24 * 64 + 31])
    pts = backproject(depth, _Intr, c2w, pix)
    cam = (pts - c2w[:3, 3]) @ c2w[:3, :3]
    u = cam[:, 0] / cam[:, 2] * _Intr.fx + _Intr.cx
    v = cam[:, 1] / cam[:, 2] * _Intr.fy + _Intr.cy
    np.testing.assert_allclose(u, pix % 64, atol=1e-6)
    np.testing.assert_allclose(v, pix // 64, atol=1e-6)
    np.testing.assert_allclose(cam[:, 2], 2.0, atol=1e-6)


def test_expansion_candidates():
    depth = np.full((4, 4), 1.0, np.float32)
    depth[0, 0] = 0.0
    alpha = np.ones((4, 4), np.float32)
    alpha[1, 1] = 0.5                      # low alpha
    rdepth = depth + 0.001
    rdepth[2, 2] = 3.0                     # gross depth error
    c = expansion_candidates(depth, alpha, rdepth, 0.98, 40.0)
    assert set(c.tolist()) == {5, 10}
    assert set(expansion_candidates(depth, None, None, 0.98, 40.0).tolist()) == set(range(1, 16))


def test_sampling_respects_rho_and_count(rng):
    cfg = load_config("tum").mapping
    h, w = 48, 64
    depth = rng.uniform(1.0, 1.5, (h, w)).astype(np.float32)
    rgb = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    c2w = np.eye(4)
    all_pts = backproject(depth, _Intr, c2w, np.arange(h * w))
    existing = all_pts[::7].astype(np.float32) + 0.002   # existing means near every 7th pixel
    cand = np.arange(h * w)
    new = sample_new_gaussians(rgb, depth, _Intr, c2w, existing, cand, 500, cfg, rng)
    n = len(new["means"])
    assert 0 < n <= 500
    d, _ = cKDTree(existing).query(new["means"])
    assert np.all(d >= cfg.min_distance - 1e-6)
    s = np.exp(new["log_scales"])
    assert np.all((s >= cfg.min_scale - 1e-9) & (s <= cfg.max_scale + 1e-9))
    np.testing.assert_allclose(1 / (1 + np.exp(-new["opacity_logits"])), 0.5, atol=1e-6)
    np.testing.assert_array_equal(new["quats"], np.tile([1, 0, 0, 0], (n, 1)))
    # colours are the pixel colours of the sampled points
    idx = cKDTree(all_pts).query(new["means"])[1]
    np.testing.assert_allclose(new["colors"], rgb.reshape(-1, 3)[idx], atol=1e-6)
    # all candidates (−1) with no existing Gaussians
    new_all = sample_new_gaussians(rgb, depth, _Intr, c2w, np.zeros((0, 3), np.float32), cand, -1, cfg, rng)
    assert len(new_all["means"]) == h * w


def _reference_new_gaussians(pts, existing, cfg):
    """Brute force (pairwise distances, float64): the kept points (no existing mean within ρ) and their
    scales, sqrt(mean squared distance to the min(3, n_all − 1) nearest of existing ∪ kept, excluding the
    point itself), a neighbour beyond r = max(ρ, √3·max_scale) counting as +inf, clipped."""
    r = max(cfg.min_distance, math.sqrt(3.0) * cfg.max_scale)
    ex = np.asarray(existing, np.float64)
    if len(ex):
        d_ex = np.linalg.norm(pts[:, None, :] - ex[None], axis=2)
        pts = pts[~(d_ex.min(axis=1) < cfg.min_distance)]
    n, n_all = len(pts), len(ex) + len(pts)
    if n == 0 or n_all < 2:
        return pts, np.full(n, cfg.max_scale)
    union = np.concatenate([ex, pts])
    d = np.linalg.norm(pts[:, None, :] - union[None], axis=2)
    d[np.arange(n), len(ex) + np.arange(n)] = -1.0           # the point itself
    d = np.sort(d, axis=1)[:, 1:1 + min(3, n_all - 1)]
    d[d > r] = np.inf
    with np.errstate(over="ignore"):
        s = np.sqrt(np.mean(d ** 2, axis=1))
    return pts, np.clip(s, cfg.min_scale, cfg.max_scale)


def _sampling_cases(rng, every: int):
    """(rgb, depth, intr, c2w, {name: existing means}) of a 16x12 view: existing means near the view's points
    (every ``every``-th, 1 cm noise), far outside their box, duplicated, or none."""
    h, w = 12, 16
    intr = type("I", (), dict(fx=12.0, fy=12.0, cx=7.5, cy=5.5, width=w, height=h))
    depth = rng.uniform(1.0, 1.3, (h, w)).astype(np.float32)
    rgb = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    c2w = make_pose(so3_exp([0.1, -0.2, 0.05]), [0.3, -0.1, 0.2])
    all_pts = backproject(depth, intr, c2w, np.arange(h * w))
    near = (all_pts[::every] + rng.normal(0, 0.01, (len(all_pts[::every]), 3))).astype(np.float32)
    far = np.array([[50.0, 0, 0], [-40.0, 3, 1]], np.float32)
    cases = {"near": near, "near+far": np.concatenate([near, far]), "far only": far, "one far": far[:1],
             "duplicated": np.repeat(near[:4], 2, axis=0), "none": np.zeros((0, 3), np.float32)}
    return rgb, depth, intr, c2w, cases


def test_sampling_scales_match_brute_force(rng):
    """Scales use the 3 nearest means of the submap (existing ∪ new), the ρ test the existing ones: against a
    brute-force reference, with existing means near, far outside the new points' box, duplicated, or none."""
    cfg = load_config("tum").mapping
    rgb, depth, intr, c2w, cases = _sampling_cases(rng, every=5)
    h, w = depth.shape
    for name, existing in cases.items():
        for cand in (np.arange(h * w), np.arange(2), np.arange(1)):
            new = sample_new_gaussians(rgb, depth, intr, c2w, existing, cand, -1, cfg, rng)
            ref_pts, ref_s = _reference_new_gaussians(backproject(depth, intr, c2w, cand), existing, cfg)
            np.testing.assert_allclose(new["means"], ref_pts, atol=1e-6, err_msg=name)
            np.testing.assert_allclose(np.exp(new["log_scales"]), np.repeat(ref_s[:, None], 3, axis=1),
                                       rtol=1e-5, err_msg=f"{name}, {len(cand)} candidates")


@pytest.mark.parametrize("min_distance", [0.01, 0.0])
def test_sampling_with_the_device_neighbour_search_matches_the_kdtrees(rng, device, min_distance):
    """lsw.kernels.neighbours (mapping.neighbour_search grid): the same Gaussians as the KD-trees, bit for bit —
    existing means near (some within ρ), far outside the new points' box, duplicated, or none; given as a
    host array or as a device array; ρ on and off."""
    import warp as wp
    from lsw.kernels.neighbours import NeighbourSearch
    cfg = load_config("tum", overrides=[f"mapping.min_distance={min_distance}"]).mapping
    rgb, depth, intr, c2w, cases = _sampling_cases(rng, every=3)
    h, w = depth.shape
    search = NeighbourSearch(device, cfg.min_distance, neighbour_radius(cfg))
    rejected = 0
    for name, existing in cases.items():
        for cand in (np.arange(h * w), np.arange(2), np.arange(1)):
            ref = sample_new_gaussians(rgb, depth, intr, c2w, existing, cand, -1, cfg, rng)
            on_device = wp.array(existing, dtype=wp.vec3, device=device)
            for base in (existing, on_device):
                got = sample_new_gaussians(rgb, depth, intr, c2w, base, cand, -1, cfg, rng, search=search)
                for key in ref:
                    np.testing.assert_array_equal(got[key], ref[key], err_msg=f"{name}, {len(cand)}: {key}")
            rejected += len(cand) - len(ref["means"])
    assert (rejected > 0) == (min_distance > 0)          # the ρ test did reject some samples


def test_gaussians_on_surface_keeps_the_seen_surface_only():
    """carry_over's selection: Gaussians on the observed surface stay; those in front of it, behind it
    (occluded) or outside the view go; float32 copies of every parameter."""
    from lsw.io.types import Intrinsics
    intr = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    depth = np.full((48, 64), 2.0, np.float32)
    depth[:, :8] = 0.0                                     # no depth in the left columns
    c2w = make_pose(so3_exp([0.0, 0.1, 0.0]), [0.3, -0.2, 0.1])

    def world(u, v, z):
        p = np.array([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z])
        return c2w[:3, :3] @ p + c2w[:3, 3]

    pts = [world(32, 24, 2.0), world(20, 10, 2.05),       # on the surface (within 2 cm + 5 %)
           world(32, 24, 1.5), world(40, 30, 2.6),        # in front of it, behind it
           world(4, 24, 2.0), world(200, 24, 2.0), world(32, 24, -2.0)]   # no depth, outside, behind the camera
    n = len(pts)
    g = {"means": np.array(pts, np.float32), "log_scales": np.zeros((n, 3), np.float32),
         "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)), "opacity_logits": np.arange(n, dtype=np.float32),
         "colors": np.zeros((n, 3), np.float32)}
    kept = gaussians_on_surface(g, c2w, intr, depth)
    assert kept["opacity_logits"].tolist() == [0.0, 1.0]
    assert all(kept[k].dtype == np.float32 and len(kept[k]) == 2 for k in kept)
    assert set(kept) == set(g)


def test_carry_over_seeds_new_submaps(tmp_path, device, caplog):
    """submaps.carry_over: every submap after the first starts with Gaussians of the finished one (said in
    the debug log), and the run stays accurate."""
    import logging
    import re
    from lsw.eval.metrics import ate
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM
    caplog.set_level(logging.DEBUG, logger="lsw.slam.system")
    ds = open_dataset(synth.generate_sequence(tmp_path / "scene", size="tiny", seed=0, frames=17))
    cfg = load_config("demo", ["loop.enabled=false", "submaps.trigger=interval", "submaps.interval=8",
                               "mapping.keyframe_selection=every", "mapping.keyframe_every=4",
                               "submaps.carry_over=true"])
    slam = SLAM(cfg, ds.intrinsics, device=device)
    slam.run(ds)
    assert sum(r.new_submap for r in slam.results) == 3
    _, est = slam.trajectory()
    assert ate(est, ds.gt_poses[:len(est)])["rmse"] < 0.02
    carried = [(int(m[1]), int(m[2]), int(m[3])) for m in
               (re.match(r"submap (\d+) starts with (\d+) Gaussians of submap (\d+)", r.getMessage())
                for r in caplog.records) if m]
    assert [(new, old) for new, _, old in carried] == [(1, 0), (2, 1)]
    assert all(n > 100 for _, n, _ in carried), carried


def test_short_slam_run_writes_outputs(tmp_path, device):
    from lsw.cli import main
    scene = synth.generate_sequence(tmp_path / "scene", size="tiny", seed=0)
    out = tmp_path / "run"
    rc = main(["run", str(scene), "--config", "demo", "--device", device, "--out", str(out), "--no-progress",
               "--max-frames", "8", "--set", "tracking.iterations=10", "--set", "mapping.iterations=8",
               "--set", "mapping.new_submap_iterations=15", "--set", "mapping.keyframe_every=4",
               "--set", "run.downscale=1", "--set", "loop.enabled=false"])
    assert rc == 0
    from lsw.io.trajectory import read_tum_trajectory
    ts, c2w = read_tum_trajectory(out / "trajectory.txt")
    assert c2w.shape == (8, 4, 4) and np.all(np.isfinite(c2w))
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 8 and m["keyframes"] >= 2 and m["ate"]["rmse"] < 0.05
    assert m["keyframe_render"]["psnr"] > 15
    plys = sorted((out / "submaps").glob("*.ply"))
    assert plys
    from lsw.io.ply import read_gaussians_ply
    g = read_gaussians_ply(plys[0])
    assert len(g["means"]) > 0 and np.all(np.isfinite(g["means"]))
    assert (out / "trajectory.png").stat().st_size > 1000
    # a non-empty --out is refused
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 1


class _FakeCloser:
    """Stands in for lsw.slam.loop.closer.LoopCloser: corrects submap 0 by a fixed transform."""

    def __init__(self, T):
        self.T, self.seen = T, []

    def on_submap_finished(self, submap):
        self.seen.append((submap.id, submap.finished))
        return {"corrections": {0: self.T}}


def test_loop_closer_hook_applies_corrections(tmp_path, device):
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM
    ds = open_dataset(synth.generate_sequence(tmp_path / "scene", size="tiny", seed=0), max_frames=6)
    cfg = load_config("demo", overrides=["run.downscale=1", "loop.enabled=false", "tracking.iterations=5",
                                         "mapping.iterations=3", "mapping.new_submap_iterations=5",
                                         "mapping.keyframe_every=2", "submaps.trigger=interval",
                                         "submaps.interval=4"])
    slam = SLAM(cfg, ds.intrinsics, device)
    T = make_pose(so3_exp([0.0, 0.1, 0.0]), [0.2, 0.0, 0.0])
    slam.loop_closer = closer = _FakeCloser(T)
    results = slam.run(ds)
    assert [r.submap_id for r in results] == [0, 0, 0, 0, 1, 1]
    assert results[4].new_submap and results[4].loop_report is not None
    assert closer.seen == [(0, True), (1, True)]          # handed over finished (host) submaps
    assert all(s.finished for s in slam.submaps)
    _, c2w = slam.trajectory()
    local = slam._local_c2w
    for i in range(6):   # submap 0 corrected by T; submap 1 inherited T when it started
        np.testing.assert_allclose(c2w[i], T @ local[i], atol=1e-12)
