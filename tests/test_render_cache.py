"""render() on its cached renderers (lsw.kernels.render_pool) against a fresh Renderer per call: the same
images and gradients, with sizes / Gaussian counts / tile modes changing in turn, outputs of earlier calls
kept by the caller, several renders on one tape, tapes kept or reset, and calls from several threads."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import warp as wp

from lsw.geometry import make_pose, so3_exp
from lsw.kernels import Camera, Gaussians, Renderer, render, render_pool


def scene(seed, n, w, h):
    rng = np.random.default_rng(seed)
    z = rng.uniform(1.5, 4.0, n)
    fx = 0.9 * w
    means = np.c_[(rng.uniform(0, w, n) - w / 2) / fx * z, (rng.uniform(0, h, n) - h / 2) / fx * z, z]
    params = dict(means=means, log_scales=np.log(rng.uniform(0.02, 0.15, (n, 3))), quats=rng.normal(size=(n, 4)),
                  opacity_logits=rng.uniform(-1.5, 2.0, n), colors=rng.uniform(0.0, 1.0, (n, 3)))
    T_cw = make_pose(so3_exp(rng.normal(scale=0.03, size=3)), rng.normal(scale=0.03, size=3))
    return params, Camera(fx, fx, 0.5 * (w - 1), 0.5 * (h - 1), w, h, T_cw)


def images(out):
    return [out.color.numpy().copy(), out.depth.numpy().copy(), out.alpha.numpy().copy()]


def forward_backward(render_fn, params, cam, device, seed=0):
    """Images and parameter gradients of one taped render with fixed random output gradients."""
    n = len(params["means"])
    g = Gaussians.from_numpy(**params, device=device, requires_grad=n > 0)   # (an empty grad array is falsy)
    rng = np.random.default_rng(seed)
    h, w = cam.height, cam.width
    tape = wp.Tape()
    with tape:
        out = render_fn(g, cam)
    if not n:
        return images(out), []
    wp.copy(out.color.grad, wp.array(rng.normal(size=(h, w, 3)).astype(np.float32), dtype=wp.vec3, device=device))
    wp.copy(out.depth.grad, wp.array(rng.normal(size=(h, w)).astype(np.float32), dtype=float, device=device))
    wp.copy(out.alpha.grad, wp.array(rng.normal(size=(h, w)).astype(np.float32), dtype=float, device=device))
    tape.backward()
    return images(out), [a.grad.numpy().copy() for a in g.params()]


def assert_same(a, b, device):
    for x, y in zip(a, b):
        if wp.get_device(device).is_cpu:     # the CPU kernels add in a fixed order: bit for bit
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def fresh(g, cam, tile_major=None):
    return Renderer(g.device, tile_major=tile_major)(g, cam)


CASES = [(0, 300, 40, 32), (1, 1200, 64, 48), (2, 50, 33, 17), (3, 1200, 40, 32), (4, 10, 64, 48), (5, 0, 40, 32)]


def test_changing_sizes_and_counts_match_a_fresh_renderer(device):
    """Sizes and N change from call to call (and come back): images and gradients equal a fresh Renderer's."""
    render_pool.clear()
    for seed, n, w, h in CASES + CASES[:2]:
        params, cam = scene(seed, n, w, h)
        for tile_major in (None, False):
            got = forward_backward(lambda g, c: render(g, c, tile_major=tile_major), params, cam, device, seed)
            want = forward_backward(lambda g, c: fresh(g, c, tile_major), params, cam, device, seed)
            assert_same(got[0], want[0], device)
            if n:
                assert_same(got[1], want[1], device)


