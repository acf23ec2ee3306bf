"""Image pyramids on the device: the block downscales of ``lsw.slam.submap.downscale_rgb`` /
``downscale_depth`` as Warp kernels (same results), so a tracker's pyramid levels are built from one
upload of the full-resolution frame."""
from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _downscale_rgb_kernel(src: wp.array2d(dtype=wp.vec3), f: int, dst: wp.array2d(dtype=wp.vec3)):
    i, j = wp.tid()
    acc = wp.vec3(0.0)
    for dy in range(f):
        for dx in range(f):
            acc += src[i * f + dy, j * f + dx]
    dst[i, j] = acc * (1.0 / float(f * f))


@wp.kernel
def _downscale_depth_kernel(src: wp.array2d(dtype=float), f: int, max_spread: float,
                            dst: wp.array2d(dtype=float)):
    i, j = wp.tid()
    total = float(0.0)
    count = float(0.0)
    lo = float(1.0e30)
    hi = float(0.0)
    for dy in range(f):
        for dx in range(f):
            d = src[i * f + dy, j * f + dx]
            if d > 0.0 and d < 1.0e30:
                total += d
                count += 1.0
                lo = wp.min(lo, d)
                hi = wp.max(hi, d)
    out = float(0.0)
    if count > 0.0 and hi <= (1.0 + max_spread) * lo:
        out = total / count
    dst[i, j] = out


def downscale_rgb(src: wp.array, factor: int, dst: wp.array) -> None:
    """dst (H//f, W//f) vec3 ← the f×f box average of src (H, W) vec3 (launch only)."""
    wp.launch(_downscale_rgb_kernel, dim=dst.shape, inputs=[src, int(factor), dst], device=dst.device)


def downscale_depth(src: wp.array, factor: int, dst: wp.array, max_spread: float = 0.05) -> None:
    """dst (H//f, W//f) ← the mean of each f×f block's valid (> 0) depths of src (H, W) m, 0 where the
    block has none or straddles a discontinuity (max > (1 + max_spread) · min) (launch only)."""
    wp.launch(_downscale_depth_kernel, dim=dst.shape, inputs=[src, int(factor), float(max_spread), dst],
              device=dst.device)
