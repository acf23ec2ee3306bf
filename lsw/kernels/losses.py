"""Per-pixel losses and the isotropic scale regulariser as Warp kernels, differentiable on ``wp.Tape``.

Every loss **adds** ``scale * value`` into ``out`` (``wp.array(dtype=float, shape=1)``). Values are
sums, not means: pass ``scale = 1 / num_pixels`` for a mean. When a ``wp.Tape`` is active and ``out``
has a gradient buffer, a hand-written adjoint is recorded with ``tape.record_func``; ``tape.backward``
then *accumulates* into ``.grad`` of the prediction-side arrays that have ``requires_grad``
(targets, masks and weights receive no gradient). The forward kernels are launched with
``record_tape=False``; the adjoint reads ``out.grad`` on the device, so nothing is copied to the host.

The inputs must keep their values until ``tape.backward()`` has run (the adjoints re-read them).

Reduction: forward kernels run one thread per (strip of ``_ROWS`` rows, column) and issue one
atomic add per thread, which keeps the atomic traffic on a single address small on CUDA; with
``lsw.kernels.deterministic`` on, that add is an order-independent fixed-point one (same value every run).
The derivative of ``|x|`` at ``x = 0`` is taken as 0 (as PyTorch does).
"""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.kernels.deterministic import add_scalar, finish_scalar, scalar_sink

# All adjoints in this module are hand-written: no auto-adjoint code needs compiling.
wp.set_module_options({"enable_backward": False})

_ROWS = 16  # rows summed per thread in the forward reductions


# ----------------------------------------------------------------------------------------------
# Python helpers shared with ssim.py
# ----------------------------------------------------------------------------------------------
def active_tape():
    """The ``wp.Tape`` currently recording, or None."""
    return wp._src.context.runtime.tape


def check_out(out, device=None, name: str = "out"):
    """``out`` must be a ``wp.array(dtype=float32, shape=(1,))`` (on ``device``, if given)."""
    if not isinstance(out, wp.array) or out.dtype != wp.float32 or tuple(out.shape) != (1,):
        raise ValueError(f"{name}: expected wp.array(dtype=float, shape=1), got "
                         f"{_describe(out)}")
    if device is not None and out.device != device:
        raise ValueError(f"{name}: on device {out.device}, expected {device}")


def check_image(a, name: str, dtype, shape=None, device=None):
    """Check a 2-D Warp image of the given dtype (and shape/device, if given)."""
    if not isinstance(a, wp.array) or a.ndim != 2 or a.dtype != dtype:
        raise ValueError(f"{name}: expected a 2-D wp.array of {wp.types.type_repr(dtype)}, got "
                         f"{_describe(a)}")
    if shape is not None and tuple(a.shape) != tuple(shape):
        raise ValueError(f"{name}: shape {tuple(a.shape)} does not match {tuple(shape)}")
    if device is not None and a.device != device:
        raise ValueError(f"{name}: on device {a.device}, expected {device}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name}: empty image of shape {tuple(a.shape)}")


