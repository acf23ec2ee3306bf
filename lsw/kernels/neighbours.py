"""Nearest-neighbour distances on the device (``wp.HashGrid``): the ρ test and the initial scales of the
expansion's new Gaussians, the device counterpart of its SciPy KD-trees (``lsw.slam.frontend.mapping``).

``NeighbourSearch(device, min_distance, max_radius)`` keeps two float64 hash grids (cells ρ = ``min_distance``
m wide, or max_radius / 16 with ρ = 0; hashed into DIM³ buckets: far-apart cells share a bucket — more candidates, the same result); ``expansion(base,
queries, ρ, r)`` keeps the queries with no base point closer than ρ and gives, for each kept one, the
distances of its 3 nearest points of base ∪ kept queries (its own row left out) closer than r.

Distances are computed as SciPy's KD-tree computes them (float64 squared differences summed x, y, z, then
the square root), so both paths agree to the bit except at exact ties. The nearest-3 search is exact: a grid
query of radius R visits every point closer than R, so R doubles from ``cell`` until 3 points are found
closer than R or R reaches ``radius``.
"""
from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

DIM = 128           # hash buckets per axis
INF = float("inf")


@wp.func
def _insert3(best: wp.vec3d, d: wp.float64):
    """``best`` (ascending) with ``d`` inserted (the largest dropped)."""
    if d < best[2]:
        if d < best[1]:
            if d < best[0]:
                return wp.vec3d(d, best[0], best[1])
            return wp.vec3d(best[0], d, best[1])
        return wp.vec3d(best[0], best[1], d)
    return best


@wp.func
def _distance(a: wp.vec3d, q: wp.vec3d):
    dx = a[0] - q[0]
    dy = a[1] - q[1]
    dz = a[2] - q[2]
    return wp.sqrt(dx * dx + dy * dy + dz * dz)


@wp.kernel
def _to_vec3d_kernel(src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    s = src[i]
    dst[i] = wp.vec3d(wp.float64(s[0]), wp.float64(s[1]), wp.float64(s[2]))


@wp.kernel
def _within_kernel(grid: wp.uint64, points: wp.array(dtype=wp.vec3d), queries: wp.array(dtype=wp.vec3d),
                   radius: wp.float64, reach: wp.float64, out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    q = queries[i]
    found = wp.int32(0)
    j = int(0)
    query = wp.hash_grid_query(grid, q, reach)
    while wp.hash_grid_query_next(query, j):
        if _distance(points[j], q) < radius:
            found = wp.int32(1)
            break
    out[i] = found


@wp.func
def _scan3(grid: wp.uint64, points: wp.array(dtype=wp.vec3d), q: wp.vec3d, reach: wp.float64, bound: wp.float64,
           skip: int, best: wp.vec3d):
    j = int(0)
    query = wp.hash_grid_query(grid, q, reach)
    while wp.hash_grid_query_next(query, j):
        if j != skip:
            d = _distance(points[j], q)
            if d < bound:
                best = _insert3(best, d)
    return best


@wp.kernel
def _nearest3_kernel(grid_a: wp.uint64, points_a: wp.array(dtype=wp.vec3d), n_a: int, grid_b: wp.uint64,
                     queries: wp.array(dtype=wp.vec3d), start: wp.float64, radius: wp.float64,
                     out: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    q = queries[i]
    inf = wp.float64(INF)
    best = wp.vec3d(inf, inf, inf)
    r = wp.min(start, radius)
    done = int(0)
    while done == 0:
        best = wp.vec3d(inf, inf, inf)
        reach = r * wp.float64(1.000001)     # the grid's cell range: never short of a point closer than r
        if n_a > 0:
            best = _scan3(grid_a, points_a, q, reach, r, -1, best)
        best = _scan3(grid_b, queries, q, reach, r, i, best)
        if best[2] < r or r >= radius:
            done = 1
        else:
            r = wp.min(r * wp.float64(2.0), radius)
    out[i] = best


class NeighbourSearch:
    """Two reusable hash grids on ``device`` (the base points and the queries) for searches up to ``max_radius``
    [m]; their cell width is ρ = ``min_distance`` (the ρ test's radius; max_radius / 16 when it is 0), raised
    where needed so that a query of ``max_radius`` spans fewer than DIM cells (no bucket visited twice)."""

    def __init__(self, device, min_distance: float, max_radius: float):
        self.device = wp.get_device(device)
        cell = float(min_distance) if min_distance > 0 else float(max_radius) / 16.0
        self.cell = max(cell, 2.0 * float(max_radius) / (DIM - 3), 1e-9)
        self.max_radius = float(max_radius)
        self._grid_a = wp.HashGrid(DIM, DIM, DIM, device=self.device, dtype=wp.float64)
        self._grid_b = wp.HashGrid(DIM, DIM, DIM, device=self.device, dtype=wp.float64)

    def _base64(self, base) -> wp.array:
        """``base`` (a vec3 device array or an (N,3) host array) as float64 on the device, grid A built over it."""
        if isinstance(base, wp.array):
            pts = wp.empty(base.shape[0], dtype=wp.vec3d, device=self.device)
            if base.shape[0] > 0:
                wp.launch(_to_vec3d_kernel, dim=base.shape[0], inputs=[base], outputs=[pts], device=self.device)
        else:
            pts = wp.array(np.asarray(base, np.float64).reshape(-1, 3), dtype=wp.vec3d, device=self.device)
        if pts.shape[0] > 0:
            self._grid_a.build(pts, self.cell)
        return pts

    def _queries(self, queries: np.ndarray) -> wp.array:
        return wp.array(np.ascontiguousarray(queries, np.float64).reshape(-1, 3), dtype=wp.vec3d, device=self.device)

    def expansion(self, base, queries: np.ndarray, min_distance: float, radius: float):
        """The expansion's two searches against ``base`` (M points: a vec3 device array or an (M,3) host array):
        ``keep`` bool (Q,) — no base point closer than ``min_distance`` [m] (all True when it is 0) — and
        (K,3) float64 for the K kept queries: the distances of their 3 nearest points of base ∪ kept queries
        (own row excluded) closer than ``radius`` [m], ascending, +inf where fewer."""
        if radius > self.max_radius * (1.0 + 1e-12):
            raise ValueError(f"neighbours: radius {radius} beyond the grid's max_radius {self.max_radius}")
        q = np.ascontiguousarray(queries, np.float64).reshape(-1, 3)
        pts = self._base64(base)
        m = int(pts.shape[0])
        keep = np.ones(q.shape[0], bool)
        if q.shape[0] == 0:
            return keep, np.zeros((0, 3))
        q_dev = self._queries(q)
        if m > 0 and min_distance > 0:
            flags = wp.empty(q.shape[0], dtype=wp.int32, device=self.device)
            r = float(min_distance)
            wp.launch(_within_kernel, dim=q.shape[0], inputs=[self._grid_a.id, pts, q_dev, r, r * 1.000001],
                      outputs=[flags], device=self.device)
            keep = flags.numpy() == 0
            if not keep.all():
                q_dev = self._queries(q[keep])
        n = int(keep.sum())
        if n == 0:
            return keep, np.zeros((0, 3))
        self._grid_b.build(q_dev, self.cell)
        out = wp.empty(n, dtype=wp.vec3d, device=self.device)
        wp.launch(_nearest3_kernel, dim=n, inputs=[self._grid_a.id, pts, m, self._grid_b.id, q_dev, self.cell,
                                                   float(radius)],
                  outputs=[out], device=self.device)
        return keep, out.numpy().reshape(n, 3)
