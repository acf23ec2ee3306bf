"""Pose graph data structure: nodes are SE(3) poses, edges are relative-pose measurements.

An edge ``Edge(i, j, T_ij, information, is_loop)`` says ``T_ij ≈ T_i⁻¹ T_j`` (pose j expressed in the
frame of pose i), with a 6×6 information matrix in **translation-first** order (rows/cols 0:3 are the
translation residual, 3:6 the rotation residual). Odometry edges (``is_loop=False``) are trusted; loop
edges may be switched off by the robust (line-process) solver in :mod:`lsw.slam.pgo.solver`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def rotmat_to_quat_b(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (M,3,3) -> unit quaternions (M,4) as (w, x, y, z), w >= 0.

    The batched form of lsw.geometry.rotmat_to_quat (same branches on the trace and the largest diagonal
    entry, same formulas), without its Python loop over matrices.
    """
    M = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    m00, m01, m02 = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    m10, m11, m12 = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    m20, m21, m22 = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    tr = m00 + m11 + m22
    c0 = tr > 0
    c1 = ~c0 & (m00 > m11) & (m00 > m22)
    c2 = ~c0 & ~c1 & (m11 > m22)
    c3 = ~(c0 | c1 | c2)
    q = np.empty((M.shape[0], 4))
    with np.errstate(invalid="ignore", divide="ignore"):
        for c, arg, big, rest in (
                (c0, tr + 1.0, 0, ((1, m21 - m12), (2, m02 - m20), (3, m10 - m01))),
                (c1, 1.0 + m00 - m11 - m22, 1, ((0, m21 - m12), (2, m01 + m10), (3, m02 + m20))),
                (c2, 1.0 + m11 - m00 - m22, 2, ((0, m02 - m20), (1, m01 + m10), (3, m12 + m21))),
                (c3, 1.0 + m22 - m00 - m11, 3, ((0, m10 - m01), (1, m02 + m20), (2, m12 + m21)))):
            if not c.any():
                continue
            s = np.sqrt(arg[c]) * 2
            q[c, big] = 0.25 * s
            for k, num in rest:
                q[c, k] = num[c] / s
        q /= np.linalg.norm(q, axis=1)[:, None]
    q[q[:, 0] < 0] *= -1.0
    return q


