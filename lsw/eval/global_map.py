"""The global map: merge the loop-corrected submaps, render them for TSDF fusion, extract a TSDF mesh.

- :func:`merge_submaps` concatenates the host Gaussians of every submap after applying its
  ``T_correction`` (means ← R μ + t, quats ← q_R ⊗ q); with ``dedup_radius > 0`` a Gaussian of a
  later submap whose mean lies within that radius of a Gaussian already kept (from an earlier
  submap) is dropped (scipy cKDTree), which thins the double layer where submaps overlap. Off by
  default: overlapping submaps were each optimised to explain their own keyframes, so dropping
  Gaussians changes the rendering near borders.
  (The paper's global-map refinement, a fresh 3DGS map on the TSDF mesh vertices, is lsw.eval.refine.)
- :func:`rendered_frames` yields, per submap keyframe, the alpha-normalised depth and colour rendered
  from the submap's own (corrected) Gaussians at its corrected pose: the input of a TSDF fusion.
- :func:`extract_mesh` fuses, per submap, the depth and colour *rendered* from the submap's own
  (corrected) Gaussians at its keyframes' corrected poses into one ``lsw.kernels.tsdf.TSDFVolume``.
  The renderer returns accumulated depth Σ T_i α_i z_i and colour Σ T_i α_i c_i (black background);
  both are divided by the accumulated alpha where alpha > ``alpha_min`` (default 0.5) and the depth is
  set invalid (0) elsewhere, so half-transparent borders do not create surfaces.
  Bounds: the 0.1 / 99.9 percentiles of the Gaussian means per axis plus a margin of trunc + 2 voxels.

Frames: everything returned is in the corrected world frame (c2w_world = T_correction · c2w_local).
"""
from __future__ import annotations

import logging
import math

import numpy as np

from lsw.geometry import invert_pose
from lsw.slam.submap import GAUSSIAN_KEYS, empty_gaussians, transform_gaussians

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------- merging
def world_gaussians(submap) -> dict:
    """A submap's host Gaussians in the corrected world frame."""
    return transform_gaussians(submap.host_gaussians(), submap.T_correction)


def _check_gaussians(g: dict, name: str = "gaussians") -> dict:
    missing = [k for k in GAUSSIAN_KEYS if k not in g]
    if missing:
        raise ValueError(f"{name}: missing keys {missing}")
    n = len(np.asarray(g["means"]))
    for k in GAUSSIAN_KEYS:
        if len(np.asarray(g[k])) != n:
            raise ValueError(f"{name}: {k} has {len(np.asarray(g[k]))} rows, means has {n}")
    return g


def merge_submaps(submaps, dedup_radius: float = 0.0, return_owner: bool = False):
    """One host Gaussian dict (keys of ``Gaussians.numpy()``) of all submaps in the corrected world
    frame, submaps in list order. ``dedup_radius`` [m] > 0: drop Gaussians of a later submap within
    that distance of a mean already kept from earlier submaps (see module doc); 0 = keep all.
    ``return_owner``: also return (N,) int32, the list position of the submap each Gaussian came
    from, as ``(dict, owner)``."""
    if dedup_radius < 0 or not math.isfinite(dedup_radius):
        raise ValueError(f"dedup_radius: must be a finite number >= 0, got {dedup_radius}")
    parts, owners = [], []
    kept_means = np.zeros((0, 3), np.float32)
    n_dropped = 0
    for idx, sm in enumerate(submaps):
        g = world_gaussians(sm)
        if len(g["means"]) == 0:
            continue
        if dedup_radius > 0 and len(kept_means) > 0:
            from scipy.spatial import cKDTree
            d, _ = cKDTree(kept_means).query(g["means"], k=1, distance_upper_bound=dedup_radius)
            keep = ~(d < dedup_radius)
            n_dropped += int((~keep).sum())
            g = {k: v[keep] for k, v in g.items()}
        parts.append(g)
        owners.append(np.full(len(g["means"]), idx, np.int32))
        kept_means = np.concatenate([kept_means, g["means"]])
    if n_dropped:
        log.info("merge_submaps: dropped %d near-duplicate Gaussians (radius %.3g m)", n_dropped, dedup_radius)
    if not parts:
        out = empty_gaussians()
        return (out, np.zeros(0, np.int32)) if return_owner else out
    out = {k: np.ascontiguousarray(np.concatenate([p[k] for p in parts])) for k in GAUSSIAN_KEYS}
    return (out, np.concatenate(owners)) if return_owner else out


