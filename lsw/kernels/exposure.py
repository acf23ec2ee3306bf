"""Per-view affine exposure compensation of a rendered image, and two tiny helpers of the
registration loop (an alpha-based pixel weight and an on-device "keep the best iterate").

Exposure model (per colour channel c, 6 parameters in one ``wp.array(dtype=float, shape=6)``)::

    out_c = exp(a_c) * color_c + b_c        params = [a_r, a_g, a_b, b_r, b_g, b_b]

so ``params = 0`` is the identity and the gain ``exp(a_c)`` stays positive. ``apply_exposure`` is
recorded on the active ``wp.Tape`` with a hand-written adjoint (``tape.record_func``): the per-pixel
part of the backward pass is one thread per pixel, and the 6 parameter gradients are reduced by a
fixed number of grid-stride threads that each issue only 6 atomic adds (an automatic adjoint would
issue 6 same-address atomics per pixel, which serialise on a GPU); with ``lsw.kernels.deterministic`` on,
each thread writes its 6 partial sums to its own slot and a second kernel adds them in thread order.
"""
from __future__ import annotations

import warp as wp

from lsw.kernels.deterministic import deterministic, ordered_sum_kernel

# Threads of the parameter-gradient reduction; each sums a strided subset of the pixels.
_REDUCE_THREADS = 1024


@wp.kernel
def _exposure_forward(color: wp.array2d(dtype=wp.vec3), params: wp.array(dtype=float),
                      out: wp.array2d(dtype=wp.vec3)):
    i, j = wp.tid()
    c = color[i, j]
    out[i, j] = wp.vec3(wp.exp(params[0]) * c[0] + params[3],
                        wp.exp(params[1]) * c[1] + params[4],
                        wp.exp(params[2]) * c[2] + params[5])


@wp.kernel
def _exposure_backward_color(params: wp.array(dtype=float), adj_out: wp.array2d(dtype=wp.vec3),
                             adj_color: wp.array2d(dtype=wp.vec3)):
    i, j = wp.tid()
    g = adj_out[i, j]
    adj_color[i, j] = adj_color[i, j] + wp.vec3(wp.exp(params[0]) * g[0], wp.exp(params[1]) * g[1],
                                                wp.exp(params[2]) * g[2])


@wp.kernel
def _exposure_backward_params(color: wp.array2d(dtype=wp.vec3), params: wp.array(dtype=float),
                              adj_out: wp.array2d(dtype=wp.vec3), n_threads: int, ordered: int,
                              partials: wp.array(dtype=float), adj_params: wp.array(dtype=float)):
    t = wp.tid()
    h = color.shape[0]
    w = color.shape[1]
    n = h * w
    sa = wp.vec3(0.0, 0.0, 0.0)
    sb = wp.vec3(0.0, 0.0, 0.0)
    k = t
    while k < n:
        i = k // w
        j = k - i * w
        g = adj_out[i, j]
        c = color[i, j]
        sa = sa + wp.cw_mul(g, c)
        sb = sb + g
        k += n_threads
    if ordered != 0:     # this thread's slot; ordered_sum_kernel adds the slots in thread order
        partials[6 * t + 0] = wp.exp(params[0]) * sa[0]
        partials[6 * t + 1] = wp.exp(params[1]) * sa[1]
        partials[6 * t + 2] = wp.exp(params[2]) * sa[2]
        partials[6 * t + 3] = sb[0]
        partials[6 * t + 4] = sb[1]
        partials[6 * t + 5] = sb[2]
    else:
        wp.atomic_add(adj_params, 0, wp.exp(params[0]) * sa[0])
        wp.atomic_add(adj_params, 1, wp.exp(params[1]) * sa[1])
        wp.atomic_add(adj_params, 2, wp.exp(params[2]) * sa[2])
        wp.atomic_add(adj_params, 3, sb[0])
        wp.atomic_add(adj_params, 4, sb[1])
        wp.atomic_add(adj_params, 5, sb[2])


def _partials(params: wp.array, n_threads: int) -> wp.array:
    """Per-thread slots of the ordered parameter-gradient reduction, kept on ``params`` (capturable once made)."""
    buf = getattr(params, "_lsw_exposure_partials", None)
    if buf is None or buf.shape[0] < 6 * n_threads:
        buf = wp.zeros(6 * n_threads, dtype=float, device=params.device)
        params._lsw_exposure_partials = buf
    return buf


def _check_image(a, name: str):
    if not isinstance(a, wp.array) or a.ndim != 2 or a.dtype != wp.vec3:
        raise ValueError(f"{name}: expected a 2-D wp.array of wp.vec3 (H, W), got "
                         f"{getattr(a, 'dtype', type(a))} with ndim {getattr(a, 'ndim', '?')}")


