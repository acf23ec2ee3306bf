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