def write_global_map(path, gaussians: dict):
    """Write a Gaussian dict as a standard 3DGS PLY (lsw.io.ply); returns the Path."""
    from lsw.io.ply import write_gaussians_ply
    g = _check_gaussians(gaussians)
    return write_gaussians_ply(path, g["means"], g["log_scales"], g["quats"], g["opacity_logits"], g["colors"])


# ------------------------------------------------------------------------------------ rendering
def image_scale(intrinsics, width: int, height: int) -> float:
    """Scale (image size / intrinsics size) of an image of (width, height) taken with ``intrinsics``:
    1/f when it is the intrinsics' image box-downscaled by an integer f (floor(W/f) × floor(H/f), as
    ``lsw.slam.submap.downscale_rgb`` and finished submaps' keyframes), else width / intrinsics.width."""
    W, H = int(intrinsics.width), int(intrinsics.height)
    if (int(width), int(height)) == (W, H):
        return 1.0
    f = max(1, round(W / width))
    if W // f == width and H // f == height:
        return 1.0 / f
    return width / W


def camera_for_image(intrinsics, width: int, height: int, c2w):
    """lsw.kernels.Camera for an image of size (width, height) of the camera ``intrinsics`` at pose
    ``c2w``: ``Camera.from_intrinsics`` at :func:`image_scale` (ValueError if the size is not a uniform
    scaling of the intrinsics' size)."""
    from lsw.kernels import Camera
    cam = Camera.from_intrinsics(intrinsics, invert_pose(np.asarray(c2w, np.float64)),
                                 image_scale(intrinsics, width, height))
    if (cam.width, cam.height) != (int(width), int(height)):
        raise ValueError(f"image {width}x{height} is not a uniform scaling of the intrinsics' "
                         f"{intrinsics.width}x{intrinsics.height}")
    return cam


def to_device(g: dict, device="cpu", requires_grad: bool = False):
    from lsw.kernels import Gaussians
    return Gaussians.from_numpy(g["means"], g["log_scales"], g["quats"], g["opacity_logits"], g["colors"],
                                device=device, requires_grad=requires_grad)


def render_views(gaussians, intrinsics, c2w, *, scale: float = 1.0, alpha_min: float = 0.5):
    """Render a device ``Gaussians`` at ``c2w`` with the camera ``intrinsics`` for its image resampled by
    ``scale`` (``Camera.from_intrinsics``; e.g. a submap's ``keyframe_scale`` for its stored keyframes).
    Returns host (color (H,W,3) accumulated, depth (H,W) = Σ T α z / Σ T α where alpha > alpha_min
    else 0, alpha (H,W))."""
    from lsw.kernels import Camera
    from lsw.kernels.rasterize import render
    out = render(gaussians, Camera.from_intrinsics(intrinsics, invert_pose(np.asarray(c2w, np.float64)), scale))
    alpha = out.alpha.numpy()
    acc = out.depth.numpy()
    ok = alpha > alpha_min
    depth = np.where(ok, acc / np.maximum(alpha, 1e-6), 0.0).astype(np.float32)
    return out.color.numpy(), depth, alpha


