"""Synthetic RGB-D benchmark sequences with exact ground truth, ray cast with Warp (CPU or CUDA).

``make_scene(size, seed)`` builds the furnished room and its camera path (lsw/io/synthetic_scene.py);
``render_frames(scene, indices, device)`` ray casts exact colour and depth; ``generate_sequence`` writes
a sequence in the TUM layout (rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt) plus
``intrinsics.yaml``, ``mesh.ply`` (the ground-truth mesh) and ``scene.yaml``.

Rendering: one ray per pixel through pixel centre (u, v) (integer coordinates, OpenCV camera), the
closest hit of ``wp.mesh_query_ray``; depth is the z of the hit in the camera frame. Colour is computed
procedurally from the hit point and the face's material (multi-scale value noise, wood stripes, tiles,
checkers in the surface's own 2D coordinates, mm-to-m detail), with octaves finer than ~2 pixels
faded out by the pixel footprint (a mean-preserving prefilter, so nearby views agree), times
view-independent Lambertian shading (ambient + two fixed directional lights). No atomics: the same
inputs give the same bytes.

Noise (``noise=True``, host NumPy, from ``np.random.default_rng([seed, frame])``): Kinect-like depth
noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m, dropouts at depth discontinuities and grazing angles,
small random holes and sparse pixel dropouts, range 0.3..6 m, quantisation to 1/5000 m; mild colour
noise (sigma 0.008) before 8-bit quantisation.

Holes (``holes=True``, default off, on top of the noise; host NumPy, seeded per frame): the missing-depth
regions of a structured-light sensor (``kinect_hole_mask``): a few elliptical blobs that live for some
frames and drift slowly, dark and specular-looking (bright, seen head-on) surfaces, sparse far-range
dropouts and nothing beyond 3.5 m, and IR-shadow bands on the left of foreground edges (the projector
sits 7.5 cm to the camera's right).
"""
from __future__ import annotations

import logging
import re
import time
from pathlib import Path

import numpy as np
import warp as wp

from lsw.geometry import rotmat_to_quat
from lsw.io.synthetic_scene import (DEPTH_SCALE, FPS, PATTERN_CHECKER, PATTERN_TILES, PATTERN_WOOD, ROOM,
                                    SIZES, SyntheticScene, make_scene)

__all__ = ["generate_sequence", "make_scene", "render_frames", "write_tum_lists", "kinect_noise", "kinect_hole_mask",
           "ir_shadow_mask", "SyntheticScene", "SIZES"]

log = logging.getLogger("lsw.io")

from lsw.io import sensor_noise as sn  # noqa: E402
from lsw.io.sensor_noise import (MAX_DEPTH, MIN_DEPTH, _hole_blobs, ir_shadow_mask,  # noqa: E402,F401
                                 kinect_hole_mask, kinect_noise)

_LIGHT1 = (0.30, -0.40, 0.866)         # directional lights (towards the light), normalised in the kernel
_LIGHT2 = (-0.60, 0.50, 0.35)
_WOOD = wp.constant(PATTERN_WOOD)
_TILES = wp.constant(PATTERN_TILES)
_CHECKER = wp.constant(PATTERN_CHECKER)


# ----------------------------------------------------------------------------------------- kernels
@wp.func
def _hash01(ix: int, iy: int, seed: int) -> float:
    """Deterministic hash of a lattice point -> [0, 1)."""
    h = (wp.uint32(ix) * wp.uint32(73856093)) ^ (wp.uint32(iy) * wp.uint32(19349663)) ^ (
        wp.uint32(seed) * wp.uint32(83492791))
    h = h ^ (h >> wp.uint32(16))
    h = h * wp.uint32(73244475)
    h = h ^ (h >> wp.uint32(16))
    h = h * wp.uint32(73244475)
    h = h ^ (h >> wp.uint32(16))
    return float(h & wp.uint32(16777215)) * (1.0 / 16777216.0)


