"""Warp kernels for small CNN inference (LPIPS / AlexNet): direct 2-D convolution + ReLU, max pooling,
and the LPIPS per-layer distance head. Forward only, float32, no SLAM logic.

Layout: feature maps are ``(N, C, H, W)`` float32 ``wp.array4d`` (batch, channel, row, column);
convolution weights ``(O, C, KH, KW)`` (PyTorch's layout, cross-correlation), biases ``(O,)``.
Output sizes follow PyTorch: ``Ho = (H + 2·pad − KH) // stride + 1`` (zero padding), max pooling
without padding and floor rounding.

``conv2d_relu``: one thread per output element ``(n, o, y, x)`` summing ``C·KH·KW`` products; threads
adjacent in x read adjacent input columns and the same weights, so global loads are coalesced or
broadcast. ``lpips_layer_distance``: per pixel of a pair of feature maps (``n = 0`` against ``n = 1``
of a 2-image batch, or ``n`` against ``n + N/2``), the channel-unit-normalised squared difference
weighted by the linear head, ``Σ_c w_c (f0_c/(‖f0‖+eps) − f1_c/(‖f1‖+eps))²`` — the spatial mean is
taken on the host. The NumPy reference for all of this is ``lsw.eval.lpips`` (``backend="numpy"``).
"""
from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _conv2d_relu(x: wp.array4d(dtype=float), w: wp.array4d(dtype=float), b: wp.array(dtype=float),
                 stride: int, pad: int, relu: int, y: wp.array4d(dtype=float)):
    n, o, oy, ox = wp.tid()
    C = x.shape[1]
    H = x.shape[2]
    W = x.shape[3]
    KH = w.shape[2]
    KW = w.shape[3]
    iy0 = oy * stride - pad
    ix0 = ox * stride - pad
    acc = b[o]
    for c in range(C):
        for ky in range(KH):
            iy = iy0 + ky
            if iy >= 0 and iy < H:
                for kx in range(KW):
                    ix = ix0 + kx
                    if ix >= 0 and ix < W:
                        acc += w[o, c, ky, kx] * x[n, c, iy, ix]
    if relu != 0:
        acc = wp.max(acc, 0.0)
    y[n, o, oy, ox] = acc


@wp.kernel
def _maxpool2d(x: wp.array4d(dtype=float), k: int, stride: int, y: wp.array4d(dtype=float)):
    n, c, oy, ox = wp.tid()
    m = float(-3.0e38)
    for ky in range(k):
        for kx in range(k):
            m = wp.max(m, x[n, c, oy * stride + ky, ox * stride + kx])
    y[n, c, oy, ox] = m


@wp.kernel
def _lpips_layer_distance(f: wp.array4d(dtype=float), lin: wp.array(dtype=float), half: int, eps: float,
                          out: wp.array3d(dtype=float)):
    n, py, px = wp.tid()
    C = f.shape[1]
    s0 = float(0.0)
    s1 = float(0.0)
    for c in range(C):
        a = f[n, c, py, px]
        b = f[n + half, c, py, px]
        s0 += a * a
        s1 += b * b
    inv0 = 1.0 / (wp.sqrt(s0) + eps)
    inv1 = 1.0 / (wp.sqrt(s1) + eps)
    d = float(0.0)
    for c in range(C):
        e = f[n, c, py, px] * inv0 - f[n + half, c, py, px] * inv1
        d += lin[c] * e * e
    out[n, py, px] = d


def conv_out_size(size: int, k: int, stride: int, pad: int) -> int:
    """PyTorch's output length of a convolution / pooling along one axis."""
    return (size + 2 * pad - k) // stride + 1


def conv2d_relu(x: wp.array, weight: wp.array, bias: wp.array, stride: int = 1, pad: int = 0,
                relu: bool = True, out: wp.array | None = None) -> wp.array:
    """y = relu(conv2d(x, weight) + bias). x (N, C, H, W), weight (O, C, KH, KW), bias (O,), all float32
    on one device; returns (N, O, Ho, Wo) (``out`` is reused when its shape fits)."""
    N, C, H, W = x.shape
    O, Cw, KH, KW = weight.shape
    if Cw != C:
        raise ValueError(f"conv2d_relu: weight has {Cw} input channels, input has {C}")
    if bias.shape[0] != O:
        raise ValueError(f"conv2d_relu: bias has {bias.shape[0]} entries, weight {O} output channels")
    Ho, Wo = conv_out_size(H, KH, stride, pad), conv_out_size(W, KW, stride, pad)
    if Ho < 1 or Wo < 1:
        raise ValueError(f"conv2d_relu: input {H}x{W} too small for a {KH}x{KW} kernel")
    if out is None or tuple(out.shape) != (N, O, Ho, Wo):
        out = wp.empty((N, O, Ho, Wo), dtype=float, device=x.device)
    wp.launch(_conv2d_relu, dim=(N, O, Ho, Wo), inputs=[x, weight, bias, int(stride), int(pad), int(relu)],
              outputs=[out], device=x.device)
    return out


def maxpool2d(x: wp.array, k: int = 3, stride: int = 2, out: wp.array | None = None) -> wp.array:
    """Max pooling without padding (PyTorch ``MaxPool2d(k, stride)``): (N, C, H, W) -> (N, C, Ho, Wo)."""
    N, C, H, W = x.shape
    Ho, Wo = conv_out_size(H, k, stride, 0), conv_out_size(W, k, stride, 0)
    if Ho < 1 or Wo < 1:
        raise ValueError(f"maxpool2d: input {H}x{W} smaller than the {k}x{k} window")
    if out is None or tuple(out.shape) != (N, C, Ho, Wo):
        out = wp.empty((N, C, Ho, Wo), dtype=float, device=x.device)
    wp.launch(_maxpool2d, dim=(N, C, Ho, Wo), inputs=[x, int(k), int(stride)], outputs=[out], device=x.device)
    return out


def lpips_layer_distance(feats: wp.array, lin_weight: wp.array, eps: float = 1e-10,
                         out: wp.array | None = None) -> wp.array:
    """feats (2M, C, H, W): images 0..M-1 against M..2M-1; lin_weight (C,). Returns the per-pixel weighted
    squared difference of the channel-normalised features, (M, H, W) float32 (mean it for the layer term)."""
    N2, C, H, W = feats.shape
    if N2 % 2:
        raise ValueError(f"lpips_layer_distance: batch {N2} is not a stack of pairs")
    if lin_weight.shape[0] != C:
        raise ValueError(f"lpips_layer_distance: {lin_weight.shape[0]} head weights for {C} channels")
    M = N2 // 2
    if out is None or tuple(out.shape) != (M, H, W):
        out = wp.empty((M, H, W), dtype=float, device=feats.device)
    wp.launch(_lpips_layer_distance, dim=(M, H, W), inputs=[feats, lin_weight, M, float(eps)], outputs=[out],
              device=feats.device)
    return out


def to_device(a: np.ndarray, device) -> wp.array:
    """float32 copy of a NumPy array on a Warp device."""
    return wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=float, device=device)
