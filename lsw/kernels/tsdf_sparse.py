"""Sparse (block-hashed) projective TSDF: memory grows with the observed surface, not the scene's box, so a
whole room fits at 1 cm voxels (a dense 10 × 10 × 3 m grid at 1 cm is 301 M nodes, 6 GB).

Same fusion rule and mesh as ``lsw.kernels.tsdf.TSDFVolume`` (see that module: nearest-pixel projection,
``sdf = d − z``, nodes with ``sdf < −trunc`` or without valid depth untouched, running weighted means, marching
cubes at 0 dropping triangles that touch an unobserved node), on a world-aligned node lattice
``origin + voxel_size · (i, j, k)`` split into blocks of ``B³`` nodes (``block_size`` B, default 8).

Allocation (host, NumPy): each valid depth pixel (on a pixel stride that keeps the sample spacing under half a
block) is back-projected, and the blocks containing points along its ray within ``±(trunc + voxel)`` of the
measured depth are allocated (the band where the zero crossing can be). Integration (Warp) then runs over the
blocks touched by the frame plus every allocated block whose centre projects into the image (so surfaces seen
again from elsewhere are updated as in the dense grid). Free space far from any surface is never allocated:
there the dense grid would hold +1, here the node is unobserved. Marching cubes only keeps cells that straddle
zero between observed nodes, i.e. inside the band, so the meshes agree except for the "skirts" a dense grid grows
at depth discontinuities (observed free space next to the band behind an occluding edge), which the sparse
volume mostly omits (tests/test_mesh_metrics.py: > 98 % of the vertices identical to the dense grid's).

Storage per node: tsdf (float32), weight (float32) and, unless ``with_color=False``, an RGB float32 colour:
20 (8) bytes, in a pool of segments (256, 512, … up to ``segment_blocks`` blocks; added, never copied).
Meshing assembles chunks of ``chunk_blocks³`` blocks (plus the neighbours' first node plane, so no cell is lost
at chunk seams) into one dense grid at a time, meshes it with ``lsw.kernels.tsdf.extract_mesh_from_grid`` and
welds the vertices shared by adjacent chunks (chunks without observed nodes of both signs are skipped: no
triangle could survive there); peak memory is the pool plus one chunk grid. ``nbytes`` / ``peak_nbytes`` report
the device bytes held.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.geometry import check_rigid, invert_pose
from lsw.kernels.tsdf import empty_mesh, extract_mesh_from_grid, running_mean, tsdf_observation

wp.set_module_options({"enable_backward": False})

_OFF = 1 << 20          # block coordinates are packed into an int64 key with 21 bits per axis


@wp.kernel
def _integrate_blocks(blocks: wp.array(dtype=wp.int32), coords: wp.array(dtype=wp.vec3i), B: int,
                      tsdf: wp.array2d(dtype=float), weight: wp.array2d(dtype=float),
                      color: wp.array2d(dtype=wp.vec3), use_rgb: int, depth: wp.array2d(dtype=float),
                      rgb: wp.array2d(dtype=wp.vec3), origin: wp.vec3, voxel: float, R_cw: wp.mat33,
                      t_cw: wp.vec3, fx: float, fy: float, cx: float, cy: float, trunc: float, depth_max: float):
    t, local = wp.tid()
    b = blocks[t]
    c = coords[b]
    i = local % B
    j = (local / B) % B
    k = local / (B * B)
    p = origin + voxel * wp.vec3(float(c[0] * B + i), float(c[1] * B + j), float(c[2] * B + k))
    o = tsdf_observation(p, depth, R_cw, t_cw, fx, fy, cx, cy, trunc, depth_max)
    if o[1] < 0.0:
        return
    w_old = weight[b, local]
    tsdf[b, local] = running_mean(tsdf[b, local], w_old, o[0])
    if use_rgb != 0:
        color[b, local] = running_mean(color[b, local], w_old, rgb[int(o[2]), int(o[1])])
    weight[b, local] = w_old + 1.0


@wp.kernel
def _scatter_chunk(blocks: wp.array(dtype=wp.int32), coords: wp.array(dtype=wp.vec3i), B: int, node0: wp.vec3i,
                   tsdf: wp.array2d(dtype=float), weight: wp.array2d(dtype=float),
                   color: wp.array2d(dtype=wp.vec3), use_rgb: int, g_tsdf: wp.array3d(dtype=float),
                   g_weight: wp.array3d(dtype=float), g_color: wp.array3d(dtype=wp.vec3)):
    t, local = wp.tid()
    b = blocks[t]
    c = coords[b]
    gi = c[0] * B + local % B - node0[0]
    gj = c[1] * B + (local / B) % B - node0[1]
    gk = c[2] * B + local / (B * B) - node0[2]
    if gi < 0 or gj < 0 or gk < 0 or gi >= g_tsdf.shape[0] or gj >= g_tsdf.shape[1] or gk >= g_tsdf.shape[2]:
        return
    g_tsdf[gi, gj, gk] = tsdf[b, local]
    g_weight[gi, gj, gk] = weight[b, local]
    if use_rgb != 0:
        g_color[gi, gj, gk] = color[b, local]


@wp.kernel
def _block_signs(tsdf: wp.array2d(dtype=float), weight: wp.array2d(dtype=float), neg: wp.array(dtype=wp.int32),
                 pos: wp.array(dtype=wp.int32)):
    b, local = wp.tid()
    if weight[b, local] > 0.0:
        if tsdf[b, local] < 0.0:
            wp.atomic_max(neg, b, 1)
        else:
            wp.atomic_max(pos, b, 1)


def _pack(c: np.ndarray) -> np.ndarray:
    c = c.astype(np.int64) + _OFF
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


class SparseTSDFVolume:
    """Block-sparse TSDF on a Warp device with ``TSDFVolume``'s integrate / extract_mesh API.

    voxel_size (m) > 0; trunc (m) > 0 (3–5 voxels); block_size B nodes per block edge (2..32);
    chunk_blocks blocks per meshing-chunk edge; origin (3,) world position of node (0, 0, 0);
    with_color: keep an RGB colour per node; segment_blocks: blocks per pool segment; device: Warp device.
    No bounds are needed.
    """

    def __init__(self, voxel_size: float, trunc: float, device="cpu", block_size: int = 8,
                 chunk_blocks: int = 8, origin=(0.0, 0.0, 0.0), with_color: bool = True,
                 segment_blocks: int = 8192):
        voxel_size, trunc = float(voxel_size), float(trunc)
        if not np.isfinite(voxel_size) or voxel_size <= 0.0:
            raise ValueError(f"voxel_size: must be > 0, got {voxel_size}")
        if not np.isfinite(trunc) or trunc <= 0.0:
            raise ValueError(f"trunc: must be > 0, got {trunc}")
        if int(segment_blocks) < 1:
            raise ValueError(f"segment_blocks must be >= 1, got {segment_blocks}")
        if not (2 <= int(block_size) <= 32) or not (1 <= int(chunk_blocks) <= 64):
            raise ValueError(f"block_size must be in [2, 32] and chunk_blocks in [1, 64], got "
                             f"{block_size}, {chunk_blocks}")
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"origin: expected 3 finite numbers, got {origin!r}")
        self.device = wp.get_device(device)
        self.voxel_size, self.trunc, self.origin = voxel_size, trunc, o
        self.B, self.chunk_blocks, self.with_color = int(block_size), int(chunk_blocks), bool(with_color)
        self.num_integrated = 0
        self.num_blocks = 0
        self._coords = np.zeros((0, 3), np.int32)          # block coordinates, in allocation order
        self._sorted_keys = np.zeros(0, np.int64)           # packed keys, sorted, with their block index
        self._sorted_idx = np.zeros(0, np.int64)
        self.segment_blocks = int(segment_blocks)
        self._segs = []                                     # pool segments: dicts of Warp arrays
        self._seg_start = [0]                               # global index of each segment's first block (+ end)
        self.peak_nbytes = 0
        self._dummy_rgb = wp.zeros((1, 1), dtype=wp.vec3, device=self.device)

    # ---- storage ------------------------------------------------------------------------------------
    @property
    def node_bytes(self) -> int:
        return 20 if self.with_color else 8

    @property
    def nbytes(self) -> int:
        """Device bytes of the block pool (whole segments, not only the used blocks)."""
        return self._capacity() * (self.B ** 3 * self.node_bytes + 12)

    @property
    def used_nbytes(self) -> int:
        """Bytes of the allocated blocks alone."""
        return self.num_blocks * (self.B ** 3 * self.node_bytes + 12)

    def _capacity(self) -> int:
        return int(self._seg_start[-1]) if self._segs else 0

    def reserve(self, num_blocks: int):
        """Add pool segments until ``num_blocks`` blocks fit. Segments double from 256 blocks up to
        ``segment_blocks`` and are never copied or moved, so the pool exceeds its use by at most one segment."""
        n3, dev, c = self.B ** 3, self.device, self.with_color
        while self._capacity() < int(num_blocks):
            S = min(self.segment_blocks, 256 << len(self._segs))
            self._segs.append({
                "tsdf": wp.full((S, n3), 1.0, dtype=float, device=dev),
                "weight": wp.zeros((S, n3), dtype=float, device=dev),
                "color": wp.zeros((S if c else 1, n3 if c else 1), dtype=wp.vec3, device=dev),
                "coords": wp.zeros(S, dtype=wp.vec3i, device=dev)})
            self._seg_start.append(self._capacity() + S)
        self.peak_nbytes = max(self.peak_nbytes, self.nbytes)

    def _by_segment(self, blocks: np.ndarray):
        """Yield (segment, local indices int32 Warp array) for sorted global block indices."""
        starts = np.asarray(self._seg_start)
        seg = np.searchsorted(starts, blocks, side="right") - 1
        for s in np.unique(seg):
            local = (blocks[seg == s] - starts[s]).astype(np.int32)
            yield self._segs[int(s)], wp.array(local, dtype=wp.int32, device=self.device)

    def _lookup(self, keys: np.ndarray) -> np.ndarray:
        """Block index of each packed key, −1 where not allocated."""
        if self._sorted_keys.size == 0:
            return np.full(keys.shape, -1, np.int64)
        pos = np.clip(np.searchsorted(self._sorted_keys, keys), 0, self._sorted_keys.size - 1)
        return np.where(self._sorted_keys[pos] == keys, self._sorted_idx[pos], -1)

    def _allocate(self, coords: np.ndarray) -> np.ndarray:
        """Unique block coordinates (M, 3) -> their block indices, allocating the new ones."""
        keys = _pack(coords)
        idx = self._lookup(keys)
        new = idx < 0
        if new.any():
            n_new = int(new.sum())
            first = self.num_blocks
            self.reserve(first + n_new)
            idx[new] = np.arange(first, first + n_new)
            new_c = coords[new].astype(np.int32)
            self._coords = np.concatenate([self._coords, new_c])
            for s, seg in enumerate(self._segs):                           # write the coords segment by segment
                a, b = self._seg_start[s], self._seg_start[s + 1]
                lo, hi = max(first, a), min(first + n_new, b)
                if lo < hi:
                    seg["coords"][lo - a:hi - a].assign(new_c[lo - first:hi - first])
            self.num_blocks = first + n_new
            all_keys = np.concatenate([self._sorted_keys, keys[new]])
            all_idx = np.concatenate([self._sorted_idx, idx[new]])
            order = np.argsort(all_keys, kind="stable")
            self._sorted_keys, self._sorted_idx = all_keys[order], all_idx[order]
        return idx

    # ---- fusion -------------------------------------------------------------------------------------
    def _band_blocks(self, depth, fx, fy, cx, cy, c2w, dmax) -> np.ndarray:
        """Unique block coordinates of the ±(trunc + voxel) band around the frame's valid depth."""
        H, W = depth.shape
        valid_d = depth[(depth > 0) & (depth <= dmax)]
        if valid_d.size == 0:
            return np.zeros((0, 3), np.int64)
        block_len = self.B * self.voxel_size
        stride = int(np.clip(np.floor(0.5 * block_len * min(fx, fy) / float(valid_d.max())), 1, 8))
        v, u = np.mgrid[0:H:stride, 0:W:stride]
        d = depth[v, u]
        ok = (d > 0) & (d <= dmax) & np.isfinite(d)
        u, v, d = u[ok].astype(np.float64), v[ok].astype(np.float64), d[ok].astype(np.float64)
        rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=1)   # z = 1
        band = self.trunc + self.voxel_size                   # in z, as sdf = d − z is measured
        step = 0.5 * block_len / float(np.linalg.norm(rays, axis=1).max())
        n_steps = max(2, int(np.ceil(2 * band / step)) + 1)
        keys = []
        for s in np.linspace(-band, band, n_steps):
            p = (rays * (d + s)[:, None]) @ c2w[:3, :3].T + c2w[:3, 3]
            keys.append(np.unique(_pack(np.floor((p - self.origin) / block_len).astype(np.int64))))
        keys = np.unique(np.concatenate(keys))
        c = np.stack([(keys >> 42) & 0x1FFFFF, (keys >> 21) & 0x1FFFFF, keys & 0x1FFFFF], axis=1) - _OFF
        return c

    def _visible_blocks(self, T_cw, fx, fy, cx, cy, H, W, zmax) -> np.ndarray:
        if self.num_blocks == 0:
            return np.zeros(0, np.int64)
        block_len = self.B * self.voxel_size
        centre = self.origin + block_len * (self._coords.astype(np.float64) + 0.5)
        pc = centre @ T_cw[:3, :3].T + T_cw[:3, 3]
        r = block_len * np.sqrt(3) / 2
        z = pc[:, 2]
        zs = np.maximum(z, 1e-6)
        zn = np.maximum(z - r, 1e-6)                          # nearest depth of the block's bounding sphere
        lat = np.hypot(pc[:, 0], pc[:, 1])
        mu = fx * (r / zn + lat * (1.0 / zn - 1.0 / zs))      # bound of the sphere's image extent
        mv = fy * (r / zn + lat * (1.0 / zn - 1.0 / zs))
        u, v = fx * pc[:, 0] / zs + cx, fy * pc[:, 1] / zs + cy
        vis = ((z > -r) & (z < zmax + r) & (u > -mu - 1) & (u < W + mu) & (v > -mv - 1) & (v < H + mv))
        vis |= (z > -r) & (z <= 2 * r)   # blocks around the camera centre
        return np.nonzero(vis)[0]

    def integrate(self, depth, rgb, fx: float, fy: float, cx: float, cy: float, c2w,
                  depth_max: float | None = None):
        """Fuse one frame (as ``TSDFVolume.integrate``): depth (H, W) m (0 = invalid), rgb (H, W, 3) in [0, 1]
        or None, pinhole intrinsics (px), c2w (4, 4), depth_max (m) or None. NumPy or Warp arrays."""
        d_host = depth.numpy() if isinstance(depth, wp.array) else np.asarray(depth)
        if d_host.ndim != 2 or d_host.shape[0] == 0 or d_host.shape[1] == 0:
            raise ValueError(f"depth: expected shape (H, W), got {d_host.shape}")
        d_host = np.ascontiguousarray(d_host, dtype=np.float32)
        for name, val in (("fx", fx), ("fy", fy)):
            if not np.isfinite(val) or val <= 0:
                raise ValueError(f"{name}: focal length must be > 0, got {val}")
        for name, val in (("cx", cx), ("cy", cy)):
            if not np.isfinite(val):
                raise ValueError(f"{name}: must be finite, got {val}")
        c2w = check_rigid(c2w, "c2w")
        dmax = float("inf") if depth_max is None else float(depth_max)
        if not dmax > 0:
            raise ValueError(f"depth_max: must be > 0, got {depth_max}")
        H, W = d_host.shape
        if rgb is not None:
            if isinstance(rgb, wp.array):
                if rgb.dtype != wp.vec3 or tuple(rgb.shape) != (H, W) or rgb.device != self.device:
                    raise ValueError(f"rgb: expected a ({H}, {W}) wp.array of vec3 on {self.device}")
                rgb_arr = rgb
            else:
                n = np.asarray(rgb)
                if n.shape != (H, W, 3):
                    raise ValueError(f"rgb: shape {n.shape} does not match depth {(H, W)}")
                rgb_arr = wp.array(np.ascontiguousarray(n, dtype=np.float32), dtype=wp.vec3, device=self.device)
        use_rgb = int(rgb is not None and self.with_color)
        T_cw = invert_pose(c2w)
        band = self._band_blocks(d_host, fx, fy, cx, cy, c2w, dmax)
        touched = self._allocate(band) if len(band) else np.zeros(0, np.int64)
        valid = d_host[(d_host > 0) & (d_host <= dmax)]
        zmax = float(valid.max()) + self.trunc if valid.size else 0.0
        blocks = np.union1d(touched, self._visible_blocks(T_cw, fx, fy, cx, cy, H, W, zmax))
        self.num_integrated += 1
        if blocks.size == 0:
            return
        d_arr = wp.array(d_host, dtype=float, device=self.device)
        for seg, local in self._by_segment(blocks):
            wp.launch(_integrate_blocks, dim=(local.shape[0], self.B ** 3),
                      inputs=[local, seg["coords"], self.B, seg["tsdf"], seg["weight"], seg["color"], use_rgb, d_arr,
                              rgb_arr if use_rgb else self._dummy_rgb, wp.vec3(*self.origin.astype(np.float32)),
                              self.voxel_size, wp.mat33(*T_cw[:3, :3].astype(np.float32).ravel()),
                              wp.vec3(*T_cw[:3, 3].astype(np.float32)), float(fx), float(fy), float(cx), float(cy),
                              self.trunc, min(dmax, 3.0e38)], device=self.device)

    # ---- meshing ------------------------------------------------------------------------------------
    def extract_mesh(self):
        """Marching cubes at tsdf = 0, chunk by chunk. Returns (vertices (V, 3) float64 world m, faces (F, 3)
        int64, colors (V, 3) float32 in [0, 1]; zeros without colour); empty arrays when nothing was observed."""
        if self.num_blocks == 0:
            return empty_mesh()
        B, C, dev = self.B, self.chunk_blocks, self.device
        coords = self._coords.astype(np.int64)
        chunk_of = np.floor_divide(coords, C)
        chunks = np.unique(chunk_of, axis=0)
        negs, poss = [], []
        for seg in self._segs:
            S = seg["tsdf"].shape[0]
            neg = wp.zeros(S, dtype=wp.int32, device=dev)
            pos = wp.zeros(S, dtype=wp.int32, device=dev)
            wp.launch(_block_signs, dim=(S, B ** 3), inputs=[seg["tsdf"], seg["weight"], neg, pos], device=dev)
            negs.append(neg.numpy())
            poss.append(pos.numpy())
        neg = np.concatenate(negs)[:self.num_blocks].astype(bool)
        pos = np.concatenate(poss)[:self.num_blocks].astype(bool)
        n = C * B + 1
        g_tsdf = wp.empty((n, n, n), dtype=float, device=dev)
        g_weight = wp.empty((n, n, n), dtype=float, device=dev)
        g_color = wp.empty((n, n, n), dtype=wp.vec3, device=dev)
        self.peak_nbytes = max(self.peak_nbytes, self.nbytes + n ** 3 * 20)
        verts, faces, cols, n_v = [], [], [], 0
        for ch in chunks:
            lo, hi = ch * C, ch * C + C
            sel = np.nonzero(np.all((coords >= lo) & (coords <= hi), axis=1))[0]
            if not np.any(np.all(chunk_of[sel] == ch, axis=1)) or not (neg[sel].any() and pos[sel].any()):
                continue   # no block of its own, or no observed nodes of both signs: no triangle can survive
            g_tsdf.fill_(1.0)
            g_weight.zero_()
            g_color.zero_()
            for seg, local in self._by_segment(sel):
                wp.launch(_scatter_chunk, dim=(local.shape[0], B ** 3),
                          inputs=[local, seg["coords"], B, wp.vec3i(*(int(x) for x in lo * B)), seg["tsdf"],
                                  seg["weight"], seg["color"], int(self.with_color), g_tsdf, g_weight, g_color],
                          device=dev)
            v, f, c = extract_mesh_from_grid(g_tsdf, g_weight, g_color, self.origin + self.voxel_size * B * lo,
                                             self.voxel_size)
            if f.shape[0]:
                verts.append(v)
                faces.append(f + n_v)
                cols.append(c)
                n_v += v.shape[0]
        if not faces:
            return empty_mesh()
        v, f, c = np.concatenate(verts), np.concatenate(faces), np.concatenate(cols)
        # weld the vertices that adjacent chunks both emit on their shared node plane
        q = np.round((v - self.origin) / (self.voxel_size * 1e-3)).astype(np.int64)
        _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
        f = inv.reshape(-1)[f]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        return v[first], f, c[first]
