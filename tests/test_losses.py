"""Losses, SSIM and the isotropic regulariser: values vs NumPy float64 references, gradients (hand-
written adjoints on wp.Tape) vs central finite differences of those references.

Tolerances: Warp computes in float32, the references in float64. Gradients are compared as
|g_warp − g_fd| ≤ 2e-3 · max|g_fd| + 1e-6 (the FD step 1e-5 on float64 is exact to ~1e-9; the float32
kernels are good to ~1e-5 relative; L1 kinks are kept ≥ 0.02 away from the evaluation points).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from lsw.kernels import (isotropic_reg, l1_depth, l1_rgb, ssim_loss, ssim_value,
                         tracking_loss)

H, W = 24, 32
FD_STEP = 1e-5
GRAD_RTOL = 2e-3


# ----------------------------------------------------------------------------------------------
# NumPy float64 references
# ----------------------------------------------------------------------------------------------
def ref_l1_rgb(pred, target, weight=None):
    w = np.ones(pred.shape[:2]) if weight is None else weight
    return float(np.sum(w * np.abs(pred - target).sum(-1)))


def ref_l1_depth(pred, target, weight=None):
    w = np.ones(pred.shape) if weight is None else weight
    valid = target > 0
    return float(np.sum((w * np.abs(pred - target))[valid]))


def ref_tracking(color, depth, alpha, rgb, depth_obs, mask, lam):
    m = np.ones(depth.shape) if mask is None else mask
    res = lam * np.abs(color - rgb).sum(-1) + (1 - lam) * np.abs(depth - depth_obs)
    val = m * alpha ** 3 * res
    return float(np.sum(val[depth_obs > 0]))


def ref_iso(log_scales):
    s = np.exp(log_scales)
    return float(np.abs(s - s.mean(1, keepdims=True)).sum() / max(len(s), 1))


def _gauss_window_2d():
    x = np.arange(11, dtype=np.float64) - 5
    g = np.exp(-x ** 2 / (2 * 1.5 ** 2))
    g /= g.sum()
    return np.outer(g, g)


_WIN2D = _gauss_window_2d()


def _conv_same_zero(img):
    """F.conv2d(img, window, padding=5, groups=3) for one (H, W, 3) image, float64, direct 2-D."""
    h, w = img.shape[:2]
    p = np.zeros((h + 10, w + 10, 3))
    p[5:5 + h, 5:5 + w] = img
    out = np.zeros((h, w, 3))
    for a in range(11):
        for b in range(11):
            out += _WIN2D[a, b] * p[a:a + h, b:b + w]
    return out


def ref_ssim_map(x, y):
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    mx, my = _conv_same_zero(x), _conv_same_zero(y)
    sxx = _conv_same_zero(x * x) - mx * mx
    syy = _conv_same_zero(y * y) - my * my
    sxy = _conv_same_zero(x * y) - mx * my
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))


def ref_ssim_loss(x, y, mask=None):
    m = np.ones(x.shape[:2]) if mask is None else mask
    return float(np.sum(m[..., None] * (1.0 - ref_ssim_map(x, y))) / x.size)


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _vec3(a, device, grad=False):
    return wp.array(a.astype(np.float32), dtype=wp.vec3, device=device, requires_grad=grad)


def _flt(a, device, grad=False):
    return wp.array(a.astype(np.float32), dtype=float, device=device, requires_grad=grad)


def _out(device):
    return wp.zeros(1, dtype=float, device=device, requires_grad=True)


def _away_from_zero(rng, shape, lo=0.02, hi=0.3):
    """Random offsets with |d| in [lo, hi] (keeps L1 kinks away from FD points)."""
    return rng.uniform(lo, hi, shape) * rng.choice([-1.0, 1.0], shape)


def _fd_grad(f, x, entries):
    """Central differences of scalar f at flat indices `entries` of float64 array x."""
    g = np.zeros(len(entries))
    flat = x.reshape(-1)
    for n, e in enumerate(entries):
        old = flat[e]
        flat[e] = old + FD_STEP
        fp = f(x)
        flat[e] = old - FD_STEP
        fm = f(x)
        flat[e] = old
        g[n] = (fp - fm) / (2 * FD_STEP)
    return g


def _assert_grad(g_warp, g_fd):
    tol = GRAD_RTOL * max(np.max(np.abs(g_fd)), 1e-12) + 1e-6
    err = np.max(np.abs(g_warp - g_fd))
    assert err <= tol, f"gradient error {err:.3g} > {tol:.3g}"


def _value(fn, *args, **kw):
    out = _out(kw.pop("device"))
    fn(*args, out=out, **kw)
    return float(out.numpy()[0])


# ----------------------------------------------------------------------------------------------
# L1 colour / depth
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("use_weight", [False, True])
def test_l1_rgb_value_and_grad(rng, device, use_weight):
    target = rng.random((H, W, 3))
    pred = target + _away_from_zero(rng, (H, W, 3))
    weight = rng.random((H, W)) if use_weight else None
    p = _vec3(pred, device, grad=True)
    t = _vec3(target, device)
    wgt = _flt(weight, device) if use_weight else None
    out = _out(device)
    out.fill_(0.25)  # losses add into out
    tape = wp.Tape()
    with tape:
        l1_rgb(p, t, out, weight=wgt, scale=0.5)
    tape.backward(loss=out)
    pred32, targ32 = pred.astype(np.float32).astype(np.float64), target.astype(np.float32).astype(np.float64)
    ref = 0.25 + 0.5 * ref_l1_rgb(pred32, targ32, weight)
    assert abs(out.numpy()[0] - ref) <= 1e-5 * abs(ref)
    entries = rng.choice(pred.size, 40, replace=False)
    g_fd = _fd_grad(lambda x: 0.5 * ref_l1_rgb(x, targ32, weight), pred32.copy(), entries)
    _assert_grad(p.grad.numpy().reshape(-1)[entries], g_fd)


def test_l1_depth_excludes_invalid_and_grad(rng, device):
    target = rng.uniform(0.5, 3.0, (H, W))
    target[rng.random((H, W)) < 0.3] = 0.0
    pred = np.where(target > 0, target + _away_from_zero(rng, (H, W)), rng.uniform(0.5, 3.0, (H, W)))
    weight = rng.random((H, W))
    p = _flt(pred, device, grad=True)
    tape = wp.Tape()
    out = _out(device)
    with tape:
        l1_depth(p, _flt(target, device), out, weight=_flt(weight, device), scale=2.0)
    tape.backward(loss=out)
    p64 = pred.astype(np.float32).astype(np.float64)
    t64 = target.astype(np.float32).astype(np.float64)
    w64 = weight.astype(np.float32).astype(np.float64)
    ref = 2.0 * ref_l1_depth(p64, t64, w64)
    assert abs(out.numpy()[0] - ref) <= 1e-5 * ref
    g = p.grad.numpy()
    assert np.all(g[target <= 0] == 0.0)
    entries = rng.choice(pred.size, 40, replace=False)
    g_fd = _fd_grad(lambda x: 2.0 * ref_l1_depth(x, t64, w64), p64.copy(), entries)
    _assert_grad(g.reshape(-1)[entries], g_fd)


def test_losses_accumulate_and_no_tape(rng, device):
    a = rng.random((H, W, 3))
    b = rng.random((H, W, 3))
    pa, pb = _vec3(a, device, grad=True), _vec3(b, device)
    out = _out(device)
    l1_rgb(pa, pb, out)            # no tape: value only
    l1_rgb(pa, pb, out, scale=2.0)
    ref = 3.0 * ref_l1_rgb(a.astype(np.float32), b.astype(np.float32))
    assert abs(out.numpy()[0] - ref) <= 1e-5 * ref
    assert np.all(pa.grad.numpy() == 0.0)
    # two records on one tape accumulate into pred.grad
    out2 = _out(device)
    tape = wp.Tape()
    with tape:
        l1_rgb(pa, pb, out2)
        l1_rgb(pa, pb, out2, scale=2.0)
    tape.backward(loss=out2)
    np.testing.assert_allclose(pa.grad.numpy(), 3.0 * np.sign(a - b).astype(np.float32), atol=1e-6)


def test_bad_input_names_argument(device):
    a = wp.zeros((H, W), dtype=wp.vec3, device=device)
    b = wp.zeros((H, W + 1), dtype=wp.vec3, device=device)
    d = wp.zeros((H, W), dtype=float, device=device)
    out = _out(device)
    with pytest.raises(ValueError, match="target"):
        l1_rgb(a, b, out)
    with pytest.raises(ValueError, match="pred"):
        l1_rgb(d, a, out)
    with pytest.raises(ValueError, match="weight"):
        l1_rgb(a, a, out, weight=wp.zeros((H, W + 1), dtype=float, device=device))
    with pytest.raises(ValueError, match="out"):
        l1_depth(d, d, wp.zeros(2, dtype=float, device=device))
    with pytest.raises(ValueError, match="render_out.alpha"):
        tracking_loss(SimpleNamespace(color=a, depth=d, alpha=None), a, d, None, 0.9, out)
    with pytest.raises(ValueError, match="mask"):
        ssim_loss(a, a, out, mask=wp.zeros((H, 2), dtype=float, device=device))
    with pytest.raises(ValueError, match="log_scales"):
        isotropic_reg(wp.zeros(4, dtype=wp.vec4, device=device), out)


# ----------------------------------------------------------------------------------------------
# tracking loss
# ----------------------------------------------------------------------------------------------
def test_tracking_loss_value_and_grads(rng, device):
    lam = 0.9
    rgb = rng.random((H, W, 3))
    depth_obs = rng.uniform(0.5, 3.0, (H, W))
    depth_obs[rng.random((H, W)) < 0.2] = 0.0
    mask = (rng.random((H, W)) > 0.2).astype(np.float64)
    color = rgb + _away_from_zero(rng, (H, W, 3))
    depth = depth_obs + _away_from_zero(rng, (H, W))
    alpha = rng.uniform(0.1, 1.0, (H, W))
    ro = SimpleNamespace(color=_vec3(color, device, True), depth=_flt(depth, device, True),
                         alpha=_flt(alpha, device, True))
    out = _out(device)
    tape = wp.Tape()
    scale = 1.0 / (H * W)
    with tape:
        tracking_loss(ro, _vec3(rgb, device), _flt(depth_obs, device), _flt(mask, device), lam, out,
                      scale=scale)
    tape.backward(loss=out)
    f32 = lambda a: a.astype(np.float32).astype(np.float64)  # noqa: E731
    c64, d64, a64, r64, o64 = f32(color), f32(depth), f32(alpha), f32(rgb), f32(depth_obs)
    ref = scale * ref_tracking(c64, d64, a64, r64, o64, mask, lam)
    assert abs(out.numpy()[0] - ref) <= 1e-5 * ref
    excluded = (depth_obs <= 0) | (mask == 0)
    gc, gd, ga = ro.color.grad.numpy(), ro.depth.grad.numpy(), ro.alpha.grad.numpy()
    assert np.all(gc[excluded] == 0) and np.all(gd[excluded] == 0) and np.all(ga[excluded] == 0)
    assert np.all(ga[~excluded] > 0)  # the α³ term contributes
    entries = rng.choice(H * W, 40, replace=False)
    _assert_grad(ga.reshape(-1)[entries], _fd_grad(
        lambda x: scale * ref_tracking(c64, d64, x, r64, o64, mask, lam), a64.copy(), entries))
    _assert_grad(gd.reshape(-1)[entries], _fd_grad(
        lambda x: scale * ref_tracking(c64, x, a64, r64, o64, mask, lam), d64.copy(), entries))
    entries3 = rng.choice(H * W * 3, 40, replace=False)
    _assert_grad(gc.reshape(-1)[entries3], _fd_grad(
        lambda x: scale * ref_tracking(x, d64, a64, r64, o64, mask, lam), c64.copy(), entries3))


def test_tracking_loss_no_mask_partial_grads(rng, device):
    """inlier_mask None = 1; only arrays with requires_grad receive gradient."""
    rgb = rng.random((H, W, 3))
    depth_obs = rng.uniform(0.5, 3.0, (H, W))
    color, depth = rgb + 0.1, depth_obs - 0.2
    alpha = rng.uniform(0.1, 1.0, (H, W))
    ro = SimpleNamespace(color=_vec3(color, device), depth=_flt(depth, device, True),
                         alpha=_flt(alpha, device))
    out = _out(device)
    tape = wp.Tape()
    with tape:
        tracking_loss(ro, _vec3(rgb, device), _flt(depth_obs, device), None, 0.5, out)
    tape.backward(loss=out)
    a32 = alpha.astype(np.float32).astype(np.float64)
    ref = ref_tracking(color.astype(np.float32), depth.astype(np.float32), a32, rgb.astype(np.float32),
                       depth_obs.astype(np.float32), None, 0.5)
    assert abs(out.numpy()[0] - ref) <= 2e-5 * ref
    np.testing.assert_allclose(ro.depth.grad.numpy(), -0.5 * a32 ** 3, rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# isotropic regulariser
# ----------------------------------------------------------------------------------------------
def test_isotropic_reg_value_and_grad(rng, device):
    k = 50
    ls = np.log(rng.uniform(0.005, 0.05, (k, 3)))
    arr = wp.array(ls.astype(np.float32), dtype=wp.vec3, device=device, requires_grad=True)
    out = _out(device)
    tape = wp.Tape()
    with tape:
        isotropic_reg(arr, out, scale=10.0)
    tape.backward(loss=out)
    ls64 = ls.astype(np.float32).astype(np.float64)
    ref = 10.0 * ref_iso(ls64)
    assert abs(out.numpy()[0] - ref) <= 1e-5 * ref
    entries = np.arange(ls.size)
    g_fd = _fd_grad(lambda x: 10.0 * ref_iso(x), ls64.copy(), entries)
    _assert_grad(arr.grad.numpy().reshape(-1), g_fd)
    # isotropic Gaussians and K = 0 add nothing
    out2 = _out(device)
    isotropic_reg(wp.array(np.full((5, 3), -3.0, np.float32), dtype=wp.vec3, device=device), out2)
    isotropic_reg(wp.zeros(0, dtype=wp.vec3, device=device), out2)
    assert abs(out2.numpy()[0]) < 1e-7


# ----------------------------------------------------------------------------------------------
# SSIM
# ----------------------------------------------------------------------------------------------
def _ssim_pair(rng):
    """A smooth-ish target and a noisy prediction (values roughly in [0, 1])."""
    yy, xx = np.mgrid[0:H, 0:W]
    target = np.stack([0.5 + 0.4 * np.sin(xx / 4.0 + c) * np.cos(yy / 5.0) for c in range(3)], -1)
    target += 0.05 * rng.standard_normal(target.shape)
    pred = target + 0.1 * rng.standard_normal(target.shape)
    return pred, target


def test_ssim_value_with_border_is_scikit_image_ssim(rng, device):
    """border=5: every window inside the image, the mean without a 5-pixel border: the host metric
    (lsw.eval.metrics.ssim, float64 SciPy, scikit-image's definition) to float32 precision."""
    from lsw.eval.metrics import ssim as host_ssim
    from lsw.kernels.ssim import SKIMAGE_BORDER
    pred, target = _ssim_pair(rng)
    pred = np.clip(pred, 0, 1).astype(np.float32)
    target = np.clip(target, 0, 1).astype(np.float32)
    for a, b in [(pred, target), (target, target), (rng.random((11, 11, 3)), rng.random((11, 11, 3))),
                 (rng.random((23, 17, 3)), rng.random((23, 17, 3)))]:
        a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
        dev = ssim_value(_vec3(a, device), _vec3(b, device), border=SKIMAGE_BORDER)
        assert abs(dev - host_ssim(a, b)) <= 2e-5, (a.shape, dev, host_ssim(a, b))
    with pytest.raises(ValueError, match="leaves no pixel"):
        ssim_value(_vec3(pred[:10, :20], device), _vec3(target[:10, :20], device), border=5)


def test_ssim_value_matches_reference(rng, device):
    pred, target = _ssim_pair(rng)
    p32, t32 = pred.astype(np.float32).astype(np.float64), target.astype(np.float32).astype(np.float64)
    ref_mean = float(ref_ssim_map(p32, t32).mean())
    assert abs(ssim_value(_vec3(pred, device), _vec3(target, device)) - ref_mean) <= 2e-5
    assert abs(ssim_value(_vec3(target, device), _vec3(target, device)) - 1.0) <= 1e-5
    # odd size, not a multiple of the strip height, image smaller than the window
    for h, w in [(7, 5), (19, 13)]:
        a, b = rng.random((h, w, 3)), rng.random((h, w, 3))
        ref = float(ref_ssim_map(a.astype(np.float32), b.astype(np.float32)).mean())
        assert abs(ssim_value(_vec3(a, device), _vec3(b, device)) - ref) <= 2e-5
    # loss with a mask, added into out
    mask = (rng.random((H, W)) > 0.3).astype(np.float64)
    out = _out(device)
    out.fill_(1.0)
    ssim_loss(_vec3(pred, device), _vec3(target, device), out, scale=0.3, mask=_flt(mask, device))
    ref = 1.0 + 0.3 * ref_ssim_loss(p32, t32, mask)
    assert abs(out.numpy()[0] - ref) <= 2e-5


@pytest.mark.parametrize("use_mask", [False, True])
def test_ssim_grad_matches_finite_differences(rng, device, use_mask):
    pred, target = _ssim_pair(rng)
    mask = (rng.random((H, W)) > 0.3).astype(np.float64) if use_mask else None
    p = _vec3(pred, device, grad=True)
    out = _out(device)
    tape = wp.Tape()
    with tape:
        ssim_loss(p, _vec3(target, device), out, scale=2.0,
                  mask=_flt(mask, device) if use_mask else None)
    tape.backward(loss=out)
    g = p.grad.numpy().astype(np.float64)
    p64, t64 = pred.astype(np.float32).astype(np.float64), target.astype(np.float32).astype(np.float64)
    f = lambda x: 2.0 * ref_ssim_loss(x, t64, mask)  # noqa: E731
    # single entries: corners/borders and random interior ones
    border = [np.ravel_multi_index((i, j, c), pred.shape)
              for i, j, c in [(0, 0, 0), (0, W - 1, 1), (H - 1, 0, 2), (H - 1, W - 1, 0), (3, 0, 1)]]
    entries = np.concatenate([border, rng.choice(pred.size, 25, replace=False)])
    _assert_grad(g.reshape(-1)[entries], _fd_grad(f, p64.copy(), entries))
    # one directional derivative over all entries
    d = rng.standard_normal(pred.shape)
    eps = 1e-5
    dd_fd = (f(p64 + eps * d) - f(p64 - eps * d)) / (2 * eps)
    assert abs(np.sum(g * d) - dd_fd) <= 2e-3 * abs(dd_fd) + 1e-6


def test_ssim_two_records_on_one_tape(rng, device):
    """Shared scratch buffers: two ssim_loss calls of the same size on one tape both get through."""
    p1, t1 = _ssim_pair(rng)
    p2, t2 = _ssim_pair(rng)
    a, b = _vec3(p1, device, True), _vec3(p2, device, True)
    out = _out(device)
    tape = wp.Tape()
    with tape:
        ssim_loss(a, _vec3(t1, device), out)
        ssim_loss(b, _vec3(t2, device), out)
    tape.backward(loss=out)
    ga, gb = a.grad.numpy().copy(), b.grad.numpy().copy()
    for arr, tgt, g in ((a, t1, ga), (b, t2, gb)):
        arr.grad.zero_()
        o = _out(device)
        tp = wp.Tape()
        with tp:
            ssim_loss(arr, _vec3(tgt, device), o)
        tp.backward(loss=o)
        np.testing.assert_allclose(g, arr.grad.numpy(), rtol=1e-6, atol=1e-9)
