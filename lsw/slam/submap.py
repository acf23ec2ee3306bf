"""Submaps: a 3DGS point cloud plus the keyframes that built it, and the new-submap trigger.

A submap lives in its own local frame (the frame the front end tracked in when it was built);
``T_correction`` (4×4, identity until loop closure) maps that frame to the corrected world:
``c2w_world = T_correction @ c2w_local``, means ← R μ + t, quats ← q_R ⊗ q (``transform_gaussians``).

While active, ``gaussians`` is an ``lsw.kernels.Gaussians`` on the device; ``finish()`` moves it to the
host (a dict of numpy arrays with the keys of ``Gaussians.numpy()``) and downsamples the stored
keyframe images, so device memory stays bounded over long runs.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lsw.geometry import invert_pose, quat_multiply, rotation_angle_deg, rotmat_to_quat
from lsw.io.images import pack_color, unpack_color

GAUSSIAN_KEYS = ("means", "log_scales", "quats", "opacity_logits", "colors")


def transform_gaussians(g: dict, T) -> dict:
    """Host Gaussians (a dict with the keys ``GAUSSIAN_KEYS``) under the rigid transform ``T`` (4,4):
    means ← R μ + t, quats ← q_R ⊗ q (so covariances become R Σ Rᵀ); scales, opacities and colours
    unchanged. Returns a new dict of float32 copies of the ``GAUSSIAN_KEYS`` in ``g`` (means and quats
    are required; other keys are dropped)."""
    T = np.asarray(T, dtype=np.float64)
    out = {k: np.asarray(g[k], np.float32).copy() for k in GAUSSIAN_KEYS if k in g or k in ("means", "quats")}
    if np.array_equal(T, np.eye(4)) or len(out["means"]) == 0:
        return out
    R, t = T[:3, :3], T[:3, 3]
    out["means"] = (out["means"].reshape(-1, 3).astype(np.float64) @ R.T + t).astype(np.float32)
    out["quats"] = quat_multiply(rotmat_to_quat(R), out["quats"].reshape(-1, 4).astype(np.float64)).astype(np.float32)
    return out


def empty_gaussians() -> dict:
    """Host Gaussian dict with zero entries."""
    return {"means": np.zeros((0, 3), np.float32), "log_scales": np.zeros((0, 3), np.float32),
            "quats": np.zeros((0, 4), np.float32), "opacity_logits": np.zeros((0,), np.float32),
            "colors": np.zeros((0, 3), np.float32)}


def gaussians_on_surface(g: dict, c2w: np.ndarray, intr, depth: np.ndarray, rel_tol: float = 0.05,
                         abs_tol: float = 0.02) -> dict:
    """The host Gaussians ``g`` (submap-local frame) whose means lie on the surface a frame sees: the mean
    projects (camera ``c2w`` (4,4) local c2w, pinhole ``intr`` of ``depth``) into a pixel with valid
    depth d [m] and its camera depth z is within ``abs_tol + rel_tol·d`` of d (not occluded, not behind the
    surface, not outside the view). Returns a dict of float32 copies of the ``GAUSSIAN_KEYS`` rows kept."""
    means = np.asarray(g["means"], np.float64).reshape(-1, 3)
    T_cw = invert_pose(np.asarray(c2w, np.float64))
    p = means @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = p[:, 2]
    h, w = depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(intr.fx * p[:, 0] / z + intr.cx)
        v = np.rint(intr.fy * p[:, 1] / z + intr.cy)
    inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    keep = np.zeros(len(means), bool)
    idx = np.flatnonzero(inside)
    d = depth[v[idx].astype(np.int64), u[idx].astype(np.int64)]
    keep[idx] = (d > 0) & (np.abs(z[idx] - d) <= abs_tol + rel_tol * d)
    return {k: np.asarray(g[k], np.float32)[keep].copy() for k in GAUSSIAN_KEYS}


@dataclass
class Submap:
    id: int
    gaussians: object = None                 # lsw.kernels.Gaussians (active) or dict of numpy (finished)
    keyframe_ids: list = field(default_factory=list)      # frame indices of the keyframes
    keyframe_c2w: list = field(default_factory=list)      # (4,4) float64, submap-local c2w
    keyframe_rgb: list = field(default_factory=list)      # (H,W,3) float32; uint8 once finished where exact:
                                                          # read them with keyframe_color(k)
    keyframe_depth: list = field(default_factory=list)    # (H,W) float32 m
    descriptors: np.ndarray | None = None                 # (K,D) float32, filled by loop detection
    T_correction: np.ndarray = field(default_factory=lambda: np.eye(4))
    first_c2w: np.ndarray | None = None                   # c2w of the submap's first keyframe (trigger)
    first_frame: int = 0                                  # frame index at which the submap started
    keyframe_scale: float = 1.0                           # stored image size / tracked image size

    @property
    def finished(self) -> bool:
        return isinstance(self.gaussians, dict) or self.gaussians is None

    def __len__(self) -> int:
        if self.gaussians is None:
            return 0
        if isinstance(self.gaussians, dict):
            return int(self.gaussians["means"].shape[0])
        return len(self.gaussians)

    def host_gaussians(self) -> dict:
        """Gaussian parameters as a dict of numpy arrays (either state), in the submap-local frame."""
        if self.gaussians is None:
            return empty_gaussians()
        if isinstance(self.gaussians, dict):
            return self.gaussians
        return self.gaussians.numpy()

    def centre_tree(self):
        """scipy cKDTree of the Gaussian means (submap-local frame), cached while the host arrays stay the
        same (finished submaps; rebuilt after the geometry changes). Not saved in checkpoints."""
        from scipy.spatial import cKDTree  # noqa: PLC0415
        means = self.host_gaussians()["means"]
        cached = self.__dict__.get("_centre_tree")
        if self.finished and cached is not None and cached[0] is means:   # the cache holds the array itself
            return cached[1]
        # unbalanced, uncompacted: faster to build and to query on surface samples, the same neighbours
        tree = cKDTree(np.asarray(means, dtype=np.float64).reshape(-1, 3), balanced_tree=False, compact_nodes=False)
        if self.finished:
            self.__dict__["_centre_tree"] = (means, tree)
        return tree

    def keyframe_color(self, index: int) -> np.ndarray:
        """(H,W,3) float32 colour of keyframe ``index`` in [0,1] (a finished submap stores 8-bit input as
        uint8: ``lsw.io.images.pack_color``; the values are the same bit for bit)."""
        return unpack_color(self.keyframe_rgb[index])

    def keyframe_images(self, index: int, factor: int) -> tuple:
        """(rgb, depth) of keyframe ``index`` downscaled by ``factor`` (``downscale_rgb`` /
        ``downscale_depth``), cached while the stored images stay the same objects. Not saved in
        checkpoints."""
        rgb, depth = self.keyframe_rgb[index], self.keyframe_depth[index]
        if int(factor) == 1:
            return unpack_color(rgb), depth
        cache = self.__dict__.setdefault("_keyframe_cache", {})
        hit = cache.get((index, int(factor)))
        if hit is not None and hit[0] is rgb and hit[1] is depth:   # the cache holds the source arrays
            return hit[2], hit[3]
        out = (downscale_rgb(unpack_color(rgb), int(factor)),
               downscale_depth(np.asarray(depth, dtype=np.float32), int(factor)))
        cache[(index, int(factor))] = (rgb, depth) + out
        return out

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_centre_tree", None)
        state.pop("_keyframe_cache", None)
        return state

    def add_keyframe(self, frame_id: int, c2w: np.ndarray, rgb: np.ndarray, depth: np.ndarray) -> None:
        if self.first_c2w is None:
            self.first_c2w = np.array(c2w, dtype=np.float64)
        self.keyframe_ids.append(int(frame_id))
        self.keyframe_c2w.append(np.array(c2w, dtype=np.float64))
        self.keyframe_rgb.append(rgb)
        self.keyframe_depth.append(depth)

    def finish(self, max_side: int = 640) -> None:
        """Move the Gaussians to the host; downsample keyframe images whose long side > max_side
        (integer factor: ``downscale_rgb`` / ``downscale_depth``); keep the colour images as uint8 where
        that is exact (``lsw.io.images.pack_color``: 8-bit input, not resampled)."""
        self.gaussians = self.host_gaussians()
        if not self.keyframe_rgb:
            return
        h, w = self.keyframe_rgb[0].shape[:2]
        factor = int(np.ceil(max(h, w) / max_side)) if max_side > 0 else 1
        if factor > 1:
            self.keyframe_rgb = [downscale_rgb(unpack_color(im), factor) for im in self.keyframe_rgb]
            self.keyframe_depth = [downscale_depth(d, factor) for d in self.keyframe_depth]
            self.keyframe_scale /= factor
        self.keyframe_rgb = [pack_color(im) for im in self.keyframe_rgb]

    def world_keyframe_c2w(self) -> np.ndarray:
        """(K,4,4) keyframe poses with the loop-closure correction applied."""
        if not self.keyframe_c2w:
            return np.zeros((0, 4, 4))
        return np.einsum("ij,kjl->kil", self.T_correction, np.stack(self.keyframe_c2w))


def downscale_rgb(rgb: np.ndarray, factor: int) -> np.ndarray:
    """(H,W,3) → (H//f, W//f, 3) box average."""
    if factor == 1:
        return rgb
    f = int(factor)
    h, w = (rgb.shape[0] // f) * f, (rgb.shape[1] // f) * f
    acc = np.zeros((h // f, w // f) + rgb.shape[2:], np.float32)
    for dy in range(f):              # f² strided slices: much faster than a reduction over small axes
        for dx in range(f):
            acc += rgb[dy:h:f, dx:w:f]
    acc *= 1.0 / (f * f)
    return acc


def downscale_depth(depth: np.ndarray, factor: int, max_spread: float = 0.05) -> np.ndarray:
    """(H,W) → (H//f, W//f): the mean of each f×f block's valid (finite, > 0) depths, so the sample sits at
    the block centre like ``downscale_rgb``'s and the (c + 0.5)·s − 0.5 intrinsics; 0 (invalid) where the
    block has no valid depth or straddles a discontinuity (max > (1 + max_spread) · min), so depths
    across an edge are never averaged into a point that lies on neither surface."""
    if factor == 1:
        return depth
    f = int(factor)
    h, w = (depth.shape[0] // f) * f, (depth.shape[1] // f) * f
    shape = (h // f, w // f)
    total = np.zeros(shape, np.float32)
    count = np.zeros(shape, np.float32)
    lo = np.full(shape, np.inf, np.float32)
    hi = np.zeros(shape, np.float32)
    for dy in range(f):
        for dx in range(f):
            d = np.asarray(depth[dy:h:f, dx:w:f], dtype=np.float32)
            valid = (d > 0) & (d < np.inf)          # False for NaN
            dv = np.where(valid, d, 0.0)
            total += dv
            count += valid
            np.maximum(hi, dv, out=hi)
            np.minimum(lo, np.where(valid, d, np.inf), out=lo)
    ok = (count > 0) & (hi <= lo * (1.0 + max_spread))
    return np.where(ok, total / np.maximum(count, 1.0), 0.0).astype(np.float32)


def motion_from_first(first_c2w: np.ndarray, c2w: np.ndarray) -> tuple[float, float]:
    """(translation [m], rotation [deg]) of ``c2w`` relative to ``first_c2w``."""
    rel = invert_pose(first_c2w) @ c2w
    return float(np.linalg.norm(rel[:3, 3])), float(rotation_angle_deg(rel[:3, :3]))


def should_start_new_submap(submap: Submap, c2w: np.ndarray, frame_index: int, cfg) -> bool:
    """New-submap trigger (paper §3.1, supplementary "Submap Initialization").

    ``cfg`` is a ``SubmapConfig``. ``trigger == "motion"``: the camera moved more than
    ``translation_threshold`` m or turned more than ``rotation_threshold_deg`` from the submap's first
    keyframe. ``trigger == "interval"``: ``interval`` frames have passed since the submap started.
    """
    if submap.first_c2w is None:
        return False
    if cfg.trigger == "interval":
        return frame_index - submap.first_frame >= cfg.interval
    dist, angle = motion_from_first(submap.first_c2w, c2w)
    return dist > cfg.translation_threshold or angle > cfg.rotation_threshold_deg