@wp.func
def _value_noise(x: float, y: float, seed: int) -> float:
    """Smooth (quintic) value noise with unit lattice spacing, in [0, 1]."""
    x0 = wp.floor(x)
    y0 = wp.floor(y)
    ix = int(x0)
    iy = int(y0)
    tx = x - x0
    ty = y - y0
    sx = tx * tx * tx * (tx * (tx * 6.0 - 15.0) + 10.0)
    sy = ty * ty * ty * (ty * (ty * 6.0 - 15.0) + 10.0)
    a = _hash01(ix, iy, seed)
    b = _hash01(ix + 1, iy, seed)
    c = _hash01(ix, iy + 1, seed)
    d = _hash01(ix + 1, iy + 1, seed)
    return wp.lerp(wp.lerp(a, b, sx), wp.lerp(c, d, sx), sy)


@wp.func
def _fade(wavelength: float, footprint: float) -> float:
    """Weight of a detail of ``wavelength`` seen with pixels of ``footprint`` metres: 1 above 4 px, 0 below 2."""
    return wp.clamp((wavelength / footprint - 2.0) * 0.5, 0.0, 1.0)


@wp.func
def _fbm(u: float, v: float, footprint: float, seed: int) -> float:
    """Zero-mean multi-scale noise (wavelengths 0.6 m .. 7 mm), prefiltered by the footprint; ~[-0.5, 0.5]."""
    total = float(0.0)
    lam = float(0.6)
    amp = float(1.0)
    norm = float(0.0)
    for k in range(5):
        # rotate each octave a little so the lattices do not line up
        ang = float(k) * 0.9
        c = wp.cos(ang)
        s = wp.sin(ang)
        x = (c * u - s * v) / lam + float(k) * 17.31
        y = (s * u + c * v) / lam - float(k) * 9.73
        total = total + amp * _fade(lam, footprint) * (_value_noise(x, y, seed + k * 101) - 0.5)
        norm = norm + amp
        lam = lam / 3.0
        amp = amp * 1.0
    return total / norm


@wp.func
def _albedo(p: wp.vec3, n: wp.vec3, footprint: float, color_a: wp.vec3, color_b: wp.vec3,
            params: wp.vec4) -> wp.vec3:
    """Procedural albedo of a surface point ``p`` (world, m) with normal ``n`` for one material."""
    ax = wp.abs(n[0])
    ay = wp.abs(n[1])
    az = wp.abs(n[2])
    u = p[0]
    v = p[1]
    if ax >= ay and ax >= az:
        u = p[1]
        v = p[2]
    elif ay >= az:
        u = p[0]
        v = p[2]
    kind = int(params[0])
    scale = params[1]
    contrast = params[2]
    seed = int(params[3])
    m = 0.5 + 0.5 * wp.tanh(7.0 * contrast * _fbm(u, v, footprint, seed))  # soft clamp keeps gradients
    if kind == _WOOD:  # wood: noise-warped stripes of period `scale` along u, plus grain noise
        warp_ = _value_noise(u * 2.0, v * 8.0, seed + 7) * 2.5
        stripe = 0.5 + 0.5 * wp.sin(6.2831853 * (u / scale + warp_))
        stripe = 0.5 + (stripe - 0.5) * _fade(scale, footprint)
        m = wp.clamp(0.55 * stripe + 0.45 * m, 0.0, 1.0)
    elif kind == _TILES:  # tiles of size `scale`: per-tile brightness, dark grout lines
        tu = u / scale
        tv = v / scale
        tile = _hash01(int(wp.floor(tu)), int(wp.floor(tv)), seed + 3)
        du = wp.min(tu - wp.floor(tu), wp.ceil(tu) - tu) * scale
        dv = wp.min(tv - wp.floor(tv), wp.ceil(tv) - tv) * scale
        width = wp.max(0.006, footprint)
        grout = wp.smoothstep(0.003, 0.003 + width, wp.min(du, dv))
        grout = 1.0 - (1.0 - grout) * wp.min(1.0, 0.006 / width)   # thin lines fade with distance
        m = wp.clamp((0.25 + 0.5 * tile + 0.5 * (m - 0.5)) * (0.35 + 0.65 * grout), 0.0, 1.0)
    elif kind == _CHECKER:  # soft checker of cell size `scale`
        ch = wp.sin(3.14159265 * u / scale) * wp.sin(3.14159265 * v / scale)
        ch = wp.clamp(0.5 + 2.0 * ch, 0.0, 1.0)
        ch = 0.5 + (ch - 0.5) * _fade(2.0 * scale, footprint)
        m = wp.clamp(0.6 * ch + 0.4 * m, 0.0, 1.0)
    # slow hue drift so colour carries information too
    h = _value_noise(u / 0.23 + 3.1, v / 0.23 - 1.7, seed + 11) - 0.5
    col = wp.lerp(color_b, color_a, m)
    return wp.vec3(col[0] * (1.0 + 0.25 * h), col[1], col[2] * (1.0 - 0.25 * h))


