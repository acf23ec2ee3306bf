"""SSIM loss with a hand-written adjoint on ``wp.Tape`` (separable 11×11 Gaussian window, σ = 1.5).

Same formula as the 3DGS reference ``ssim()``: per channel, zero-padded 'same' convolution
(``F.conv2d(padding=5, groups=3)``) of x, y, x², y², xy with the normalised Gaussian window w,
C1 = 0.01², C2 = 0.03²,

    S = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2)),

with σx² = B(x²) − μx², σxy = B(xy) − μx μy. ``ssim_loss`` adds
``scale · (1/(3HW)) Σ_px m_px Σ_c (1 − S)``, i.e. ``scale · (1 − mean SSIM)`` when ``mask`` is None.

Blur B is separable (horizontal then vertical pass). Zero-padded convolution with a symmetric
kernel is a symmetric operator, so the adjoint uses the same blurs:
``dL/dx = B(g_μx) + 2x·B(g_xx) + y·B(g_xy)``, with g the derivative of the loss w.r.t. the blurred
statistics. The adjoint recomputes the forward statistics (it does not keep them), so scratch
buffers are shared per (device, H, W) and several ``ssim_loss`` calls may be recorded on one tape;
``pred``, ``target`` and ``mask`` must keep their values until ``tape.backward()`` has run.
Gradient flows to ``pred`` only.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.kernels.deterministic import add_scalar, finish_scalar, scalar_sink
from lsw.kernels.losses import (_ROWS, _has_grad, active_tape, check_image, check_out,
                                check_scalar, dummy, wants_grad)

wp.set_module_options({"enable_backward": False})

WINDOW_SIZE = 11
SIGMA = 1.5
C1 = 0.01 ** 2
C2 = 0.03 ** 2
_R = WINDOW_SIZE // 2


def gaussian_window_1d(size: int = WINDOW_SIZE, sigma: float = SIGMA) -> np.ndarray:
    """The normalised 1-D Gaussian of the 3DGS reference (float64, sums to 1)."""
    x = np.arange(size, dtype=np.float64) - size // 2
    g = np.exp(-(x ** 2) / (2.0 * sigma ** 2))
    return g / g.sum()


# ----------------------------------------------------------------------------------------------
# Warp math
# ----------------------------------------------------------------------------------------------
@wp.func
def _hblur(a: wp.array2d(dtype=wp.vec3), win: wp.array(dtype=float), i: int, j: int):
    w = a.shape[1]
    acc = wp.vec3(0.0)
    for k in range(11):
        jj = j + k - 5
        if jj >= 0 and jj < w:
            acc += win[k] * a[i, jj]
    return acc


@wp.func
def _vblur(a: wp.array2d(dtype=wp.vec3), win: wp.array(dtype=float), i: int, j: int):
    h = a.shape[0]
    acc = wp.vec3(0.0)
    for k in range(11):
        ii = i + k - 5
        if ii >= 0 and ii < h:
            acc += win[k] * a[ii, j]
    return acc


@wp.func
def _ssim_c(mx: float, my: float, exx: float, eyy: float, exy: float):
    """SSIM of one channel from blurred statistics."""
    vx = exx - mx * mx
    vy = eyy - my * my
    cxy = exy - mx * my
    a1 = 2.0 * mx * my + 0.0001
    a2 = 2.0 * cxy + 0.0009
    b1 = mx * mx + my * my + 0.0001
    b2 = vx + vy + 0.0009
    return (a1 * a2) / (b1 * b2)


@wp.func
def _ssim_grad_c(mx: float, my: float, exx: float, eyy: float, exy: float):
    """(dS/dμx, dS/dE[x²], dS/dE[xy]) of one channel, the other statistics held fixed."""
    vx = exx - mx * mx
    vy = eyy - my * my
    cxy = exy - mx * my
    a1 = 2.0 * mx * my + 0.0001
    a2 = 2.0 * cxy + 0.0009
    b1 = mx * mx + my * my + 0.0001
    b2 = vx + vy + 0.0009
    d = b1 * b2
    s = (a1 * a2) / d
    d_mx = (2.0 * my * (a2 - a1) - s * 2.0 * mx * (b2 - b1)) / d
    d_exx = -s / b2
    d_exy = 2.0 * a1 / d
    return wp.vec3(d_mx, d_exx, d_exy)


# ----------------------------------------------------------------------------------------------
# Kernels
# ----------------------------------------------------------------------------------------------
@wp.kernel
def _stats_h(x: wp.array2d(dtype=wp.vec3), y: wp.array2d(dtype=wp.vec3), win: wp.array(dtype=float),
             hx: wp.array2d(dtype=wp.vec3), hy: wp.array2d(dtype=wp.vec3),
             hxx: wp.array2d(dtype=wp.vec3), hyy: wp.array2d(dtype=wp.vec3),
             hxy: wp.array2d(dtype=wp.vec3)):
    """Horizontal pass of x, y, x², y², xy."""
    i, j = wp.tid()
    w = x.shape[1]
    ax = wp.vec3(0.0)
    ay = wp.vec3(0.0)
    axx = wp.vec3(0.0)
    ayy = wp.vec3(0.0)
    axy = wp.vec3(0.0)
    for k in range(11):
        jj = j + k - 5
        if jj >= 0 and jj < w:
            wk = win[k]
            a = x[i, jj]
            b = y[i, jj]
            ax += wk * a
            ay += wk * b
            axx += wk * wp.cw_mul(a, a)
            ayy += wk * wp.cw_mul(b, b)
            axy += wk * wp.cw_mul(a, b)
    hx[i, j] = ax
    hy[i, j] = ay
    hxx[i, j] = axx
    hyy[i, j] = ayy
    hxy[i, j] = axy


@wp.kernel
def _ssim_v_sum(hx: wp.array2d(dtype=wp.vec3), hy: wp.array2d(dtype=wp.vec3),
                hxx: wp.array2d(dtype=wp.vec3), hyy: wp.array2d(dtype=wp.vec3),
                hxy: wp.array2d(dtype=wp.vec3), win: wp.array(dtype=float),
                mask: wp.array2d(dtype=float), use_mask: int, factor: float, rows: int,
                det: int, fixed: wp.array(dtype=wp.int64), out: wp.array(dtype=float)):
    """Vertical pass, SSIM map and its masked sum Σ m·Σ_c(1 − S), times factor, into out (a float atomic,
    or with ``det`` the order-independent fixed-point add of lsw.kernels.deterministic)."""
    s, j = wp.tid()
    h = hx.shape[0]
    acc = float(0.0)
    for r in range(rows):
        i = s * rows + r
        if i < h:
            mx = _vblur(hx, win, i, j)
            my = _vblur(hy, win, i, j)
            exx = _vblur(hxx, win, i, j)
            eyy = _vblur(hyy, win, i, j)
            exy = _vblur(hxy, win, i, j)
            m = float(1.0)
            if use_mask != 0:
                m = mask[i, j]
            val = float(0.0)
            for c in range(3):
                val += 1.0 - _ssim_c(mx[c], my[c], exx[c], eyy[c], exy[c])
            acc += m * val
    add_scalar(out, det, fixed, factor * acc)


@wp.kernel
def _ssim_v_grad(hx: wp.array2d(dtype=wp.vec3), hy: wp.array2d(dtype=wp.vec3),
                 hxx: wp.array2d(dtype=wp.vec3), hyy: wp.array2d(dtype=wp.vec3),
                 hxy: wp.array2d(dtype=wp.vec3), win: wp.array(dtype=float),
                 mask: wp.array2d(dtype=float), use_mask: int, factor: float,
                 out_grad: wp.array(dtype=float),
                 g_mx: wp.array2d(dtype=wp.vec3), g_xx: wp.array2d(dtype=wp.vec3),
                 g_xy: wp.array2d(dtype=wp.vec3)):
    """Vertical pass, then dL/d(μx, E[x²], E[xy]) per pixel and channel."""
    i, j = wp.tid()
    mx = _vblur(hx, win, i, j)
    my = _vblur(hy, win, i, j)
    exx = _vblur(hxx, win, i, j)
    eyy = _vblur(hyy, win, i, j)
    exy = _vblur(hxy, win, i, j)
    m = float(1.0)
    if use_mask != 0:
        m = mask[i, j]
    g = -out_grad[0] * factor * m
    a = wp.vec3(0.0)
    b = wp.vec3(0.0)
    c = wp.vec3(0.0)
    for ch in range(3):
        d = _ssim_grad_c(mx[ch], my[ch], exx[ch], eyy[ch], exy[ch])
        a[ch] = g * d[0]
        b[ch] = g * d[1]
        c[ch] = g * d[2]
    g_mx[i, j] = a
    g_xx[i, j] = b
    g_xy[i, j] = c


@wp.kernel
def _blur3_h(a: wp.array2d(dtype=wp.vec3), b: wp.array2d(dtype=wp.vec3),
             c: wp.array2d(dtype=wp.vec3), win: wp.array(dtype=float),
             ha: wp.array2d(dtype=wp.vec3), hb: wp.array2d(dtype=wp.vec3),
             hc: wp.array2d(dtype=wp.vec3)):
    i, j = wp.tid()
    ha[i, j] = _hblur(a, win, i, j)
    hb[i, j] = _hblur(b, win, i, j)
    hc[i, j] = _hblur(c, win, i, j)


@wp.kernel
def _blur3_v_combine(ha: wp.array2d(dtype=wp.vec3), hb: wp.array2d(dtype=wp.vec3),
                     hc: wp.array2d(dtype=wp.vec3), win: wp.array(dtype=float),
                     x: wp.array2d(dtype=wp.vec3), y: wp.array2d(dtype=wp.vec3),
                     x_grad: wp.array2d(dtype=wp.vec3)):
    """x_grad += B(g_μx) + 2x·B(g_xx) + y·B(g_xy)."""
    i, j = wp.tid()
    ga = _vblur(ha, win, i, j)
    gb = _vblur(hb, win, i, j)
    gc = _vblur(hc, win, i, j)
    x_grad[i, j] = x_grad[i, j] + ga + 2.0 * wp.cw_mul(x[i, j], gb) + wp.cw_mul(y[i, j], gc)


# ----------------------------------------------------------------------------------------------
# Buffers and Python API
# ----------------------------------------------------------------------------------------------
class _Scratch:
    """Per (device, H, W) buffers: 5 horizontal-pass maps and 3 gradient maps (vec3)."""

    def __init__(self, device, h: int, w: int):
        self.h5 = [wp.empty((h, w), dtype=wp.vec3, device=device) for _ in range(5)]
        self.g3 = [wp.empty((h, w), dtype=wp.vec3, device=device) for _ in range(3)]
        self.value = wp.zeros(1, dtype=float, device=device)


_SCRATCH: dict = {}
_WINDOWS: dict = {}


def _scratch(device, h: int, w: int) -> _Scratch:
    key = (str(device), h, w)
    if key not in _SCRATCH:
        _SCRATCH[key] = _Scratch(device, h, w)
    return _SCRATCH[key]


def _window(device):
    key = str(device)
    if key not in _WINDOWS:
        _WINDOWS[key] = wp.array(gaussian_window_1d().astype(np.float32), dtype=float, device=device)
    return _WINDOWS[key]


def _check(pred, target, mask):
    check_image(pred, "pred", wp.vec3)
    check_image(target, "target", wp.vec3, pred.shape, pred.device)
    if mask is not None:
        check_image(mask, "mask", wp.float32, pred.shape, pred.device)


def _forward(pred, target, mask, factor: float, out, sc: _Scratch, win):
    dev = pred.device
    h, w = pred.shape
    m_arr = mask if mask is not None else dummy(dev)
    wp.launch(_stats_h, dim=(h, w), inputs=[pred, target, win], outputs=sc.h5, device=dev,
              record_tape=False)
    det, fixed = scalar_sink(out)
    wp.launch(_ssim_v_sum, dim=((h + _ROWS - 1) // _ROWS, w),
              inputs=[*sc.h5, win, m_arr, int(mask is not None), factor, _ROWS, det, fixed], outputs=[out],
              device=dev, record_tape=False)
    finish_scalar(det, fixed, out)


def ssim_loss(pred, target, out, scale: float = 1.0, mask=None):
    """Add ``scale · (1 − mean SSIM(pred, target))`` to ``out`` (mean over H·W·3).

    pred, target: (H, W) ``wp.vec3`` images in [0, 1]; out: float (1,); mask: (H, W) float or
    None — with a mask the term is ``scale · (1/(3HW)) Σ_px mask·Σ_c (1 − S)`` (pixels weighted,
    still divided by 3HW; rescale via ``scale`` for a masked mean). Gradient (on an active tape)
    to ``pred``.
    """
    _check(pred, target, mask)
    check_out(out, pred.device)
    scale = check_scalar(scale, "scale")
    dev = pred.device
    h, w = pred.shape
    sc = _scratch(dev, h, w)
    win = _window(dev)
    factor = scale / (3.0 * h * w)
    _forward(pred, target, mask, factor, out, sc, win)
    if wants_grad(out) and _has_grad(pred):
        m_arr = mask if mask is not None else dummy(dev)
        use_m = int(mask is not None)

        def backward():
            wp.launch(_stats_h, dim=(h, w), inputs=[pred, target, win], outputs=sc.h5, device=dev, record_tape=False)
            wp.launch(_ssim_v_grad, dim=(h, w),
                      inputs=[*sc.h5, win, m_arr, use_m, factor, out.grad], outputs=sc.g3,
                      device=dev, record_tape=False)
            wp.launch(_blur3_h, dim=(h, w), inputs=[*sc.g3, win], outputs=sc.h5[:3], device=dev, record_tape=False)
            wp.launch(_blur3_v_combine, dim=(h, w), inputs=[*sc.h5[:3], win, pred, target],
                      outputs=[pred.grad], device=dev, record_tape=False)
        active_tape().record_func(backward=backward, arrays=[pred, out])


SKIMAGE_BORDER = _R   # ssim_value(border=5): scikit-image's mean (lsw.eval.metrics.ssim), the window inside the image


_MASKS: dict = {}


def _interior_mask(device, h: int, w: int, border: int):
    """(H, W) float mask, 1 on the pixels at least ``border`` from every edge (cached per device and size)."""
    key = (str(device), h, w, border)
    if key not in _MASKS:
        m = np.zeros((h, w), np.float32)
        m[border:h - border, border:w - border] = 1.0
        _MASKS[key] = wp.array(m, dtype=float, device=device)
    return _MASKS[key]


def ssim_value(pred, target, border: int = 0) -> float:
    """Mean SSIM of two (H, W) ``wp.vec3`` images (the formula of ``ssim_loss``); not recorded.

    ``border`` 0: over every pixel (the zero-padded 3DGS ``ssim()``). ``border`` b > 0: over the pixels at
    least b from every edge; with ``SKIMAGE_BORDER`` (5, the window radius) every window lies inside the
    image, so padding plays no part and the value is scikit-image's / ``lsw.eval.metrics.ssim``'s
    (Gaussian σ 1.5, population covariances, mean without a 5-pixel border) to float32 precision."""
    _check(pred, target, None)
    dev = pred.device
    h, w = pred.shape
    border = int(border)
    if border < 0 or h <= 2 * border or w <= 2 * border:
        raise ValueError(f"ssim_value: border {border} leaves no pixel of a {w}x{h} image")
    sc = _scratch(dev, h, w)
    sc.value.zero_()
    if border == 0:
        _forward(pred, target, None, 1.0 / (3.0 * h * w), sc.value, sc, _window(dev))
    else:
        n = (h - 2 * border) * (w - 2 * border)
        _forward(pred, target, _interior_mask(dev, h, w, border), 1.0 / (3.0 * n), sc.value, sc, _window(dev))
    return 1.0 - float(sc.value.numpy()[0])