# ------------------------------------------------------------------------------------------ mesh
def mesh_bounds(means: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) box: 0.1 / 99.9 percentiles of the means per axis ± margin (robust to stray means)."""
    m = np.asarray(means, np.float64).reshape(-1, 3)
    if len(m) == 0:
        raise ValueError("extract_mesh: the submaps hold no Gaussians")
    lo = np.percentile(m, 0.1, axis=0) - margin
    hi = np.percentile(m, 99.9, axis=0) + margin
    return lo, hi


def rendered_frames(submaps, intrinsics, device="cpu", alpha_min: float = 0.5, keyframe_poses=None):
    """Yield (depth (H,W) m, rgb (H,W,3) [0,1], c2w (4,4) world) per keyframe of every submap, rendered
    from the submap's corrected Gaussians at the full ``intrinsics`` resolution (pose ``T_correction ·
    keyframe_c2w``, or ``keyframe_poses[i]`` per submap); depth and colour divided by alpha where
    alpha > ``alpha_min``, depth 0 elsewhere; views with no valid depth are skipped."""
    submaps = list(submaps)
    if keyframe_poses is not None and len(keyframe_poses) != len(submaps):
        raise ValueError(f"keyframe_poses: {len(keyframe_poses)} entries for {len(submaps)} submaps")
    for i, sm in enumerate(submaps):
        gw = world_gaussians(sm)
        poses = sm.world_keyframe_c2w() if keyframe_poses is None else np.asarray(keyframe_poses[i], np.float64)
        if len(gw["means"]) == 0 or len(poses) == 0:
            continue
        g = to_device(gw, device)
        for c2w in poses:
            color, depth, alpha = render_views(g, intrinsics, c2w, alpha_min=alpha_min)
            if (depth > 0).any():
                yield depth, np.clip(color / np.maximum(alpha, 1e-6)[..., None], 0.0, 1.0).astype(np.float32), \
                    np.asarray(c2w, np.float64)


def extract_mesh(submaps, intrinsics, device="cpu", voxel_size: float = 0.02, trunc: float | None = None,
                 depth_max: float | None = None, alpha_min: float = 0.5, keyframe_poses=None,
                 max_nodes: int = 200_000_000):
    """TSDF mesh of the map: returns (vertices (V,3) float64 world m, faces (F,3) int64, colors (V,3)
    float32 in [0,1]).

    For every submap its corrected Gaussians are rendered at each of its keyframes (corrected pose
    ``T_correction · keyframe_c2w``, or ``keyframe_poses[i]`` (list of (K_i,4,4) world poses per
    submap) when given) at the full ``intrinsics`` resolution; depth and colour are normalised by
    alpha where alpha > ``alpha_min`` (else invalid) and fused into one TSDFVolume (``voxel_size``
    m, ``trunc`` m default 4 voxels, ``depth_max`` m or None). Empty arrays when nothing fused.
    ValueError when the box would need more than ``max_nodes`` grid nodes (20 bytes each).
    """
    from lsw.kernels.tsdf import TSDFVolume
    voxel_size = float(voxel_size)
    if not (voxel_size > 0 and math.isfinite(voxel_size)):
        raise ValueError(f"voxel_size: must be > 0, got {voxel_size}")
    trunc = 4.0 * voxel_size if trunc is None else float(trunc)
    if not (0.0 < alpha_min < 1.0):
        raise ValueError(f"alpha_min: must be in (0, 1), got {alpha_min}")
    submaps = list(submaps)
    if keyframe_poses is not None and len(keyframe_poses) != len(submaps):
        raise ValueError(f"keyframe_poses: {len(keyframe_poses)} entries for {len(submaps)} submaps")
    worlds = [world_gaussians(sm) for sm in submaps]
    all_means = np.concatenate([w["means"] for w in worlds]) if worlds else np.zeros((0, 3))
    lo, hi = mesh_bounds(all_means, trunc + 2 * voxel_size)
    n_nodes = float(np.prod(np.floor((hi - lo) / voxel_size) + 1))
    if n_nodes > max_nodes:
        raise ValueError(f"voxel_size: {voxel_size} m over a {np.round(hi - lo, 2).tolist()} m box needs "
                         f"{n_nodes:.3g} TSDF nodes (limit {max_nodes:.3g}); use a larger voxel size")
    vol = TSDFVolume(lo, hi, voxel_size, trunc, device=device)
    for depth, rgb, c2w in rendered_frames(submaps, intrinsics, device, alpha_min, keyframe_poses):
        vol.integrate(depth, rgb, intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, c2w,
                      depth_max=depth_max)
    v, f, c = vol.extract_mesh()
    log.info("extract_mesh: %d frames fused into %s nodes at %.3g m -> %d vertices, %d faces",
             vol.num_integrated, "x".join(map(str, vol.shape)), voxel_size, len(v), len(f))
    return v, f, c


def write_mesh(path, vertices, faces, colors=None):
    """Write the mesh with lsw.io.mesh.write_mesh_ply (trimesh, imported lazily); returns the Path."""
    from lsw.io.mesh import write_mesh_ply
    return write_mesh_ply(path, vertices, faces, vertex_colors=colors)