@wp.kernel
def _render_kernel(mesh: wp.uint64, rot_c2w: wp.array(dtype=wp.mat33), cam_pos: wp.array(dtype=wp.vec3),
                   fx: float, fy: float, cx: float, cy: float, max_t: float,
                   face_material: wp.array(dtype=wp.int32), color_a: wp.array(dtype=wp.vec3),
                   color_b: wp.array(dtype=wp.vec3), params: wp.array(dtype=wp.vec4),
                   light1: wp.vec3, light2: wp.vec3,
                   out_rgb: wp.array3d(dtype=wp.vec3), out_depth: wp.array3d(dtype=float),
                   out_cos: wp.array3d(dtype=float)):
    f, y, x = wp.tid()
    d_cam = wp.vec3((float(x) - cx) / fx, (float(y) - cy) / fy, 1.0)
    inv_len = 1.0 / wp.length(d_cam)
    d = wp.normalize(rot_c2w[f] * d_cam)
    q = wp.mesh_query_ray(mesh, cam_pos[f], d, max_t)
    if not q.result:
        out_rgb[f, y, x] = wp.vec3(0.0, 0.0, 0.0)
        out_depth[f, y, x] = 0.0
        out_cos[f, y, x] = 0.0
        return
    n = wp.normalize(q.normal)
    if wp.dot(n, d) > 0.0:
        n = -n
    cos_i = -wp.dot(n, d)
    z = q.t * inv_len
    p = cam_pos[f] + d * q.t
    footprint = q.t * inv_len / (fx * wp.max(cos_i, 0.2))
    mat = face_material[q.face]
    alb = _albedo(p, n, footprint, color_a[mat], color_b[mat], params[mat])
    shade = 0.45 + 0.42 * wp.max(0.0, wp.dot(n, light1)) + 0.2 * wp.max(0.0, wp.dot(n, light2))
    out_rgb[f, y, x] = wp.vec3(wp.clamp(alb[0] * shade, 0.0, 1.0), wp.clamp(alb[1] * shade, 0.0, 1.0),
                               wp.clamp(alb[2] * shade, 0.0, 1.0))
    out_depth[f, y, x] = z
    out_cos[f, y, x] = cos_i


# ---------------------------------------------------------------------------------------- rendering
class _DeviceScene:
    """The scene's mesh and material table uploaded to one Warp device (kept alive together)."""

    def __init__(self, scene: SyntheticScene, device):
        self.device = wp.get_device(device)
        self.points = wp.array(scene.vertices, dtype=wp.vec3, device=self.device)
        self.indices = wp.array(scene.faces.reshape(-1), dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)
        self.face_material = wp.array(scene.face_material, dtype=wp.int32, device=self.device)
        self.color_a = wp.array(scene.material_color_a, dtype=wp.vec3, device=self.device)
        self.color_b = wp.array(scene.material_color_b, dtype=wp.vec3, device=self.device)
        self.params = wp.array(scene.material_params, dtype=wp.vec4, device=self.device)


