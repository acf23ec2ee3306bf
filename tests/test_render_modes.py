"""Renderer modes used on the GPU hot path, checked against the default exact-count renderer on the CPU:
fixed capacity (no host read; what CUDA-graph capture needs), its overflow report, and 32-bit rank keys."""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.geometry import make_pose, so3_exp
from lsw.kernels import Camera, Gaussians, Renderer


def _scene(device, n=400, seed=5):
    rng = np.random.default_rng(seed)
    means = np.c_[rng.uniform(-1.0, 1.0, n), rng.uniform(-0.8, 0.8, n), rng.uniform(1.5, 4.0, n)]
    g = Gaussians.from_numpy(means, np.log(rng.uniform(0.03, 0.15, (n, 3))), rng.normal(size=(n, 4)),
                             rng.uniform(-2.0, 2.5, n), rng.uniform(0.0, 1.0, (n, 3)), device=device,
                             requires_grad=True)
    T_cw = make_pose(so3_exp(np.array([0.02, -0.03, 0.01])), np.array([0.05, -0.02, 0.1]))
    return g, Camera(40.0, 40.0, 23.5, 17.5, 48, 36, T_cw)


def _render_and_grads(renderer, g, cam, seed_grads):
    g.zero_grad()
    tape = wp.Tape()
    with tape:
        out = renderer(g, cam)
    out.color.grad.assign(seed_grads[0])
    out.depth.grad.assign(seed_grads[1])
    out.alpha.grad.assign(seed_grads[2])
    tape.backward()
    images = [out.color.numpy().copy(), out.depth.numpy().copy(), out.alpha.numpy().copy()]
    grads = [a.grad.numpy().copy() for a in g.params()]
    return out, images, grads


def _seed(cam, rng):
    h, w = cam.height, cam.width
    return (rng.normal(size=(h, w, 3)).astype(np.float32), rng.normal(size=(h, w)).astype(np.float32),
            rng.normal(size=(h, w)).astype(np.float32))


def test_capacity_and_rank_keys_match_default(device):
    g, cam = _scene(device)
    seeds = _seed(cam, np.random.default_rng(0))
    ref_out, ref_img, ref_grads = _render_and_grads(Renderer(device), g, cam, seeds)
    count = ref_out.n_intersections
    assert count > 0
    for renderer in (Renderer(device, capacity=int(1.5 * count) + 7), Renderer(device, rank_keys=True),
                     Renderer(device, capacity=count, rank_keys=True)):
        out, img, grads = _render_and_grads(renderer, g, cam, seeds)
        for a, b in zip(img, ref_img):
            np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
        for a, b in zip(grads, ref_grads):
            np.testing.assert_allclose(a, b, atol=1e-5 * max(1.0, np.abs(b).max()), rtol=0)
        if renderer.capacity:
            assert out.n_intersections == -1          # no host read in fixed-capacity mode
            assert renderer.read_status() == count   # the true count, read on demand


