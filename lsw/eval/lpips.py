"""LPIPS (Zhang et al., CVPR 2018), AlexNet backbone with the v0.1 linear heads — the variant that
3DGS SLAM papers (LoopSplat, Gaussian-SLAM, SplaTAM, MonoGS) report — without torch and without any
download at run time.

Computation, identical to the reference ``lpips`` package's ``LPIPS(net='alex', version='0.1')``
called with ``normalize=True``:

1. images (H, W, 3) float in [0, 1] (used as given, not clipped) are mapped to [−1, 1] (``2x − 1``),
   then ScalingLayer: ``(x − shift) / scale`` with shift (−0.030, −0.088, −0.188), scale
   (0.458, 0.448, 0.450) per RGB channel;
2. torchvision AlexNet ``features``: conv 11×11/4 pad 2 (64) → ReLU ①, maxpool 3/2, conv 5×5 pad 2 (192)
   → ReLU ②, maxpool 3/2, conv 3×3 pad 1 (384) → ReLU ③, conv 3×3 (256) → ReLU ④, conv 3×3 (256) → ReLU ⑤;
3. for each of the five ReLU outputs: unit-normalise over channels (``f / (‖f‖₂ + 1e-10)``), square
   the difference of the two images' features, 1×1 linear head (non-negative weights, no bias;
   dropout is off at evaluation), mean over the spatial positions;
4. the distance is the sum of the five layer terms (0 for equal images, larger = more different).

Images must be at least 31×31 pixels (the smallest size AlexNet's pooling accepts) and of equal shape.

Weights: ``lsw/eval/data/lpips_alex_v0.1.npz`` (plain float32 arrays, read with
``np.load(allow_pickle=False)``; provenance and licence in ``data/LPIPS_WEIGHTS.md``).

Back ends: ``"numpy"`` (im2col + BLAS matmul, the reference; fastest on the CPU) and ``"warp"``
(``lsw.kernels.conv2d``: direct convolution kernels, for CUDA). ``backend=None`` picks NumPy on the CPU
and Warp on a CUDA device.

API: ``lpips(img0, img1, device=...) -> float``; ``lpips_batch(imgs0, imgs1, device=...) -> (N,)``
for stacks (N, H, W, 3) or sequences of images; ``LPIPS(device)`` holds the weights (on the device)
for repeated calls (``lpips`` / ``lpips_batch`` keep one per device and back end).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

WEIGHTS_PATH = Path(__file__).resolve().parent / "data" / "lpips_alex_v0.1.npz"
SHIFT = np.array([-0.030, -0.088, -0.188], dtype=np.float32)
SCALE = np.array([0.458, 0.448, 0.450], dtype=np.float32)
EPS = 1e-10
MIN_SIZE = 31
# (kernel, stride, pad, max-pool 3/2 before the convolution) of the five AlexNet convolutions
ALEX_LAYERS = ((11, 4, 2, False), (5, 1, 2, True), (3, 1, 1, True), (3, 1, 1, False), (3, 1, 1, False))
ALEX_SHAPES = ((64, 3, 11, 11), (192, 64, 5, 5), (384, 192, 3, 3), (256, 384, 3, 3), (256, 256, 3, 3))

_WEIGHTS: dict | None = None
_MODELS: dict = {}


def load_weights(path=None) -> dict:
    """Read and check the AlexNet + v0.1 head weights: {'conv{i}_weight' (O,C,KH,KW), 'conv{i}_bias' (O,),
    'lin{i}_weight' (O,)} float32, i = 0..4. No pickle is ever loaded. Cached for the default path."""
    global _WEIGHTS
    if path is None and _WEIGHTS is not None:
        return _WEIGHTS
    p = Path(path) if path is not None else WEIGHTS_PATH
    if not p.is_file():
        raise FileNotFoundError(f"{p}: LPIPS weight file not found (reinstall lsw)")
    try:
        with np.load(p, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except Exception as e:  # zip / format errors
        raise ValueError(f"{p}: cannot read LPIPS weights ({e})") from None
    out = {}
    for i, shape in enumerate(ALEX_SHAPES):
        for key, want in ((f"conv{i}_weight", shape), (f"conv{i}_bias", shape[:1]), (f"lin{i}_weight", shape[:1])):
            a = raw.get(key)
            if a is None:
                raise ValueError(f"{p}: LPIPS weights lack array {key!r}")
            if a.shape != want or a.dtype != np.float32 or not np.all(np.isfinite(a)):
                raise ValueError(f"{p}: {key} must be finite float32 of shape {want}, got {a.dtype} {a.shape}")
            out[key] = a
    if path is None:
        _WEIGHTS = out
    return out


def _check_pair(img0, img1, what="lpips"):
    a = np.asarray(img0)
    b = np.asarray(img1)
    for name, x in (("img0", a), ("img1", b)):
        if x.ndim != 3 or x.shape[2] != 3:
            raise ValueError(f"{what}: {name} must be (H, W, 3), got shape {x.shape}")
        if not np.issubdtype(x.dtype, np.floating):
            raise ValueError(f"{what}: {name} must be float in [0, 1], got dtype {x.dtype}")
        if min(x.shape[:2]) < MIN_SIZE:
            raise ValueError(f"{what}: {name} is {x.shape[0]}x{x.shape[1]}; LPIPS/AlexNet needs at least "
                             f"{MIN_SIZE}x{MIN_SIZE} pixels")
    if a.shape != b.shape:
        raise ValueError(f"{what}: image shapes differ, {a.shape} vs {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError(f"{what}: images contain non-finite values")
    return a, b


def preprocess(img) -> np.ndarray:
    """(H, W, 3) image in [0, 1] -> (3, H, W) float32 network input: ``(2x − 1 − shift) / scale``."""
    x = np.asarray(img, dtype=np.float32) * np.float32(2.0) - np.float32(1.0)
    x = (x - SHIFT) / SCALE
    return np.ascontiguousarray(x.transpose(2, 0, 1))


# ---- NumPy reference ---------------------------------------------------------------------------------
def _conv_relu_np(x, w, b, stride, pad):
    """x (C, H, W), w (O, C, k, k), b (O,) -> relu(conv) (O, Ho, Wo), im2col + matmul, float32."""
    from numpy.lib.stride_tricks import sliding_window_view

    O, C, k, _ = w.shape
    xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad))) if pad else x
    win = sliding_window_view(xp, (k, k), axis=(1, 2))[:, ::stride, ::stride]   # (C, Ho, Wo, k, k)
    Ho, Wo = win.shape[1], win.shape[2]
    cols = np.ascontiguousarray(win.transpose(1, 2, 0, 3, 4)).reshape(Ho * Wo, C * k * k)
    y = cols @ w.reshape(O, -1).T
    y += b
    np.maximum(y, 0.0, out=y)
    return np.ascontiguousarray(y.T).reshape(O, Ho, Wo)


def _maxpool_np(x, k=3, stride=2):
    from numpy.lib.stride_tricks import sliding_window_view

    return sliding_window_view(x, (k, k), axis=(1, 2))[:, ::stride, ::stride].max(axis=(3, 4))


def alexnet_features_numpy(x: np.ndarray, weights: dict) -> list:
    """x (3, H, W) preprocessed input -> the five ReLU outputs [(64,·,·), (192,·,·), (384,·,·), (256,·,·),
    (256,·,·)] float32 (NumPy reference)."""
    feats = []
    for i, (k, stride, pad, pool) in enumerate(ALEX_LAYERS):
        if pool:
            x = _maxpool_np(x)
        x = _conv_relu_np(x, weights[f"conv{i}_weight"], weights[f"conv{i}_bias"], stride, pad)
        feats.append(x)
    return feats


def layer_distance_numpy(f0: np.ndarray, f1: np.ndarray, lin: np.ndarray) -> float:
    """One layer term: spatial mean of Σ_c lin_c (f0/(‖f0‖+eps) − f1/(‖f1‖+eps))², f (C, H, W)."""
    n0 = np.sqrt(np.sum(f0 * f0, axis=0, keepdims=True))
    n1 = np.sqrt(np.sum(f1 * f1, axis=0, keepdims=True))
    e = f0 / (n0 + np.float32(EPS)) - f1 / (n1 + np.float32(EPS))
    return float(np.tensordot(lin, e * e, axes=(0, 0)).mean())


class LPIPS:
    """LPIPS-Alex v0.1 evaluator holding the weights; ``device`` a Warp device name ("cpu", "cuda:0"),
    ``backend`` "numpy" | "warp" | None (NumPy on the CPU, Warp on CUDA), ``batch_size`` pairs per Warp
    launch sequence. ``model(img0, img1) -> float``; ``model.batch(imgs0, imgs1) -> (N,) float64``."""

    def __init__(self, device="cpu", backend: str | None = None, batch_size: int = 8, weights_path=None):
        import warp as wp

        self.device = wp.get_device(device)
        if backend is None:
            backend = "warp" if self.device.is_cuda else "numpy"
        if backend not in ("numpy", "warp"):
            raise ValueError(f"LPIPS: backend must be 'numpy' or 'warp', got {backend!r}")
        if backend == "numpy" and self.device.is_cuda:
            raise ValueError("LPIPS: the NumPy back end runs on the CPU; use backend='warp' on CUDA")
        if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"LPIPS: batch_size must be a positive integer, got {batch_size!r}")
        self.backend = backend
        self.batch_size = int(batch_size)
        self.weights = load_weights(weights_path)
        self._dev = None
        if backend == "warp":
            from lsw.kernels.conv2d import to_device

            self._dev = {k: to_device(v, self.device) for k, v in self.weights.items()}

    def __call__(self, img0, img1) -> float:
        a, b = _check_pair(img0, img1)
        if self.backend == "numpy":
            return self._pair_numpy(a, b)
        return float(self._pairs_warp([a], [b])[0])

    def _pair_numpy(self, a, b) -> float:
        fa = alexnet_features_numpy(preprocess(a), self.weights)
        fb = alexnet_features_numpy(preprocess(b), self.weights)
        return float(sum(layer_distance_numpy(x, y, self.weights[f"lin{i}_weight"])
                         for i, (x, y) in enumerate(zip(fa, fb))))

    def _pairs_warp(self, imgs0, imgs1) -> np.ndarray:
        """Checked images of one shape -> (M,) distances through the Warp kernels."""
        import warp as wp

        from lsw.kernels.conv2d import conv2d_relu, lpips_layer_distance, maxpool2d, to_device

        M = len(imgs0)
        x = to_device(np.stack([preprocess(im) for im in list(imgs0) + list(imgs1)]), self.device)
        total = np.zeros(M, dtype=np.float64)
        for i, (k, stride, pad, pool) in enumerate(ALEX_LAYERS):
            if pool:
                x = maxpool2d(x, 3, 2)
            x = conv2d_relu(x, self._dev[f"conv{i}_weight"], self._dev[f"conv{i}_bias"], stride, pad)
            d = lpips_layer_distance(x, self._dev[f"lin{i}_weight"], EPS)
            total += d.numpy().reshape(M, -1).astype(np.float64).mean(axis=1)
        wp.synchronize_device(self.device)
        return total

    def batch(self, imgs0, imgs1) -> np.ndarray:
        """Distances of N pairs: imgs0/imgs1 (N, H, W, 3) arrays or equal-length sequences of (H, W, 3)
        images (shapes may differ between pairs). Returns (N,) float64."""
        if len(imgs0) != len(imgs1):
            raise ValueError(f"lpips_batch: {len(imgs0)} images against {len(imgs1)}")
        out = np.zeros(len(imgs0), dtype=np.float64)
        if self.backend == "numpy":
            for n in range(len(imgs0)):
                out[n] = self._pair_numpy(*_check_pair(imgs0[n], imgs1[n], f"lpips_batch (pair {n})"))
            return out
        n = 0
        while n < len(imgs0):   # runs of equal-shaped pairs, at most batch_size per pass
            a, b = _check_pair(imgs0[n], imgs1[n], f"lpips_batch (pair {n})")
            group0, group1, m = [a], [b], n + 1
            while m < len(imgs0) and len(group0) < self.batch_size and np.shape(imgs0[m]) == a.shape:
                a2, b2 = _check_pair(imgs0[m], imgs1[m], f"lpips_batch (pair {m})")
                group0.append(a2)
                group1.append(b2)
                m += 1
            out[n:m] = self._pairs_warp(group0, group1)
            n = m
        return out


def _model(device, backend) -> LPIPS:
    import warp as wp

    dev = wp.get_device(device)
    key = (str(dev), backend)
    if key not in _MODELS:
        _MODELS[key] = LPIPS(dev, backend=backend)
    return _MODELS[key]


def lpips(img0, img1, *, device="cpu", backend: str | None = None) -> float:
    """LPIPS-Alex v0.1 distance of two (H, W, 3) float images in [0, 1] (see module doc)."""
    return _model(device, backend)(img0, img1)


def lpips_batch(imgs0, imgs1, *, device="cpu", backend: str | None = None) -> np.ndarray:
    """LPIPS distances of N pairs, (N,) float64: stacks (N, H, W, 3) or sequences of (H, W, 3) images."""
    return _model(device, backend).batch(imgs0, imgs1)