def _render_batch(dev: _DeviceScene, scene: SyntheticScene, c2w: np.ndarray):
    """Ray cast poses (B,4,4) -> rgb (B,H,W,3), depth (B,H,W), cos of incidence (B,H,W), float32 numpy."""
    K = scene.intrinsics
    B, H, W = len(c2w), int(K["height"]), int(K["width"])
    rot = wp.array(np.ascontiguousarray(c2w[:, :3, :3], dtype=np.float32), dtype=wp.mat33, device=dev.device)
    pos = wp.array(np.ascontiguousarray(c2w[:, :3, 3], dtype=np.float32), dtype=wp.vec3, device=dev.device)
    rgb = wp.empty((B, H, W), dtype=wp.vec3, device=dev.device)
    depth = wp.empty((B, H, W), dtype=float, device=dev.device)
    cos = wp.empty((B, H, W), dtype=float, device=dev.device)
    l1 = np.asarray(_LIGHT1) / np.linalg.norm(_LIGHT1)
    l2 = np.asarray(_LIGHT2) / np.linalg.norm(_LIGHT2)
    max_t = float(np.linalg.norm(ROOM)) * 2.0
    wp.launch(_render_kernel, dim=(B, H, W),
              inputs=[dev.mesh.id, rot, pos, float(K["fx"]), float(K["fy"]), float(K["cx"]), float(K["cy"]),
                      max_t, dev.face_material, dev.color_a, dev.color_b, dev.params,
                      wp.vec3(*l1), wp.vec3(*l2)],
              outputs=[rgb, depth, cos], device=dev.device)
    return (rgb.numpy().reshape(B, H, W, 3), depth.numpy(), cos.numpy())


def render_frames(scene: SyntheticScene, indices=None, device=None, batch: int = 16, c2w=None):
    """Exact (noise-free) views of ``scene`` at trajectory ``indices`` (None = all), or at arbitrary
    camera-to-world poses ``c2w`` (N,4,4) (then ``indices`` must be None).

    Returns rgb (N,H,W,3) float32 in [0,1] and depth (N,H,W) float32 metres (z in the camera frame,
    0 where a ray hits nothing). device: a Warp device name (None = Warp's default device).
    """
    if c2w is not None:
        if indices is not None:
            raise ValueError("render_frames: pass either indices or c2w, not both")
        poses = np.asarray(c2w, dtype=np.float64)
        if poses.ndim == 2:
            poses = poses[None]
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.all(np.isfinite(poses)):
            raise ValueError(f"c2w: expected finite (N,4,4) poses, got shape {poses.shape}")
    else:
        idx = np.arange(scene.num_frames) if indices is None else np.atleast_1d(np.asarray(indices))
        if idx.size and (idx.dtype.kind not in "iu" or idx.min() < -scene.num_frames
                         or idx.max() >= scene.num_frames):
            raise ValueError(f"indices: expected integers in [0, {scene.num_frames}), got {idx.tolist()[:8]}")
        poses = scene.c2w[idx]
    dev = _DeviceScene(scene, device)
    K = scene.intrinsics
    rgb = np.empty((len(poses), K["height"], K["width"], 3), np.float32)
    depth = np.empty((len(poses), K["height"], K["width"]), np.float32)
    for s in range(0, len(poses), batch):
        r, d, _ = _render_batch(dev, scene, poses[s:s + batch])
        rgb[s:s + len(r)], depth[s:s + len(r)] = r, d
    return rgb, depth


# ------------------------------------------------------------------------------------------ writing
def _atomic_write_bytes(path: Path, data: bytes):
    from lsw.io.atomic import atomic_write_bytes

    atomic_write_bytes(path, data)