def apply_exposure(color: wp.array, params: wp.array, out: wp.array | None = None) -> wp.array:
    """out = exp(a) ⊙ color + b per channel; see the module docstring for the layout of ``params``.

    color: (H, W) wp.vec3; params: (6,) float32 on the same device; out: optional (H, W) wp.vec3
    buffer to reuse (allocated with ``requires_grad`` = color's or params' when None).
    Differentiable on the active tape w.r.t. ``color`` and ``params`` (whichever has a .grad).
    Returns ``out``.
    """
    _check_image(color, "apply_exposure color")
    if not isinstance(params, wp.array) or params.dtype != wp.float32 or params.shape != (6,):
        raise ValueError("apply_exposure params: expected a wp.array(dtype=float) of shape (6,)")
    if params.device != color.device:
        raise ValueError(f"apply_exposure: params on {params.device}, color on {color.device}")
    needs_grad = bool(color.requires_grad or params.requires_grad)
    if out is None:
        out = wp.zeros(color.shape, dtype=wp.vec3, device=color.device, requires_grad=needs_grad)
    else:
        _check_image(out, "apply_exposure out")
        if out.shape != color.shape or out.device != color.device:
            raise ValueError(f"apply_exposure out: shape {out.shape} on {out.device}, "
                             f"expected {color.shape} on {color.device}")
    wp.launch(_exposure_forward, dim=color.shape, inputs=[color, params], outputs=[out],
              device=color.device, record_tape=False)

    tape = wp._src.context.runtime.tape
    if tape is not None and needs_grad and out.requires_grad:
        def backward():
            if color.requires_grad:
                wp.launch(_exposure_backward_color, dim=color.shape, inputs=[params, out.grad],
                          outputs=[color.grad], device=color.device)
            if params.requires_grad:
                n_threads = min(_REDUCE_THREADS, color.shape[0] * color.shape[1])
                ordered = int(deterministic(color.device))
                partials = _partials(params, n_threads) if ordered else params.grad
                wp.launch(_exposure_backward_params, dim=n_threads,
                          inputs=[color, params, out.grad, n_threads, ordered, partials], outputs=[params.grad],
                          device=color.device)
                if ordered:
                    wp.launch(ordered_sum_kernel, dim=6, inputs=[partials, n_threads, 6], outputs=[params.grad],
                              device=color.device)

        tape.record_func(backward, [a for a in (color, params, out) if a.requires_grad])
    return out


@wp.kernel
def _alpha_weight(alpha: wp.array2d(dtype=float), depth: wp.array2d(dtype=float), power: float,
                  min_alpha: float, out: wp.array2d(dtype=float)):
    i, j = wp.tid()
    a = wp.clamp(alpha[i, j], 0.0, 1.0)
    w = 0.0
    if depth[i, j] > 0.0 and a > min_alpha:
        w = 1.0
        if power > 0.0:
            w = wp.pow(a, power)
    out[i, j] = w


def alpha_weight(alpha: wp.array, depth: wp.array, out: wp.array, power: float = 3.0,
                 min_alpha: float = 0.0) -> wp.array:
    """Per-pixel loss weight (not differentiated): alpha**power where depth > 0 and alpha > min_alpha,
    else 0 (power 0 gives a 0/1 valid mask). alpha, depth, out: (H, W) float32 on one device."""
    for a, n in ((alpha, "alpha"), (depth, "depth"), (out, "out")):
        if not isinstance(a, wp.array) or a.ndim != 2 or a.dtype != wp.float32:
            raise ValueError(f"alpha_weight {n}: expected a 2-D wp.array of float32")
    if alpha.shape != depth.shape or out.shape != alpha.shape:
        raise ValueError(f"alpha_weight: shapes differ (alpha {alpha.shape}, depth {depth.shape}, "
                         f"out {out.shape})")
    wp.launch(_alpha_weight, dim=alpha.shape, inputs=[alpha, depth, float(power), float(min_alpha)],
              outputs=[out], device=alpha.device, record_tape=False)
    return out


@wp.kernel
def _keep_best(loss: wp.array(dtype=float), a: wp.array(dtype=float), b: wp.array(dtype=float),
               best_loss: wp.array(dtype=float), best_a: wp.array(dtype=float),
               best_b: wp.array(dtype=float)):
    # a single thread: a and b are tiny parameter vectors (pose delta, exposure)
    v = loss[0]
    if v < best_loss[0]:  # False for NaN, so a diverged iterate is never kept
        best_loss[0] = v
        for k in range(a.shape[0]):
            best_a[k] = a[k]
        for k in range(b.shape[0]):
            best_b[k] = b[k]


def keep_best(loss: wp.array, a: wp.array, b: wp.array, best_loss: wp.array, best_a: wp.array,
              best_b: wp.array) -> None:
    """On the device, without a host round trip: if loss[0] < best_loss[0], copy loss, a and b into
    best_loss, best_a and best_b (float32 arrays; a/best_a and b/best_b of equal length)."""
    if a.shape != best_a.shape or b.shape != best_b.shape:
        raise ValueError("keep_best: parameter and best-copy shapes differ")
    wp.launch(_keep_best, dim=1, inputs=[loss, a, b], outputs=[best_loss, best_a, best_b],
              device=loss.device, record_tape=False)
