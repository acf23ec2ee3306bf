"""Gaussian scene parameters and pinhole camera for the rasterizer, with argument validation.

All rasterizer kernels live in one Warp module (``RASTER_MODULE``) so the CPU compiles once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from lsw.geometry import check_rigid, invert_pose, scale_pinhole

RASTER_MODULE = "lsw_raster"
"""Name of the single Warp module that holds every rasterizer kernel (project, binning, composite).
Backward code generation is off module-wide (the adjoints are hand-written; only the one-thread pose kernel
asks Warp for its adjoint); CPU code is built with -O3 (Warp's CPU default is -O2)."""
wp.set_module_options({"enable_backward": False, "optimization_level": 3}, module=RASTER_MODULE)

PARAM_NAMES = ("means", "log_scales", "quats", "opacity_logits", "colors")
_PARAM_DIMS = {"means": 3, "log_scales": 3, "quats": 4, "opacity_logits": 1, "colors": 3}
_PARAM_DTYPES = {"means": wp.vec3, "log_scales": wp.vec3, "quats": wp.vec4, "opacity_logits": wp.float32,
                 "colors": wp.vec3}


@wp.kernel(enable_backward=False)
def _take_kernel(idx: wp.array(dtype=wp.int32), means: wp.array(dtype=wp.vec3), log_scales: wp.array(dtype=wp.vec3),
                 quats: wp.array(dtype=wp.vec4), opacity_logits: wp.array(dtype=wp.float32),
                 colors: wp.array(dtype=wp.vec3), o_means: wp.array(dtype=wp.vec3),
                 o_log_scales: wp.array(dtype=wp.vec3), o_quats: wp.array(dtype=wp.vec4),
                 o_opacity_logits: wp.array(dtype=wp.float32), o_colors: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    j = idx[i]
    o_means[i] = means[j]
    o_log_scales[i] = log_scales[j]
    o_quats[i] = quats[j]
    o_opacity_logits[i] = opacity_logits[j]
    o_colors[i] = colors[j]


class Gaussians:
    """N 3D Gaussians as Warp arrays on one device.

    means (N,) vec3, world frame, metres; log_scales (N,) vec3, log of the per-axis standard deviation in
    metres; quats (N,) vec4 (w, x, y, z), unnormalised (normalised inside the kernels); opacity_logits (N,)
    float32 (opacity = sigmoid); colors (N,) vec3 RGB used as they are (no SH, no activation).
    """

    def __init__(self, means: wp.array, log_scales: wp.array, quats: wp.array, opacity_logits: wp.array,
                 colors: wp.array):
        arrays = dict(means=means, log_scales=log_scales, quats=quats, opacity_logits=opacity_logits,
                      colors=colors)
        n = None
        device = None
        for name, a in arrays.items():
            if not isinstance(a, wp.array):
                raise ValueError(f"Gaussians.{name}: expected a wp.array, got {type(a).__name__}")
            if a.dtype != _PARAM_DTYPES[name] or a.ndim != 1:
                raise ValueError(f"Gaussians.{name}: expected a 1-d wp.array of {_PARAM_DTYPES[name].__name__}, "
                                 f"got {a.ndim}-d of {getattr(a.dtype, '__name__', a.dtype)}")
            if n is None:
                n, device = a.shape[0], a.device
            elif a.shape[0] != n:
                raise ValueError(f"Gaussians.{name}: length {a.shape[0]} does not match means length {n}")
            elif a.device != device:
                raise ValueError(f"Gaussians.{name}: on device {a.device}, means are on {device}")
        self.means = means
        self.log_scales = log_scales
        self.quats = quats
        self.opacity_logits = opacity_logits
        self.colors = colors

    @classmethod
    def from_numpy(cls, means, log_scales, quats, opacity_logits, colors, device="cpu",
                   requires_grad: bool = False) -> "Gaussians":
        """Build from host arrays: means (N,3), log_scales (N,3), quats (N,4) wxyz, opacity_logits (N,),
        colors (N,3). Raises ValueError on wrong shapes, mismatched lengths or non-finite values."""
        host = dict(means=means, log_scales=log_scales, quats=quats, opacity_logits=opacity_logits, colors=colors)
        n = None
        arrays = {}
        for name in PARAM_NAMES:
            a = np.asarray(host[name], dtype=np.float32)
            d = _PARAM_DIMS[name]
            if d == 1:
                a = a.reshape(-1) if a.ndim <= 1 else a
                ok = a.ndim == 1
            else:
                if a.size == 0:
                    a = a.reshape(0, d)
                ok = a.ndim == 2 and a.shape[1] == d
            if not ok:
                want = "(N,)" if d == 1 else f"(N,{d})"
                raise ValueError(f"{name}: expected shape {want}, got {np.shape(host[name])}")
            if n is None:
                n = a.shape[0]
            elif a.shape[0] != n:
                raise ValueError(f"{name}: length {a.shape[0]} does not match means length {n}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: contains non-finite values")
            arrays[name] = wp.array(np.ascontiguousarray(a), dtype=_PARAM_DTYPES[name], device=device,
                                    requires_grad=requires_grad)
        return cls(**arrays)

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def device(self):
        return self.means.device

    def params(self) -> list:
        """[means, log_scales, quats, opacity_logits, colors] (the Warp arrays themselves)."""
        return [self.means, self.log_scales, self.quats, self.opacity_logits, self.colors]

    def numpy(self) -> dict:
        """Host copies: dict with keys means (N,3), log_scales (N,3), quats (N,4), opacity_logits (N,), colors (N,3)."""
        return {name: getattr(self, name).numpy().copy() for name in PARAM_NAMES}

    def append_numpy(self, new: dict, requires_grad: bool = False) -> "Gaussians":
        """New Gaussians on this device: these rows (copied on the device) followed by the host rows ``new``
        (a dict with the ``from_numpy`` keys, checked as there); nothing of this map goes through the host."""
        add = Gaussians.from_numpy(**{k: new[k] for k in PARAM_NAMES}, device=self.device)
        n_old, n_new = len(self), len(add)
        out = {}
        for name in PARAM_NAMES:
            dst = wp.empty(n_old + n_new, dtype=_PARAM_DTYPES[name], device=self.device, requires_grad=requires_grad)
            if n_old:
                wp.copy(dst, getattr(self, name), count=n_old)
            if n_new:
                wp.copy(dst, getattr(add, name), dest_offset=n_old, count=n_new)
            out[name] = dst
        return Gaussians(**out)

    def take(self, rows: np.ndarray, requires_grad: bool = False) -> "Gaussians":
        """New Gaussians on this device: the rows ``rows`` (int indices into this map, in that order), gathered
        on the device."""
        rows = np.ascontiguousarray(rows, dtype=np.int32).reshape(-1)
        n = len(self)
        if rows.size and (rows.min() < 0 or rows.max() >= n):
            raise ValueError(f"Gaussians.take: row indices must lie in [0, {n}), got {rows.min()}..{rows.max()}")
        idx = wp.array(rows, dtype=wp.int32, device=self.device)
        out = {}
        for name in PARAM_NAMES:
            out[name] = wp.empty(rows.size, dtype=_PARAM_DTYPES[name], device=self.device, requires_grad=requires_grad)
        if rows.size:
            wp.launch(_take_kernel, dim=rows.size, inputs=[idx, *self.params()], outputs=[out[k] for k in PARAM_NAMES],
                      device=self.device)
        return Gaussians(**out)

    def zero_grad(self) -> None:
        """Zero the .grad of every parameter array that has one."""
        for a in self.params():
            if a.grad is not None:
                a.grad.zero_()

    def __repr__(self) -> str:
        return f"Gaussians(n={len(self)}, device={self.device})"


@dataclass(frozen=True)
class Camera:
    """Pinhole camera, OpenCV axes (x right, y down, z forward).

    fx, fy, cx, cy in pixels; the centre of pixel (u, v) (column u, row v) is at image coordinates (u, v)
    exactly (OpenCV convention, so cx = (W - 1)/2 is the image centre). T_cw: (4,4) float64 world->camera.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    T_cw: np.ndarray

    def __post_init__(self):
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"Camera.{name}: must be a finite positive focal length in pixels, got {v}")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"Camera.{name}: must be finite, got {getattr(self, name)}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise ValueError(f"Camera.{name}: must be a positive integer, got {v}")
            object.__setattr__(self, name, int(v))
        object.__setattr__(self, "T_cw", check_rigid(self.T_cw, "Camera.T_cw").copy())
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @classmethod
    def from_c2w(cls, fx, fy, cx, cy, width, height, c2w) -> "Camera":
        """Build from a camera-to-world pose (4,4)."""
        return cls(fx, fy, cx, cy, width, height, invert_pose(check_rigid(c2w, "c2w")))

    @classmethod
    def from_intrinsics(cls, intr, T_cw, scale=1.0) -> "Camera":
        """Camera of ``intr`` (any object with fx, fy, cx, cy, width, height, e.g. lsw.io.types.Intrinsics)
        for its image resampled by ``scale`` = output size / intrinsics size (1/f for an image box-downscaled
        by the integer factor f, as ``lsw.slam.submap.downscale_rgb``), world→camera pose ``T_cw`` (4,4).
        Scaling rule: ``lsw.geometry.scale_pinhole`` (f·s, (c + 0.5)·s − 0.5, floor(W·s) × floor(H·s))."""
        return cls(*scale_pinhole(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, scale), T_cw)

    @property
    def c2w(self) -> np.ndarray:
        return invert_pose(self.T_cw)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def fov_limits(self) -> tuple[float, float]:
        """Clamp limits (lim_x, lim_y) on |x/z| and |y/z| for the EWA Jacobian: 1.3x the half-FOV tangent,
        lim_x = 1.3 · 0.5·W/fx, lim_y = 1.3 · 0.5·H/fy (as 3DGS)."""
        return 1.3 * 0.5 * self.width / self.fx, 1.3 * 0.5 * self.height / self.fy

    def __eq__(self, other):  # ndarray field: compare by value
        return (isinstance(other, Camera) and (self.fx, self.fy, self.cx, self.cy, self.width, self.height)
                == (other.fx, other.fy, other.cx, other.cy, other.width, other.height)
                and np.array_equal(self.T_cw, other.T_cw))

    __hash__ = None