def _png_bytes(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("cv2.imencode failed to encode a PNG")
    return buf.tobytes()


def _mesh_ply_bytes(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> bytes:
    """Binary little-endian PLY with uchar vertex colours and int32 triangle lists."""
    header = ("ply\nformat binary_little_endian 1.0\ncomment lsw synthetic ground-truth mesh (metres)\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n").encode("ascii")
    vdt = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
    v = np.empty(len(vertices), vdt)
    v["p"], v["c"] = vertices, colors
    fdt = np.dtype([("n", "u1"), ("i", "<i4", 3)])
    f = np.empty(len(faces), fdt)
    f["n"], f["i"] = 3, faces
    return header + v.tobytes() + f.tobytes()


def _write_mesh(path: Path, scene: SyntheticScene):
    colors = np.zeros((len(scene.vertices), 3), np.uint8)
    face_rgb = np.round(scene.material_color_a[scene.face_material] * 255).astype(np.uint8)
    for k in range(3):  # a vertex takes the colour of (one of) its faces
        colors[scene.faces[:, k]] = face_rgb
    try:
        from lsw.io.mesh import write_mesh_ply
    except ImportError:
        _atomic_write_bytes(path, _mesh_ply_bytes(scene.vertices, scene.faces, colors))
    else:
        write_mesh_ply(path, scene.vertices, scene.faces, vertex_colors=colors)


_OWN_FILES = ("rgb.txt", "depth.txt", "groundtruth.txt", "intrinsics.yaml", "mesh.ply", "scene.yaml")
_FRAME_RE = re.compile(r"^\d{6}\.png$")


def _prepare_folder(out: Path, overwrite: bool, own_files=_OWN_FILES, frame_re=_FRAME_RE):
    """Make ``out`` (rgb/, depth/) ready for a new sequence: absent or empty, or with ``overwrite`` only the
    files a generator writes removed (``own_files`` at the top, frames matching ``frame_re`` in rgb/, depth/)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out}: folder is not empty (use overwrite=True / --overwrite to replace it)")
        # remove only what an earlier run of this generator wrote; anything else stays
        for sub in ("rgb", "depth"):
            d = out / sub
            if d.is_dir():
                for p in d.iterdir():
                    if frame_re.match(p.name) and p.is_file():
                        p.unlink()
        for name in own_files:
            if (out / name).is_file():
                (out / name).unlink()
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)


def _yaml_text(data: dict) -> str:
    import yaml

    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)


def generate_sequence(out_dir, size: str = "small", seed: int = 0, noise: bool = True, device=None,
                      overwrite: bool = False, progress=None, holes: bool = False,
                      frames: int | None = None) -> Path:
    """Render and write one synthetic sequence in the TUM layout; returns the folder Path.

    size: "tiny" (64x48, 10 frames), "small" (160x120, 60 frames, one loop) or "bench" (640x480,
    600 frames, two loops); seed: scene colours/clutter and noise; noise: Kinect-like corruption
    (False = exact depth, colour only quantised to 8 bit); device: Warp device (None = default);
    overwrite: allow a non-empty folder (only files this generator writes are replaced/removed);
    progress: optional callable(frames_done, frames_total); holes: Kinect-like missing-depth regions
    on top (``kinect_hole_mask``; default off); frames: sequence length other than the size's default
    (the same camera path cut short or continued, see lsw.io.synthetic_scene.make_trajectory).
    Raises FileExistsError for a non-empty folder without overwrite, ValueError for bad arguments.
    """
    if size not in SIZES:
        raise ValueError(f"size: expected one of {', '.join(SIZES)}, got {size!r}")
    scene = make_scene(size, seed, frames=frames)
    out = Path(out_dir)
    _prepare_folder(out, overwrite)
    t0 = time.perf_counter()
    K = scene.intrinsics
    dev = _DeviceScene(scene, device)
    n = scene.num_frames
    batch = 16  # frames per kernel launch (~100 MB of buffers at 640x480)
    for s in range(0, n, batch):
        idx = np.arange(s, min(n, s + batch))
        rgb, depth, cos = _render_batch(dev, scene, scene.c2w[idx])
        for j, i in enumerate(idx):
            r, d = rgb[j], depth[j]
            if noise:
                r, d = kinect_noise(r, d, cos[j], np.random.default_rng([int(seed), 7919, int(i)]))
            if holes:
                d = np.where(kinect_hole_mask(rgb[j], depth[j], cos[j], float(K["fx"]), seed, int(i)), 0.0,
                             d).astype(np.float32)
            rgb8 = np.round(np.clip(r, 0.0, 1.0) * 255.0).astype(np.uint8)
            d16 = np.round(np.clip(d, 0.0, 65535.0 / DEPTH_SCALE) * DEPTH_SCALE).astype(np.uint16)
            _atomic_write_bytes(out / "rgb" / f"{i:06d}.png", _png_bytes(np.ascontiguousarray(rgb8[:, :, ::-1])))
            _atomic_write_bytes(out / "depth" / f"{i:06d}.png", _png_bytes(d16))
        if progress is not None:
            progress(int(idx[-1]) + 1, n)
    _write_lists(out, scene)
    _write_mesh(out / "mesh.ply", scene)
    from lsw.io.atomic import atomic_write_text

    atomic_write_text(out / "intrinsics.yaml", _yaml_text({
        "fx": float(K["fx"]), "fy": float(K["fy"]), "cx": float(K["cx"]), "cy": float(K["cy"]),
        "width": int(K["width"]), "height": int(K["height"]), "depth_scale": float(DEPTH_SCALE)}))
    atomic_write_text(out / "scene.yaml", _yaml_text({
        "generator": "lsw.io.synthetic", "version": 1, "size": size, "seed": int(seed), "noise": bool(noise),
        "frames": n, "width": int(K["width"]), "height": int(K["height"]), "fps": FPS,
        "depth_scale": float(DEPTH_SCALE), "room_m": [float(v) for v in ROOM],
        "world": "z up, metres; camera OpenCV (x right, y down, z forward), pixel centres at integer coords",
        "depth_noise": ({"sigma_m": "0.0012 + 0.0019*(z-0.4)^2", "range_m": [MIN_DEPTH, MAX_DEPTH],
                         "dropouts": "discontinuities, grazing angles, holes"} if noise else None),
        **({"depth_holes": {"blobs_active": sn.HOLE_BLOBS_ACTIVE, "blob_life_frames": list(sn.HOLE_BLOB_LIFE),
                            "dark_luminance": list(sn.HOLE_DARK_LUM), "specular_cos_lum": list(sn.HOLE_SPECULAR),
                            "far_m": [sn.HOLE_FAR_START_M, sn.HOLE_MAX_RANGE_M], "far_p": sn.HOLE_FAR_P,
                            "ir_shadow_baseline_m": sn.HOLE_BASELINE_M}} if holes else {}),
        "mesh": {"vertices": int(len(scene.vertices)), "faces": int(len(scene.faces)),
                 "materials": int(len(scene.material_params))}}))
    log.debug("synthetic %s sequence: %d frames %dx%d written to %s in %.1f s", size, n, K["width"], K["height"],
             out, time.perf_counter() - t0)
    return out


def _write_lists(out: Path, scene: SyntheticScene):
    write_tum_lists(out, scene.timestamps, scene.c2w, f"lsw synthetic, size {scene.size}, seed {scene.seed}")


def write_tum_lists(out: Path, timestamps, c2w, what: str, rgb_ext: str = "png"):
    """rgb.txt, depth.txt (rgb/NNNNNN.<rgb_ext>, depth/NNNNNN.png) and groundtruth.txt (camera-to-world
    ``c2w`` (N,4,4) as TUM lines ``t tx ty tz qx qy qz qw``) for frames at ``timestamps`` (N,) [s]; ``what``
    goes into the header comments."""
    from lsw.io.atomic import atomic_write_text

    stamps = [f"{t:.6f}" for t in timestamps]
    for name, sub, kind, ext in (("rgb.txt", "rgb", "color", rgb_ext), ("depth.txt", "depth", "depth", "png")):
        lines = [f"# {kind} images ({what})", "# timestamp filename"]
        lines += [f"{t} {sub}/{i:06d}.{ext}" for i, t in enumerate(stamps)]
        atomic_write_text(out / name, "\n".join(lines) + "\n")
    q = rotmat_to_quat(np.asarray(c2w)[:, :3, :3])  # (N,4) wxyz
    lines = [f"# ground truth trajectory (camera-to-world, {what})", "# timestamp tx ty tz qx qy qz qw"]
    for t, T, (qw, qx, qy, qz) in zip(stamps, c2w, q):
        vals = [T[0, 3], T[1, 3], T[2, 3], qx, qy, qz, qw]
        lines.append(t + " " + " ".join(f"{v:.9f}" for v in vals))
    atomic_write_text(out / "groundtruth.txt", "\n".join(lines) + "\n")