def test_held_outputs_are_not_overwritten(device):
    """Outputs kept from earlier calls keep their values through later calls; an untaped call's outputs have no
    .grad, a taped one's have their own."""
    kept = []
    for seed, n, w, h in CASES[:3] + CASES[:3]:
        params, cam = scene(seed, n, w, h)
        out = render(Gaussians.from_numpy(**params, device=device), cam)
        kept.append((out, images(out)))
    for out, values in kept:
        assert_same(images(out), values, device)
    a = render(Gaussians.from_numpy(**scene(7, 200, 40, 32)[0], device=device), scene(7, 200, 40, 32)[1])
    b = render(Gaussians.from_numpy(**scene(8, 200, 40, 32)[0], device=device), scene(8, 200, 40, 32)[1])
    assert a.color.ptr != b.color.ptr and a.color.grad is None and b.alpha.grad is None
    assert not np.array_equal(a.color.numpy(), b.color.numpy())
    params, cam = scene(9, 200, 40, 32)
    g = Gaussians.from_numpy(**params, device=device, requires_grad=True)
    with wp.Tape() as tape:
        taped = [render(g, cam) for _ in range(2)]
    grads = [(o.color.grad.ptr, o.depth.grad.ptr, o.alpha.grad.ptr) for o in taped]
    assert len({p for t in grads for p in t}) == 6 and tape.launches


def test_renders_sharing_a_tape_and_kept_tapes(device):
    """Two renders of one size on one tape, and a tape kept (not yet backpropagated) while another render
    runs: each backward uses its own forward's scratch."""
    params, cam = scene(11, 400, 40, 32)
    params2, _ = scene(12, 400, 40, 32)
    want1 = forward_backward(fresh, params, cam, device)
    want2 = forward_backward(fresh, params2, cam, device)
    g1 = Gaussians.from_numpy(**params, device=device, requires_grad=True)
    g2 = Gaussians.from_numpy(**params2, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        o1 = render(g1, cam)
        o2 = render(g2, cam)
    later = forward_backward(render, params, cam, device)     # another tape in between, on the same size
    assert_same(later[1], want1[1], device)
    rng = np.random.default_rng(0)
    h, w = cam.height, cam.width
    grads = [rng.normal(size=(h, w, 3)), rng.normal(size=(h, w)), rng.normal(size=(h, w))]
    for o in (o1, o2):
        for arr, gr, dt in zip((o.color, o.depth, o.alpha), grads, (wp.vec3, float, float)):
            wp.copy(arr.grad, wp.array(gr.astype(np.float32), dtype=dt, device=device))
    tape.backward()
    assert_same([a.grad.numpy() for a in g1.params()], want1[1], device)
    assert_same([a.grad.numpy() for a in g2.params()], want2[1], device)


@pytest.mark.parametrize("reset", [False, True])
def test_a_training_loop_reuses_one_renderer(device, reset):
    """New tape per iteration, or one tape reset per iteration: one cached renderer serves the whole loop."""
    render_pool.clear()
    params, cam = scene(13, 300, 40, 32)
    g = Gaussians.from_numpy(**params, device=device, requires_grad=True)
    tape = wp.Tape()
    for _ in range(4):
        if reset:
            tape.reset()
        else:
            tape = wp.Tape()
        with tape:
            out = render(g, cam)
        out.alpha.grad.fill_(1.0)
        tape.backward()
    assert render_pool.cached_renderers() == 1


def test_threads_render_concurrently(device):
    """Four threads render different scenes at once; each gets the images of a fresh Renderer."""
    jobs = [scene(20 + k, 500, 48, 40) for k in range(4)]
    want = [images(fresh(Gaussians.from_numpy(**p, device=device), c)) for p, c in jobs]
    got = [None] * len(jobs)
    start = threading.Barrier(len(jobs))

    def work(k):
        p, c = jobs[k]
        g = Gaussians.from_numpy(**p, device=device)
        start.wait()
        got[k] = [images(render(g, c)) for _ in range(3)]

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(len(jobs)):
        for imgs in got[k]:
            assert_same(imgs, want[k], device)


def test_a_second_backward_after_other_renders_uses_its_own_forward(device):
    """tape.backward() run again after other renders of the same size: the same gradients again."""
    params, cam = scene(14, 300, 40, 32)
    g = Gaussians.from_numpy(**params, device=device, requires_grad=True)
    with wp.Tape() as tape:
        out = render(g, cam)
    out.color.grad.fill_(1.0)
    out.alpha.grad.fill_(0.5)
    tape.backward()
    first = [a.grad.numpy().copy() for a in g.params()]
    for seed in (15, 16):
        forward_backward(render, scene(seed, 300, 40, 32)[0], cam, device, seed)
    g.zero_grad()
    tape.backward()
    assert_same([a.grad.numpy() for a in g.params()], first, device)