def _rigid_errors(T: np.ndarray) -> np.ndarray:
    """Per-matrix rigidity error (M,) of (M,4,4) transforms (as lsw.geometry.rigid_error, batched); inf if not finite."""
    R = T[:, :3, :3]
    with np.errstate(invalid="ignore"):
        orth = np.abs(np.einsum("nki,nkj->nij", R, R) - np.eye(3)).max(axis=(1, 2))
        det = np.abs(np.linalg.det(R) - 1.0)
        last = np.abs(T[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
        err = np.maximum(np.maximum(orth, det), last)
    err[~np.isfinite(T).all(axis=(1, 2))] = np.inf
    return err


@dataclass
class Edge:
    """Relative-pose measurement between nodes ``i`` and ``j``.

    i, j: node indices (0..N-1, i != j); T_ij: (4,4) float64, measurement of ``T_i⁻¹ T_j``;
    information: (6,6) float64 symmetric, translation first; is_loop: loop-closure edge (may be rejected
    by the robust solver) rather than odometry.
    """

    i: int
    j: int
    T_ij: np.ndarray
    information: np.ndarray = field(default_factory=lambda: np.eye(6))
    is_loop: bool = False

    def __post_init__(self):
        self.i = int(self.i)
        self.j = int(self.j)
        self.T_ij = np.asarray(self.T_ij, dtype=np.float64)
        self.information = np.asarray(self.information, dtype=np.float64)
        self.is_loop = bool(self.is_loop)


@dataclass
class PoseGraph:
    """Poses (N,4,4) float64 (node i's pose T_i, e.g. a submap correction or a c2w) and a list of edges.

    ``node_ids`` (optional, length N) keeps external ids (e.g. the vertex ids of a g2o file) so a writer
    can round-trip them; node i of the arrays is ``node_ids[i]`` outside.
    """

    poses: np.ndarray
    edges: list = field(default_factory=list)
    node_ids: list | None = None

    def __post_init__(self):
        self.poses = np.asarray(self.poses, dtype=np.float64)
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4):
            raise ValueError(f"PoseGraph: poses must have shape (N,4,4), got {self.poses.shape}")
        self.edges = list(self.edges)
        if self.node_ids is not None and len(self.node_ids) != len(self.poses):
            raise ValueError(f"PoseGraph: {len(self.node_ids)} node_ids for {len(self.poses)} poses")

    @property
    def num_nodes(self) -> int:
        return int(self.poses.shape[0])

    def validate(self, tol: float = 1e-4) -> None:
        """Raise ValueError naming the first bad node or edge (shapes, indices, rigidity, finiteness)."""
        self.validated_edge_arrays(tol)

    def validated_edge_arrays(self, tol: float = 1e-4):
        """:meth:`validate`, then return :meth:`edge_arrays` (stacked once for both)."""
        n = self.num_nodes
        if n == 0:
            raise ValueError("PoseGraph: no nodes")
        if not np.all(np.isfinite(self.poses)):
            bad = int(np.flatnonzero(~np.isfinite(self.poses).reshape(n, -1).all(1))[0])
            raise ValueError(f"PoseGraph: pose of node {bad} is not finite")
        bad_nodes = np.flatnonzero(_rigid_errors(self.poses) > tol)
        if bad_nodes.size:
            raise ValueError(f"PoseGraph: pose of node {int(bad_nodes[0])} is not a rigid transform")
        E = len(self.edges)
        if E == 0:
            return self.edge_arrays()
        for k, e in enumerate(self.edges):
            if e.T_ij.shape != (4, 4) or e.information.shape != (6, 6):
                raise ValueError(f"PoseGraph: edge {k} ({e.i}->{e.j}) needs a 4x4 T_ij and a 6x6 information")
        arrays = self.edge_arrays()
        I, J, Z, Om, _ = arrays
        bad = np.flatnonzero((I < 0) | (I >= n) | (J < 0) | (J >= n))
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"PoseGraph: edge {k} ({I[k]}->{J[k]}) names a node outside 0..{n - 1}")
        bad = np.flatnonzero(I == J)
        if bad.size:
            raise ValueError(f"PoseGraph: edge {int(bad[0])} connects node {I[bad[0]]} to itself")
        bad = np.flatnonzero(~(_rigid_errors(Z) <= tol))
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"PoseGraph: edge {k} ({I[k]}->{J[k]}) measurement is not a rigid 4x4 transform")
        finite = np.isfinite(Om).all(axis=(1, 2))
        scale = np.maximum(1.0, np.abs(np.where(np.isfinite(Om), Om, 0.0)).max(axis=(1, 2)))
        asym = np.abs(Om - Om.transpose(0, 2, 1)).max(axis=(1, 2)) > 1e-9 * scale
        bad = np.flatnonzero(~finite | asym)
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"PoseGraph: edge {k} ({I[k]}->{J[k]}) information is not a finite symmetric 6x6 matrix")
        return arrays

    def edge_arrays(self):
        """Edges as arrays: I (E,) int64, J (E,) int64, Z (E,4,4), Omega (E,6,6), is_loop (E,) bool."""
        E = len(self.edges)
        I = np.fromiter((e.i for e in self.edges), dtype=np.int64, count=E)
        J = np.fromiter((e.j for e in self.edges), dtype=np.int64, count=E)
        Z = np.stack([e.T_ij for e in self.edges]) if E else np.zeros((0, 4, 4))
        Om = np.stack([e.information for e in self.edges]) if E else np.zeros((0, 6, 6))
        loop = np.fromiter((e.is_loop for e in self.edges), dtype=bool, count=E)
        return I, J, Z, Om, loop

    def copy(self) -> "PoseGraph":
        return PoseGraph(self.poses.copy(),
                         [Edge(e.i, e.j, e.T_ij.copy(), e.information.copy(), e.is_loop) for e in self.edges],
                         None if self.node_ids is None else list(self.node_ids))
