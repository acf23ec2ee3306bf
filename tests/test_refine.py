"""Global-map refinement (3DGS recipe): densification statistics from the rasterizer's adjoint, clone /
split / prune, opacity reset, initialisation from points, and a short refinement that must raise PSNR."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lsw.eval import densify as dn
from lsw.eval.refine import (RefineConfig, camera_extent, gaussians_from_points, position_lr, refine_map,
                             voxel_downsample)


def _gauss(means, scale=0.01, opacity=0.5, color=(0.5, 0.5, 0.5)):
    means = np.asarray(means, np.float32).reshape(-1, 3)
    n = len(means)
    scale = np.broadcast_to(np.asarray(scale, np.float32).reshape(-1, 1) if np.ndim(scale) else
                            np.float32(scale), (n, 3)).astype(np.float32)
    return {"means": means, "log_scales": np.log(scale).astype(np.float32),
            "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
            "opacity_logits": np.full(n, np.log(opacity / (1 - opacity)), np.float32),
            "colors": np.tile(np.float32(color), (n, 1))}


def test_densify_clones_small_splits_large_prunes_transparent():
    g = _gauss([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]],
               scale=[0.001, 0.5, 0.001, 0.5, 0.001], opacity=0.5)
    g["opacity_logits"][4] = np.log(0.001 / 0.999)          # transparent: pruned
    grads = np.array([1e-3, 1e-3, 1e-5, 1e-5, 1e-5])        # rows 0 (small) and 1 (large) above 2e-4
    out, parent, counts = dn.densify_and_prune(g, grads, extent=10.0, rng=np.random.default_rng(0))
    assert counts == {"cloned": 1, "split": 1, "pruned": 1, "before": 5, "after": 6}
    # survivors keep their rows (and Adam moments); the clone and the 2 split samples are new (-1)
    assert parent.tolist() == [0, 2, 3, -1, -1, -1]
    np.testing.assert_array_equal(out["means"][3], g["means"][0])           # the clone sits on its parent
    split = out["means"][4:]
    assert np.all(np.abs(split - g["means"][1]).max(axis=1) < 3.0)           # samples around the parent
    assert not np.allclose(split[0], split[1])
    np.testing.assert_allclose(np.exp(out["log_scales"][4:]), 0.5 / 1.6, rtol=1e-6)
    # above 0.1 x extent in world space: pruned once prune_big is on
    _, _, c2 = dn.densify_and_prune(g, np.zeros(5), extent=1.0, prune_big=True)
    assert c2["pruned"] == 3 and c2["after"] == 2       # rows 1, 3 (0.5 m > 0.1 m) and 4 (transparent)
    with pytest.raises(ValueError, match="mean_grad"):
        dn.densify_and_prune(g, np.zeros(3), extent=1.0)


def test_split_samples_follow_the_rotation():
    g = _gauss([[0, 0, 0]], scale=0.001)
    g["log_scales"][0] = np.log([1.0, 1e-4, 1e-4])           # long along the local x axis
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    g["quats"][0] = [c, 0, 0, s]                              # 90 degrees about z: local x -> world y
    rng = np.random.default_rng(1)
    out, _, _ = dn.densify_and_prune(g, np.ones(1), extent=1.0, split_n=200, rng=rng)
    spread = out["means"].std(axis=0)
    assert spread[1] > 0.5 and spread[0] < 0.01 and spread[2] < 0.01


def test_reset_opacity_and_prune():
    logits = np.log(np.array([0.5, 0.005, 0.9]) / (1 - np.array([0.5, 0.005, 0.9]))).astype(np.float32)
    r = 1 / (1 + np.exp(-dn.reset_opacity(logits).astype(np.float64)))
    np.testing.assert_allclose(r, [0.01, 0.005, 0.01], rtol=1e-5)
    g = _gauss(np.zeros((3, 3)))
    g["opacity_logits"] = logits
    out, keep = dn.prune(g, 0.01)
    assert keep.tolist() == [0, 2] and len(out["means"]) == 2


def test_view_stats_are_the_ndc_gradient_of_the_projected_mean():
    """One isotropic Gaussian on the optical axis: its projected mean moves by fx/z px per metre of world
    x (the 2D covariance is stationary there), so the accumulated statistic must equal
    |(dL/dmean_x · z/fx · W/2, dL/dmean_y · z/fy · H/2)| with dL/dmean from the tape."""
    from lsw.kernels import Camera, Gaussians, l1_rgb
    w, h, f, z = 64, 48, 60.0, 2.0
    cam = Camera(fx=f, fy=f, cx=31.5, cy=23.5, width=w, height=h, T_cw=np.eye(4))
    g = Gaussians.from_numpy(**_gauss([[0.0, 0.0, z]], scale=0.08, opacity=0.9, color=(1, 1, 1)),
                             requires_grad=True)
    target_g = Gaussians.from_numpy(**_gauss([[0.05, -0.03, z]], scale=0.08, opacity=0.9, color=(1, 1, 1)))
    stats = dn.ViewStats(1, "cpu")
    r = dn.StatsRenderer("cpu", stats)
    target = wp.clone(dn.Renderer("cpu")(target_g, cam).color)
    loss = wp.zeros(1, dtype=float, requires_grad=True)

    def step():
        loss.zero_()
        g.zero_grad()
        tape = wp.Tape()
        with tape:
            out = r(g, cam)
            l1_rgb(out.color, target, loss, scale=1.0 / (3 * w * h))
        tape.backward(loss)
        gm = g.means.grad.numpy()[0]
        return np.hypot(gm[0] * z / f * w / 2, gm[1] * z / f * h / 2)

    want = step()
    assert want > 1e-4
    np.testing.assert_allclose(stats.mean_grad()[0], want, rtol=1e-3)
    assert stats.denom.numpy()[0] == 1 and stats.radii()[0] > 1.0
    # a second view adds up; the mean stays the per-view mean; without stats nothing is accumulated
    assert step() == pytest.approx(want, rel=1e-6)
    assert stats.denom.numpy()[0] == 2
    np.testing.assert_allclose(stats.mean_grad()[0], want, rtol=1e-3)
    r.stats = None
    step()
    assert stats.denom.numpy()[0] == 2


def test_init_extent_and_lr_schedule():
    pts = np.array([[0, 0, 0], [0.001, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    P, C = voxel_downsample(pts, np.ones((5, 3)) * 0.5, 0.02)
    assert len(P) == 4 and np.allclose(P[0], [0.0005, 0, 0])
    g = gaussians_from_points(pts, np.full((5, 3), 0.25), voxel=0.0)
    assert g["means"].shape == (5, 3) and np.allclose(g["quats"][:, 0], 1)
    np.testing.assert_allclose(1 / (1 + np.exp(-g["opacity_logits"])), 0.1, rtol=1e-5)
    d2 = np.mean(np.array([1.0, 1.0, np.hypot(0.999, 1.0)]) ** 2)   # (1,1,0): nearest at 1, 1 and (0.001,0,0)
    np.testing.assert_allclose(np.exp(g["log_scales"][3]), np.sqrt(d2), rtol=1e-5)
    c2w = np.tile(np.eye(4), (3, 1, 1))
    c2w[:, 0, 3] = [0.0, 1.0, 2.0]
    assert camera_extent(c2w) == pytest.approx(1.1)
    assert camera_extent(c2w[:1], min_extent=0.25) == 0.25
    assert position_lr(0, 100, 1e-2, 1e-4) == pytest.approx(1e-2)
    assert position_lr(50, 100, 1e-2, 1e-4) == pytest.approx(1e-3)
    assert position_lr(100, 100, 1e-2, 1e-4) == pytest.approx(1e-4)
    with pytest.raises(ValueError, match="iterations"):
        RefineConfig(iterations=-1).validate()


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from lsw.io import synthetic as synth
    from lsw.io.datasets import open_dataset
    from lsw.io.mesh import read_mesh
    scene = synth.generate_sequence(tmp_path_factory.mktemp("refine") / "scene", size="tiny", seed=0)
    ds = open_dataset(scene)
    views = [(np.asarray(ds[i].rgb, np.float32), np.asarray(ds[i].depth, np.float32), ds[i].c2w_gt)
             for i in range(len(ds))]
    m = read_mesh(scene / "mesh.ply")
    colors = np.asarray(m.visual.vertex_colors)[:, :3] / 255.0
    return ds.intrinsics, views, np.asarray(m.vertices), colors


def _mean_psnr(g, intr, views):
    from lsw.eval.global_map import camera_for_image, to_device
    from lsw.eval.metrics import psnr
    from lsw.kernels.rasterize import render
    d = to_device(g, "cpu")
    return float(np.mean([psnr(np.clip(render(d, camera_for_image(intr, rgb.shape[1], rgb.shape[0], c2w))
                                       .color.numpy(), 0, 1), rgb) for rgb, _, c2w in views]))


def test_refinement_raises_psnr_over_the_initialisation(tiny_scene):
    intr, views, verts, colors = tiny_scene
    g0 = gaussians_from_points(verts, colors, voxel=0.02)
    cfg = RefineConfig(iterations=200, densify_from=40, densify_until=160, densification_interval=40,
                       opacity_reset_interval=1000)
    seen = []
    g, info = refine_map(g0, views, intr, cfg, device="cpu", callback=lambda it, n: seen.append((it, n)))
    before, after = _mean_psnr(g0, intr, views), _mean_psnr(g, intr, views)
    assert after > before + 5.0, (before, after)
    assert [s[0] for s in seen] == list(range(1, 201))
    assert info["densify"] and info["gaussians_final"] == len(g["means"]) > info["gaussians_initial"]
    assert seen[-1][1] == len(g["means"])
    # the opacity reset inside the loop: the last iteration (10) resets, so every opacity ends <= 0.01
    g2, _ = refine_map(g0, views, intr, RefineConfig(iterations=10, opacity_reset_interval=5), device="cpu")
    assert len(g2["means"]) == len(g0["means"])
    assert np.all(1 / (1 + np.exp(-g2["opacity_logits"].astype(np.float64))) <= 0.01 + 1e-6)


def test_refinement_rejects_bad_input(tiny_scene):
    intr, views, verts, colors = tiny_scene
    g0 = gaussians_from_points(verts, colors)
    with pytest.raises(ValueError, match="no training views"):
        refine_map(g0, [], intr, RefineConfig(iterations=2))
    rgb, depth, c2w = views[0]
    with pytest.raises(ValueError, match="do not fit"):
        refine_map(g0, [(rgb, depth[:-1], c2w)], intr, RefineConfig(iterations=2))
    with pytest.raises(KeyboardInterrupt):
        refine_map(g0, views, intr, RefineConfig(iterations=5),
                   callback=lambda it, n: (_ for _ in ()).throw(KeyboardInterrupt) if it == 3 else None)
