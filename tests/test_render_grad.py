"""Adjoint of the rasterizer vs central finite differences of the float64 reference.

L = Σ wc·color + wd·depth + wa·alpha with random weights, written as a Warp kernel on the tape (as a user
would); gradients w.r.t. every parameter group and pose_delta (at 0 and at a nonzero value).
Tolerance: relative error ‖g − g_fd‖ / ‖g_fd‖ ≤ 2e-3 per group (measured ~1e-6; float32 kernels vs float64
FD with h = 1e-6). Scenes are well conditioned: moderate opacities, few overlaps, no pixel at a box edge.
"""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lsw.geometry import make_pose, so3_exp
from lsw.kernels import Camera, Gaussians, render
from lsw.kernels.reference import render_reference

REL_TOL = 2e-3
H_FD = 1e-6
NAMES = ("means", "log_scales", "quats", "opacity_logits", "colors")


@wp.kernel
def linear_loss_kernel(color: wp.array2d(dtype=wp.vec3), depth: wp.array2d(dtype=float),
                       alpha: wp.array2d(dtype=float), wc: wp.array2d(dtype=wp.vec3), wd: wp.array2d(dtype=float),
                       wa: wp.array2d(dtype=float), loss: wp.array(dtype=float)):
    v, u = wp.tid()
    wp.atomic_add(loss, 0, wp.dot(wc[v, u], color[v, u]) + wd[v, u] * depth[v, u] + wa[v, u] * alpha[v, u])


def make_scene(seed, n=8):
    rng = np.random.default_rng(seed)
    params = dict(means=np.c_[rng.uniform(-0.6, 0.6, n), rng.uniform(-0.5, 0.5, n), rng.uniform(2.0, 4.0, n)],
                  log_scales=np.log(rng.uniform(0.05, 0.2, (n, 3))), quats=rng.normal(size=(n, 4)),
                  opacity_logits=rng.uniform(-1.0, 0.5, n), colors=rng.uniform(0.0, 1.0, (n, 3)))
    # one Gaussian whose mean lies beyond the 1.3×FOV clamp but whose footprint reaches into the image
    params["means"][0] = [2.4, 0.1, 3.0]
    params["log_scales"][0] = np.log([0.45, 0.4, 0.5])
    T_cw = make_pose(so3_exp(rng.normal(scale=0.05, size=3)), rng.normal(scale=0.05, size=3))
    return params, T_cw, rng


def run_case(params, T_cw, rng, delta0, device, tile_major, w=40, h=32):
    fx, fy, cx, cy = 35.0, 36.0, 19.5, 15.3
    bg = (0.2, 0.1, 0.3)
    wc, wd, wa = rng.normal(size=(h, w, 3)), rng.normal(size=(h, w)), rng.normal(size=(h, w))
    g = Gaussians.from_numpy(**params, device=device, requires_grad=True)
    host = g.numpy()                                   # the float32 values the kernels see
    pd = wp.array(np.asarray(delta0, np.float32), dtype=float, device=device, requires_grad=True)
    cam = Camera(fx, fy, cx, cy, w, h, T_cw)
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = render(g, cam, bg, pose_delta=pd, tile_major=tile_major)
        wp.launch(linear_loss_kernel, dim=(h, w), device=device,
                  inputs=[out.color, out.depth, out.alpha,
                          wp.array(wc.astype(np.float32), dtype=wp.vec3, device=device),
                          wp.array(wd.astype(np.float32), dtype=float, device=device),
                          wp.array(wa.astype(np.float32), dtype=float, device=device), loss])
    tape.backward(loss)

    P = {k: v.astype(np.float64) for k, v in host.items()}
    d0 = np.asarray(pd.numpy(), np.float64)

    def L(P, delta):
        C, D, A = render_reference(P["means"], P["log_scales"], P["quats"], P["opacity_logits"], P["colors"],
                                   fx, fy, cx, cy, w, h, T_cw, bg, delta)
        return (wc * C).sum() + (wd * D).sum() + (wa * A).sum()

    assert abs(L(P, d0) - loss.numpy()[0]) < 1e-3 * max(1.0, abs(loss.numpy()[0]))
    errors = {}
    for name, arr in zip(NAMES, g.params()):
        fd = np.zeros(P[name].size)
        for k in range(P[name].size):
            Pp = dict(P, **{name: P[name].copy()})
            Pm = dict(P, **{name: P[name].copy()})
            Pp[name].reshape(-1)[k] += H_FD
            Pm[name].reshape(-1)[k] -= H_FD
            fd[k] = (L(Pp, d0) - L(Pm, d0)) / (2 * H_FD)
        errors[name] = np.linalg.norm(arr.grad.numpy().reshape(-1) - fd) / np.linalg.norm(fd)
    fd = np.zeros(6)
    for k in range(6):
        dp, dm = d0.copy(), d0.copy()
        dp[k] += H_FD
        dm[k] -= H_FD
        fd[k] = (L(P, dp) - L(P, dm)) / (2 * H_FD)
    errors["pose_delta"] = np.linalg.norm(pd.grad.numpy() - fd) / np.linalg.norm(fd)
    return errors, (g, pd, tape)