def check_scalar(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a real number, got {x!r}") from None
    if not np.isfinite(v):
        raise ValueError(f"{name}: must be finite, got {v}")
    return v


def _describe(a) -> str:
    if isinstance(a, wp.array):
        return f"wp.array(dtype={wp.types.type_repr(a.dtype)}, shape={tuple(a.shape)})"
    return type(a).__name__


_DUMMIES: dict = {}


def dummy(device, dtype=wp.float32, ndim: int = 2):
    """A (1,)*ndim stand-in array passed where an optional input is absent (its flag is 0, so it is never read)."""
    key = (str(device), dtype, ndim)
    if key not in _DUMMIES:
        _DUMMIES[key] = wp.zeros((1,) * ndim, dtype=dtype, device=device)
    return _DUMMIES[key]


def wants_grad(out) -> bool:
    """True when a tape is recording and ``out`` can carry a gradient."""
    return active_tape() is not None and out.grad is not None


def _has_grad(a) -> bool:
    return a is not None and a.requires_grad and a.grad is not None


def _strips(h: int) -> int:
    return (h + _ROWS - 1) // _ROWS


# ----------------------------------------------------------------------------------------------
# Warp math
# ----------------------------------------------------------------------------------------------
@wp.func
def _sgn(x: float):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@wp.func
def _abs3(d: wp.vec3):
    return wp.abs(d[0]) + wp.abs(d[1]) + wp.abs(d[2])


@wp.func
def _sgn3(d: wp.vec3):
    return wp.vec3(_sgn(d[0]), _sgn(d[1]), _sgn(d[2]))


@wp.func
def _pix_weight(weight: wp.array2d(dtype=float), use_weight: int, i: int, j: int):
    if use_weight != 0:
        return weight[i, j]
    return 1.0


# ----------------------------------------------------------------------------------------------
# L1 colour
# ----------------------------------------------------------------------------------------------
@wp.kernel
def _l1_rgb_fwd(pred: wp.array2d(dtype=wp.vec3), target: wp.array2d(dtype=wp.vec3),
                weight: wp.array2d(dtype=float), use_weight: int, scale: float, rows: int,
                det: int, fixed: wp.array(dtype=wp.int64), out: wp.array(dtype=float)):
    s, j = wp.tid()
    h = pred.shape[0]
    acc = float(0.0)
    for r in range(rows):
        i = s * rows + r
        if i < h:
            acc += _pix_weight(weight, use_weight, i, j) * _abs3(pred[i, j] - target[i, j])
    add_scalar(out, det, fixed, scale * acc)


@wp.kernel
def _l1_rgb_bwd(pred: wp.array2d(dtype=wp.vec3), target: wp.array2d(dtype=wp.vec3),
                weight: wp.array2d(dtype=float), use_weight: int, scale: float,
                out_grad: wp.array(dtype=float), pred_grad: wp.array2d(dtype=wp.vec3)):
    i, j = wp.tid()
    g = out_grad[0] * scale * _pix_weight(weight, use_weight, i, j)
    pred_grad[i, j] = pred_grad[i, j] + g * _sgn3(pred[i, j] - target[i, j])


def _launch_l1(fwd, bwd, dtype, pred, target, out, weight, scale):
    """Shared wrapper of the L1 losses: checks, the strip-reduced forward, the adjoint on the tape."""
    check_image(pred, "pred", dtype)
    check_image(target, "target", dtype, pred.shape, pred.device)
    check_out(out, pred.device)
    if weight is not None:
        check_image(weight, "weight", wp.float32, pred.shape, pred.device)
    scale = check_scalar(scale, "scale")
    dev = pred.device
    w_arr = weight if weight is not None else dummy(dev)
    use_w = int(weight is not None)
    h, w = pred.shape
    det, fixed = scalar_sink(out)
    wp.launch(fwd, dim=(_strips(h), w), inputs=[pred, target, w_arr, use_w, scale, _ROWS, det, fixed],
              outputs=[out], device=dev, record_tape=False)
    finish_scalar(det, fixed, out)
    if wants_grad(out) and _has_grad(pred):
        def backward():
            wp.launch(bwd, dim=(h, w), inputs=[pred, target, w_arr, use_w, scale, out.grad],
                      outputs=[pred.grad], device=dev, record_tape=False)
        active_tape().record_func(backward=backward, arrays=[pred, out])


def l1_rgb(pred, target, out, weight=None, scale: float = 1.0):
    """Add ``scale · Σ_px weight·Σ_c |pred − target|`` to ``out``.

    pred, target: (H, W) ``wp.vec3`` images; weight: (H, W) float or None (= 1); out: float (1,).
    Gradient (on an active tape) to ``pred``.
    """
    _launch_l1(_l1_rgb_fwd, _l1_rgb_bwd, wp.vec3, pred, target, out, weight, scale)


# ----------------------------------------------------------------------------------------------
# L1 depth (pixels with target > 0)
# ----------------------------------------------------------------------------------------------
@wp.kernel
def _l1_depth_fwd(pred: wp.array2d(dtype=float), target: wp.array2d(dtype=float),
                  weight: wp.array2d(dtype=float), use_weight: int, scale: float, rows: int,
                  det: int, fixed: wp.array(dtype=wp.int64), out: wp.array(dtype=float)):
    s, j = wp.tid()
    h = pred.shape[0]
    acc = float(0.0)
    for r in range(rows):
        i = s * rows + r
        if i < h:
            t = target[i, j]
            if t > 0.0:
                acc += _pix_weight(weight, use_weight, i, j) * wp.abs(pred[i, j] - t)
    add_scalar(out, det, fixed, scale * acc)


@wp.kernel
def _l1_depth_bwd(pred: wp.array2d(dtype=float), target: wp.array2d(dtype=float),
                  weight: wp.array2d(dtype=float), use_weight: int, scale: float,
                  out_grad: wp.array(dtype=float), pred_grad: wp.array2d(dtype=float)):
    i, j = wp.tid()
    t = target[i, j]
    if t > 0.0:
        g = out_grad[0] * scale * _pix_weight(weight, use_weight, i, j)
        pred_grad[i, j] = pred_grad[i, j] + g * _sgn(pred[i, j] - t)


def l1_depth(pred, target, out, weight=None, scale: float = 1.0):
    """Add ``scale · Σ_px weight·|pred − target|`` over pixels with ``target > 0`` to ``out``.

    pred, target: (H, W) float depth in metres; weight: (H, W) float or None; out: float (1,).
    Gradient (on an active tape) to ``pred``.
    """
    _launch_l1(_l1_depth_fwd, _l1_depth_bwd, wp.float32, pred, target, out, weight, scale)


# ----------------------------------------------------------------------------------------------
# Tracking loss (LoopSplat): Σ M_in·α³·(λc·Σ_c|Î−I| + (1−λc)·|D̂−D|), pixels with D > 0
# ----------------------------------------------------------------------------------------------
@wp.kernel
def _track_fwd(color: wp.array2d(dtype=wp.vec3), depth: wp.array2d(dtype=float),
               alpha: wp.array2d(dtype=float), rgb: wp.array2d(dtype=wp.vec3),
               depth_obs: wp.array2d(dtype=float), mask: wp.array2d(dtype=float), use_mask: int,
               lambda_c: float, scale: float, rows: int,
               det: int, fixed: wp.array(dtype=wp.int64), out: wp.array(dtype=float)):
    s, j = wp.tid()
    h = color.shape[0]
    acc = float(0.0)
    for r in range(rows):
        i = s * rows + r
        if i < h:
            d = depth_obs[i, j]
            if d > 0.0:
                a = alpha[i, j]
                res = lambda_c * _abs3(color[i, j] - rgb[i, j]) + (1.0 - lambda_c) * wp.abs(depth[i, j] - d)
                acc += _pix_weight(mask, use_mask, i, j) * a * a * a * res
    add_scalar(out, det, fixed, scale * acc)


@wp.kernel
def _track_bwd(color: wp.array2d(dtype=wp.vec3), depth: wp.array2d(dtype=float),
               alpha: wp.array2d(dtype=float), rgb: wp.array2d(dtype=wp.vec3),
               depth_obs: wp.array2d(dtype=float), mask: wp.array2d(dtype=float), use_mask: int,
               lambda_c: float, scale: float, out_grad: wp.array(dtype=float),
               do_color: int, do_depth: int, do_alpha: int,
               color_grad: wp.array2d(dtype=wp.vec3), depth_grad: wp.array2d(dtype=float),
               alpha_grad: wp.array2d(dtype=float)):
    i, j = wp.tid()
    d = depth_obs[i, j]
    if d <= 0.0:
        return
    g = out_grad[0] * scale * _pix_weight(mask, use_mask, i, j)
    a = alpha[i, j]
    dc = color[i, j] - rgb[i, j]
    dd = depth[i, j] - d
    a3 = a * a * a
    if do_color != 0:
        color_grad[i, j] = color_grad[i, j] + (g * a3 * lambda_c) * _sgn3(dc)
    if do_depth != 0:
        depth_grad[i, j] = depth_grad[i, j] + g * a3 * (1.0 - lambda_c) * _sgn(dd)
    if do_alpha != 0:
        res = lambda_c * _abs3(dc) + (1.0 - lambda_c) * wp.abs(dd)
        alpha_grad[i, j] = alpha_grad[i, j] + g * 3.0 * a * a * res


def tracking_loss(render_out, rgb, depth, inlier_mask, lambda_c: float, out, scale: float = 1.0):
    """Add ``scale · Σ_px M_in·α³·(λc·Σ_c|Î−I| + (1−λc)·|D̂−D|)`` over pixels with ``D > 0`` to ``out``.

    render_out: any object with ``.color`` (H, W) vec3, ``.depth`` (H, W) float (Σ T α z, not
    normalised) and ``.alpha`` (H, W) float; rgb: observed (H, W) vec3; depth: observed (H, W)
    float metres (0 = invalid); inlier_mask: (H, W) float (0/1) or None; lambda_c in [0, 1].
    Gradient (on an active tape) to ``render_out.color``, ``.depth`` and ``.alpha`` (those with
    ``requires_grad``), including the α³ term.
    """
    color = getattr(render_out, "color", None)
    rdepth = getattr(render_out, "depth", None)
    alpha = getattr(render_out, "alpha", None)
    check_image(color, "render_out.color", wp.vec3)
    shp, dev = color.shape, color.device
    check_image(rdepth, "render_out.depth", wp.float32, shp, dev)
    check_image(alpha, "render_out.alpha", wp.float32, shp, dev)
    check_image(rgb, "rgb", wp.vec3, shp, dev)
    check_image(depth, "depth", wp.float32, shp, dev)
    if inlier_mask is not None:
        check_image(inlier_mask, "inlier_mask", wp.float32, shp, dev)
    check_out(out, dev)
    lambda_c = check_scalar(lambda_c, "lambda_c")
    scale = check_scalar(scale, "scale")
    m_arr = inlier_mask if inlier_mask is not None else dummy(dev)
    use_m = int(inlier_mask is not None)
    h, w = shp
    det, fixed = scalar_sink(out)
    wp.launch(_track_fwd, dim=(_strips(h), w),
              inputs=[color, rdepth, alpha, rgb, depth, m_arr, use_m, lambda_c, scale, _ROWS, det, fixed],
              outputs=[out], device=dev, record_tape=False)
    finish_scalar(det, fixed, out)
    targets = [a for a in (color, rdepth, alpha) if _has_grad(a)]
    if wants_grad(out) and targets:
        def backward():
            flags = [int(_has_grad(a)) for a in (color, rdepth, alpha)]
            grads = [color.grad if flags[0] else dummy(dev, wp.vec3),
                     rdepth.grad if flags[1] else dummy(dev),
                     alpha.grad if flags[2] else dummy(dev)]
            wp.launch(_track_bwd, dim=(h, w),
                      inputs=[color, rdepth, alpha, rgb, depth, m_arr, use_m, lambda_c, scale,
                              out.grad, *flags],
                      outputs=grads, device=dev, record_tape=False)
        active_tape().record_func(backward=backward, arrays=[*targets, out])


# ----------------------------------------------------------------------------------------------
# Isotropic regulariser (MonoGS / LoopSplat): (1/K) Σ_k Σ_axes |s_k − mean(s_k)|, s = exp(log s)
# ----------------------------------------------------------------------------------------------
@wp.kernel
def _iso_fwd(log_scales: wp.array(dtype=wp.vec3), factor: float, chunk: int,
             det: int, fixed: wp.array(dtype=wp.int64), out: wp.array(dtype=float)):
    t = wp.tid()
    n = log_scales.shape[0]
    acc = float(0.0)
    for r in range(chunk):
        k = t * chunk + r
        if k < n:
            l = log_scales[k]
            s = wp.vec3(wp.exp(l[0]), wp.exp(l[1]), wp.exp(l[2]))
            m = (s[0] + s[1] + s[2]) / 3.0
            acc += wp.abs(s[0] - m) + wp.abs(s[1] - m) + wp.abs(s[2] - m)
    add_scalar(out, det, fixed, factor * acc)


@wp.kernel
def _iso_bwd(log_scales: wp.array(dtype=wp.vec3), factor: float, out_grad: wp.array(dtype=float),
             grad: wp.array(dtype=wp.vec3)):
    k = wp.tid()
    l = log_scales[k]
    s = wp.vec3(wp.exp(l[0]), wp.exp(l[1]), wp.exp(l[2]))
    m = (s[0] + s[1] + s[2]) / 3.0
    sg = _sgn3(s - wp.vec3(m, m, m))
    mean_sg = (sg[0] + sg[1] + sg[2]) / 3.0
    g = out_grad[0] * factor
    # dL/ds_b = sgn(s_b − m) − mean_a sgn(s_a − m);  dL/dlog s_b = dL/ds_b · s_b
    grad[k] = grad[k] + g * wp.vec3((sg[0] - mean_sg) * s[0], (sg[1] - mean_sg) * s[1],
                                    (sg[2] - mean_sg) * s[2])


_ISO_CHUNK = 64


def isotropic_reg(log_scales, out, scale: float = 1.0):
    """Add ``scale · (1/K) Σ_k Σ_axes |s_k − mean(s_k)|`` with ``s = exp(log_scales)`` to ``out``.

    log_scales: (K,) ``wp.vec3`` (log metres); K = 0 adds nothing. Gradient to ``log_scales``.
    """
    if not isinstance(log_scales, wp.array) or log_scales.ndim != 1 or log_scales.dtype != wp.vec3:
        raise ValueError(f"log_scales: expected a 1-D wp.array of vec3, got {_describe(log_scales)}")
    check_out(out, log_scales.device)
    scale = check_scalar(scale, "scale")
    k = log_scales.shape[0]
    if k == 0:
        return
    dev = log_scales.device
    factor = scale / k
    det, fixed = scalar_sink(out)
    wp.launch(_iso_fwd, dim=(k + _ISO_CHUNK - 1) // _ISO_CHUNK,
              inputs=[log_scales, factor, _ISO_CHUNK, det, fixed], outputs=[out], device=dev,
              record_tape=False)
    finish_scalar(det, fixed, out)
    if wants_grad(out) and _has_grad(log_scales):
        def backward():
            wp.launch(_iso_bwd, dim=k, inputs=[log_scales, factor, out.grad],
                      outputs=[log_scales.grad], device=dev, record_tape=False)
        active_tape().record_func(backward=backward, arrays=[log_scales, out])