def test_capacity_overflow_is_reported(device):
    g, cam = _scene(device)
    count = Renderer(device)(g, cam).n_intersections
    small = Renderer(device, capacity=max(1, count // 4))
    out = small(g, cam)
    assert np.all(np.isfinite(out.color.numpy()))
    assert small.read_status() == count > small.capacity   # dropped intersections are visible to the caller


def test_unstaged_per_pixel_kernels(device):
    """The per-pixel kernels without warp staging (``Renderer(tile_major=False, staged=False)``:
    composite_pixel.composite_kernel / composite_adjoint_kernel, otherwise run by no path) render and
    differentiate like the default renderer, the staged per-pixel kernels and the float64 reference."""
    from lsw.kernels.reference import render_reference_camera
    g, cam = _scene(device)
    seeds = _seed(cam, np.random.default_rng(1))
    _, ref_img, ref_grads = _render_and_grads(Renderer(device), g, cam, seeds)   # default (tile-major on CPU)
    for renderer in (Renderer(device, tile_major=False, staged=False), Renderer(device, tile_major=False)):
        _, img, grads = _render_and_grads(renderer, g, cam, seeds)
        for a, b in zip(img, ref_img):
            np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
        for a, b in zip(grads, ref_grads):
            np.testing.assert_allclose(a, b, atol=1e-5 * max(1.0, np.abs(b).max()), rtol=0)
    for a, b in zip(_render_and_grads(Renderer(device, tile_major=False, staged=False), g, cam, seeds)[1],
                    render_reference_camera(g.numpy(), cam)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=0)


def test_unstaged_per_pixel_adjoint_matches_finite_differences(device):
    """Gradients of L = Σ w·(color, depth, alpha) through the unstaged per-pixel kernels, for every parameter
    group and pose_delta, against central finite differences of the float64 reference (as
    tests/test_render_grad.py does for the default path): relative error ≤ 2e-3 per group."""
    from lsw.kernels.reference import render_reference
    rng = np.random.default_rng(14)
    n, w, h = 8, 40, 32
    P = dict(means=np.c_[rng.uniform(-0.6, 0.6, n), rng.uniform(-0.5, 0.5, n), rng.uniform(2.0, 4.0, n)],
             log_scales=np.log(rng.uniform(0.05, 0.2, (n, 3))), quats=rng.normal(size=(n, 4)),
             opacity_logits=rng.uniform(-1.0, 0.5, n), colors=rng.uniform(0.0, 1.0, (n, 3)))
    T_cw = make_pose(so3_exp(rng.normal(scale=0.05, size=3)), rng.normal(scale=0.05, size=3))
    cam = Camera(35.0, 36.0, 19.5, 15.3, w, h, T_cw)
    bg = (0.2, 0.1, 0.3)
    wc, wd, wa = rng.normal(size=(h, w, 3)), rng.normal(size=(h, w)), rng.normal(size=(h, w))
    g = Gaussians.from_numpy(**P, device=device, requires_grad=True)
    d0 = np.array([0.01, 0.02, -0.02, 0.004, 0.002, -0.003])
    pd = wp.array(d0.astype(np.float32), dtype=float, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = Renderer(device, tile_major=False, staged=False)(g, cam, bg, pose_delta=pd)
    out.color.grad.assign(wc.astype(np.float32))
    out.depth.grad.assign(wd.astype(np.float32))
    out.alpha.grad.assign(wa.astype(np.float32))
    tape.backward()
    host = {k: v.astype(np.float64) for k, v in g.numpy().items()}    # the float32 values the kernels saw
    d0 = pd.numpy().astype(np.float64)

    def L(p, delta):
        C, D, A = render_reference(p["means"], p["log_scales"], p["quats"], p["opacity_logits"], p["colors"],
                                   cam.fx, cam.fy, cam.cx, cam.cy, w, h, T_cw, bg, delta)
        return (wc * C).sum() + (wd * D).sum() + (wa * A).sum()

    eps, errors = 1e-6, {}
    for name, arr in zip(("means", "log_scales", "quats", "opacity_logits", "colors"), g.params()):
        fd = np.zeros(host[name].size)
        for k in range(fd.size):
            hp, hm = dict(host, **{name: host[name].copy()}), dict(host, **{name: host[name].copy()})
            hp[name].reshape(-1)[k] += eps
            hm[name].reshape(-1)[k] -= eps
            fd[k] = (L(hp, d0) - L(hm, d0)) / (2 * eps)
        errors[name] = np.linalg.norm(arr.grad.numpy().reshape(-1) - fd) / np.linalg.norm(fd)
    fd = np.array([(L(host, d0 + eps * e) - L(host, d0 - eps * e)) / (2 * eps) for e in np.eye(6)])
    errors["pose_delta"] = np.linalg.norm(pd.grad.numpy() - fd) / np.linalg.norm(fd)
    assert all(v <= 2e-3 for v in errors.values()), errors


def test_staged_and_unstaged_kernels_share_one_body():
    """composite_pixel.py and composite_staged.py walk the same per-entry bodies (composite.blend_entry /
    adjoint_entry) and the same accumulation (add_warp_grads): on the CPU, where a warp is one lane and a
    staged batch one entry, they give the same bits — images and every gradient, with the deterministic
    mode's fixed-point sums off and on."""
    from lsw.kernels.deterministic import set_deterministic
    g, cam = _scene("cpu", n=600, seed=9)
    seeds = _seed(cam, np.random.default_rng(3))
    try:
        for det in (False, True):
            set_deterministic(det, on_cpu=True)
            _, img_s, grads_s = _render_and_grads(Renderer("cpu", tile_major=False), g, cam, seeds)
            _, img_p, grads_p = _render_and_grads(Renderer("cpu", tile_major=False, staged=False), g, cam, seeds)
            for a, b in zip(img_s + grads_s, img_p + grads_p):
                assert a.tobytes() == b.tobytes(), f"deterministic={det}"
            assert any(np.abs(x).max() > 0 for x in grads_s)
    finally:
        set_deterministic(False)