@pytest.mark.parametrize("seed,delta0,tile_major", [
    (11, np.zeros(6), True),
    (12, [0.02, -0.01, 0.03, 0.05, -0.04, 0.03], True),
    (13, [0.01, 0.02, -0.02, 0.004, 0.002, -0.003], False),   # small rotation: Taylor branch of se3_exp
    (14, np.zeros(6), False),
])
def test_gradients_match_finite_differences(device, seed, delta0, tile_major):
    params, T_cw, rng = make_scene(seed)
    errors, _ = run_case(params, T_cw, rng, delta0, device, tile_major)
    bad = {k: v for k, v in errors.items() if not v <= REL_TOL}
    assert not bad, f"relative gradient errors above {REL_TOL}: {bad} (all: {errors})"


def test_gradients_accumulate_and_tape_zero(device):
    """Gradients are added (+=) into existing .grad arrays; tape.zero() clears them."""
    params, T_cw, rng = make_scene(21)
    _, (g, pd, tape) = run_case(params, T_cw, rng, np.zeros(6), device, None)
    first = g.means.grad.numpy().copy()
    first_pose = pd.grad.numpy().copy()
    assert np.abs(first).max() > 0 and np.abs(first_pose).max() > 0
    loss = next(a for a in tape.gradients if a.shape == (1,))
    tape.zero()
    assert not g.means.grad.numpy().any() and not pd.grad.numpy().any()
    g.means.grad.fill_(1.0)
    pd.grad.fill_(2.0)
    tape.backward(loss)
    np.testing.assert_allclose(g.means.grad.numpy(), first + 1.0, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pd.grad.numpy(), first_pose + 2.0, rtol=1e-5, atol=1e-4)


def test_two_renders_on_one_tape(device):
    """Two functional renders on one tape: the gradient is the sum of both."""
    params, T_cw, _ = make_scene(22)
    g = Gaussians.from_numpy(**params, device=device, requires_grad=True)
    cams = [Camera(35, 35, 19.5, 15.5, 40, 32, T_cw), Camera(30, 30, 14.5, 11.5, 30, 24, np.eye(4))]
    grads = []
    for which in ([0], [1], [0, 1]):
        g.zero_grad()
        tape = wp.Tape()
        with tape:
            outs = [render(g, cams[i]) for i in which]
        for o in outs:
            o.color.grad.fill_(1.0)
            o.alpha.grad.fill_(0.5)
        tape.backward()
        grads.append(g.log_scales.grad.numpy().copy())
    np.testing.assert_allclose(grads[2], grads[0] + grads[1], rtol=1e-5, atol=1e-5)
